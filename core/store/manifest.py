"""The store manifest: what a complete store holds, with a checksum of every shard and itself.

The manifest is JSON, written last and atomically (temporary file, fsync, rename), so a store is
either complete (manifest present and consistent) or visibly incomplete (no manifest, or shards
that the manifest does not list, which readers ignore).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field

from core.errors import ChecksumError, FormatVersionError, StoreError
from core.store.format import FORMAT_NAME, FORMAT_VERSION, MANIFEST_NAME


@dataclass(frozen=True)
class ShardInfo:
    """One Arrow IPC shard: consecutive frames ``first_frame..last_frame`` of one sequence."""

    path: str  # relative to the store root, '/'-separated
    sequence: str
    first_frame: int
    last_frame: int
    num_rows: int
    num_bytes: int
    sha256: str
    rows_crc32: list[int] | None = None  # per row, of everything but the image (format.py)
    rows_per_batch: int | None = None  # v2: rows per record batch; None: one batch (v1)

    @property
    def dense(self) -> bool:
        """True when the shard holds every frame of its range (row = frame - first_frame)."""
        return self.num_rows == self.last_frame - self.first_frame + 1


@dataclass(frozen=True)
class IndexInfo:
    """A sequence's index sidecar (format v2): its rows' frame, timestamp and pose, no images."""

    path: str  # relative to the store root
    num_rows: int
    num_bytes: int
    sha256: str


@dataclass
class SequenceMeta:
    """Per-sequence metadata. Intrinsics are pixels at the stored resolution (None if unknown).

    ``distortion`` / ``distortion_coeffs``: the lens model of the stored frames and its
    coefficients (``core.camera.DISTORTION_MODELS``; normalised coordinates, so the same at
    every resolution); None for rectified / pinhole frames. The manifest leaves both keys out
    when None, so a store without distortion is written byte for byte as before and a store
    from before reads as pinhole.
    """

    source: str = ""  # where it came from: a folder, a log file, 'synthetic'
    camera: str = ""  # camera name or topic
    width: int = 0
    height: int = 0
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    extra: dict = field(default_factory=dict)  # free-form source details (JSON values)
    distortion: str | None = None  # ROS distortion_model, e.g. "plumb_bob"; None: no lens
    distortion_coeffs: list[float] | None = None  # ROS D, in the model's order

    def to_dict(self) -> dict:
        """The manifest's JSON object: every field, less the lens keys when they are None."""
        out = asdict(self)
        for key in _OPTIONAL_META:
            if out[key] is None:
                del out[key]
        return out


_OPTIONAL_META = ("distortion", "distortion_coeffs")
"""SequenceMeta fields added after stores were first written: omitted from the JSON when None,
so the manifests (and checksums) of stores that do not use them are unchanged."""


@dataclass
class Manifest:
    """Everything a reader needs to find and check a store's shards."""

    sequences: dict[str, SequenceMeta] = field(default_factory=dict)
    shards: list[ShardInfo] = field(default_factory=list)
    indexes: dict[str, IndexInfo] = field(default_factory=dict)  # v2; v1 stores have none
    format: str = FORMAT_NAME
    format_version: int = FORMAT_VERSION
    created_unix_s: float = 0.0

    def shards_of(self, sequence: str) -> list[ShardInfo]:
        return sorted(
            (s for s in self.shards if s.sequence == sequence), key=lambda s: s.first_frame
        )

    def num_frames(self, sequence: str) -> int:
        return sum(s.num_rows for s in self.shards if s.sequence == sequence)

    def to_json(self) -> str:
        body = {
            "format": self.format,
            "format_version": self.format_version,
            "created_unix_s": self.created_unix_s,
            "sequences": {k: v.to_dict() for k, v in sorted(self.sequences.items())},
            "shards": [asdict(s) for s in sorted(self.shards, key=_shard_key)],
        }
        if self.format_version >= 2:
            body["indexes"] = {k: asdict(v) for k, v in sorted(self.indexes.items())}
        body["checksum"] = _body_checksum(body)
        return json.dumps(body, indent=1, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, text: str, where: str = MANIFEST_NAME) -> Manifest:
        try:
            body = json.loads(text)
        except json.JSONDecodeError as exc:
            raise StoreError(f"{where}: not valid JSON ({exc}); the store is damaged") from None
        if not isinstance(body, dict) or body.get("format") != FORMAT_NAME:
            raise StoreError(f"{where}: not a {FORMAT_NAME} manifest")
        version = body.get("format_version")
        if not isinstance(version, int) or version > FORMAT_VERSION or version < 1:
            raise FormatVersionError(
                f"{where}: store format version {version!r}; this code reads versions 1 to "
                f"{FORMAT_VERSION}. Upgrade poseconvgru to read it."
            )
        recorded = body.pop("checksum", None)
        if recorded != _body_checksum(body):
            raise ChecksumError(
                f"{where}: manifest checksum mismatch (recorded {recorded!r}); the manifest was "
                "edited or damaged. Re-run the ingest that wrote the store."
            )
        try:
            return cls(
                sequences={k: SequenceMeta(**v) for k, v in body["sequences"].items()},
                shards=[ShardInfo(**s) for s in body["shards"]],
                indexes={k: IndexInfo(**v) for k, v in body.get("indexes", {}).items()},
                format=body["format"],
                format_version=version,
                created_unix_s=float(body.get("created_unix_s", 0.0)),
            )
        except (KeyError, TypeError) as exc:
            raise StoreError(f"{where}: malformed manifest ({exc})") from None


def _shard_key(s: ShardInfo) -> tuple[str, int]:
    return (s.sequence, s.first_frame)


def _body_checksum(body: dict) -> str:
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def write_manifest(root, manifest: Manifest) -> str:
    """Write ``root/manifest.json`` atomically: a reader sees the old one or the new one.
    ``root`` is a local folder, a URI or a :class:`core.store.location.Location`."""
    from core.store.location import Location

    loc = Location.of(root)
    manifest.created_unix_s = manifest.created_unix_s or time.time()
    loc.put_bytes(MANIFEST_NAME, manifest.to_json().encode("utf-8"))
    return loc.path(MANIFEST_NAME)

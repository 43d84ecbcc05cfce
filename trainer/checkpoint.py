"""Training checkpoints: one directory per epoch, verified before use.

Layout of ``RUN_DIR/epoch_NNNN/`` (Ray Train persists the directory under that name)::

    state.pt    torch.save of {model, optimizer, scheduler, epoch, step, rng, config}
    meta.json   {"format": 1, "epoch", "step", "sha256" of state.pt, "bytes", "metrics"}

``meta.json`` is written last, so a directory without it (a crash mid-write) is incomplete.
Loading checks the size and sha256 of ``state.pt`` first, then ``torch.load(weights_only=True)``:
a checkpoint from elsewhere can hold tensors and plain containers only, never code.

Where a checkpoint (or a run directory) is given, a *location* is accepted: a local path, a
``pyarrow.fs`` URI (``s3://bucket/runs/gru/epoch_0003``, ``file:///…``, as the clip store
takes), or a ``(pyarrow FileSystem, path)`` pair (what Ray Train's ``Checkpoint`` holds). Local
paths are read in place; from anywhere else ``save`` uploads state.pt first and meta.json last,
and ``load`` downloads state.pt to a temporary file, verifies it, loads it and deletes it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, TypeAlias
from urllib.parse import quote, unquote, urlsplit, urlunsplit

import pyarrow.fs as pafs
import torch

from core.errors import PoseConvGRUError
from core.store.location import filesystem_from_uri
from core.store.retry import scheme_of

FORMAT = 1
STATE = "state.pt"
META = "meta.json"
NAME = re.compile(r"^epoch_(\d{4,})$")

Location: TypeAlias = "str | Path | tuple[pafs.FileSystem, str]"


class CheckpointError(PoseConvGRUError):
    """A checkpoint is missing, truncated, corrupt or not one of ours."""


class IncompleteCheckpointError(CheckpointError):
    """state.pt is missing, or its size or sha256 does not (yet) match meta.json: a checkpoint
    still being copied looks like this (Ray may copy meta.json first), and so does a damaged
    one; a reader that can wait tries again before calling it damaged."""


class DamagedMetaError(CheckpointError):
    """meta.json is there but not one this project wrote: not JSON (damaged, cut short), not
    an object, or a field missing or of another type. Written last and whole (renamed into
    place, or one object-store upload), it is never seen half-written from this project's own
    writers; Ray Train's copy into a local storage path may be, for a moment."""


def dir_name(epoch: int) -> str:
    return f"epoch_{epoch:04d}"


# ------------------------------------------------------------------------------------------
# Locations: local paths, pyarrow.fs URIs, (filesystem, path) pairs


def is_uri(location: Location) -> bool:
    """True for a ``scheme://`` URI (``file://`` included): a location pyarrow resolves."""
    return isinstance(location, str) and "://" in location


def resolve(location: Location) -> tuple[pafs.FileSystem, str]:
    """``(filesystem, path)`` of a location, as the clip store reader resolves its URIs; a
    local path stays on ``LocalFileSystem`` (made absolute)."""
    if isinstance(location, tuple):
        fs, path = location
        return fs, path.rstrip("/")
    if is_uri(location):
        fs, path = filesystem_from_uri(location)
        return fs, path.rstrip("/")
    return pafs.LocalFileSystem(), str(Path(location).resolve())


def join(location: Location, *parts: str) -> Location:
    """``location / parts`` of the same kind; a URI keeps its query (``?region=…``)."""
    if isinstance(location, tuple):
        fs, path = location
        return fs, "/".join([path.rstrip("/"), *parts])
    if is_uri(location):
        u = urlsplit(location)
        path = "/".join([u.path.rstrip("/"), *(quote(p, safe="") for p in parts)])
        return urlunsplit(u._replace(path=path))
    return Path(location).joinpath(*parts)


def parent(location: Location) -> Location:
    """The location one level up (a URI keeps its scheme, bucket and query)."""
    if isinstance(location, tuple):
        fs, path = location
        return fs, path.rstrip("/").rpartition("/")[0]
    if is_uri(location):
        u = urlsplit(location)
        return urlunsplit(u._replace(path=u.path.rstrip("/").rpartition("/")[0]))
    return Path(location).parent


def name(location: Location) -> str:
    """The last component: ``epoch_0003`` of ``s3://bucket/runs/gru/epoch_0003``."""
    if isinstance(location, tuple):
        return location[1].rstrip("/").rpartition("/")[2]
    if is_uri(location):  # decoded, as pyarrow decodes the path ("my%20run": "my run")
        return unquote(urlsplit(location).path.rstrip("/").rpartition("/")[2])
    return Path(location).name


def describe(location: Location) -> str:
    """The location as messages name it (a pair as ``type://path``: ``s3://bucket/…``)."""
    if isinstance(location, tuple):
        fs, path = location
        return f"{scheme_of(fs)}://{path}"
    return str(location)


def exists(location: Location) -> bool:
    fs, path = resolve(location)
    return fs.get_file_info(path).type != pafs.FileType.NotFound


def write_text(location: Location, text: str) -> None:
    """Write one small file (config.toml, a marker), creating its directory."""
    fs, path = resolve(location)
    fs.create_dir(path.rpartition("/")[0], recursive=True)
    with fs.open_output_stream(path) as f:
        f.write(text.encode("utf-8"))


def download(location: Location, local: str | Path) -> bool:
    """Copy the file at ``location`` to the local path ``local``; False when there is none."""
    fs, path = resolve(location)
    if fs.get_file_info(path).type != pafs.FileType.File:
        return False
    Path(local).parent.mkdir(parents=True, exist_ok=True)
    pafs.copy_files(
        path, str(local), source_filesystem=fs, destination_filesystem=pafs.LocalFileSystem()
    )
    return True


def publish(local_dir: str | Path, destination: Location, names: list[str]) -> None:
    """Copy the files or folders ``names`` of ``local_dir`` to ``destination`` (replacing
    them), in that order; names not in ``local_dir`` are left out."""
    fs, root = resolve(destination)
    local_dir = Path(local_dir)
    for n in names:
        src = local_dir / n
        # File by file: copy_files of a folder does not create the folders it writes into on
        # every filesystem (LocalFileSystem, file:// included).
        for f in sorted(src.rglob("*")) if src.is_dir() else [src] if src.exists() else []:
            if f.is_file():
                rel = f.relative_to(local_dir).as_posix()
                fs.create_dir(f"{root}/{rel}".rpartition("/")[0], recursive=True)
                pafs.copy_files(
                    str(f),
                    f"{root}/{rel}",
                    source_filesystem=pafs.LocalFileSystem(),
                    destination_filesystem=fs,
                )


def work_dir(run_dir: Location) -> Path:
    """The local folder for a run's files written as they grow (metrics.jsonl, tensorboard/,
    eval trajectories): the run directory itself when it is a path, else (a URI)
    ``$TMPDIR/poseconvgru-runs/NAME-HASH`` (HASH: of the URI, so two runs of one name never
    share it), copied to the run directory after every epoch. A ``file://`` URI is staged
    like ``s3://``: one code path, the one the tests exercise."""
    if not is_uri(run_dir) and not isinstance(run_dir, tuple):
        return Path(run_dir)
    tag = hashlib.sha1(describe(run_dir).encode()).hexdigest()[:8]
    return Path(tempfile.gettempdir()) / "poseconvgru-runs" / f"{name(run_dir)}-{tag}"


# ------------------------------------------------------------------------------------------
# Checkpoints


def sha256_of(path: str | Path) -> tuple[str, int]:
    """(hex sha256, size in bytes) of a local file, read in 4 MiB blocks."""
    h, n = hashlib.sha256(), 0
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


def verify_file(
    path: str | Path, record: dict, record_name: str, error=None, where: str | None = None
) -> None:
    """``path``'s size and sha256 against ``record["bytes"]`` and ``record["sha256"]`` (a
    checkpoint's meta.json, a model package's manifest): ``error`` (default
    :class:`IncompleteCheckpointError`) naming the file (as ``where``, default ``path``: a
    download is named by its source) and what differs otherwise. The one check of a written
    file against what its writer recorded, for checkpoints and packages."""
    error = error or IncompleteCheckpointError
    where = where or str(path)
    digest, size = sha256_of(path)
    if size != record["bytes"]:
        raise error(
            f"{where}: {size} bytes, but {record_name} says {record['bytes']} (it was written "
            "with that many): truncated or still being copied"
        )
    if digest != record["sha256"]:
        raise error(f"{where}: sha256 does not match {record_name}: the file is corrupt")


def _save_local(d: Path, state: dict[str, Any], metrics: dict | None) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / (STATE + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, d / STATE)
    digest, size = sha256_of(d / STATE)
    meta = {
        "format": FORMAT,
        "epoch": int(state["epoch"]),
        "step": int(state["step"]),
        "sha256": digest,
        "bytes": size,
        "metrics": metrics or {},
    }
    (d / (META + ".tmp")).write_text(json.dumps(meta, indent=1))
    os.replace(d / (META + ".tmp"), d / META)
    return d


def save(directory: Location, state: dict[str, Any], metrics: dict | None = None) -> Location:
    """Write ``state`` (must hold ``epoch`` and ``step``) into ``directory``; meta.json last.
    A URI is written locally first, then uploaded (:func:`upload`)."""
    if not is_uri(directory) and not isinstance(directory, tuple):
        return _save_local(Path(directory), state, metrics)
    with tempfile.TemporaryDirectory(prefix="ckpt-") as tmp:
        _save_local(Path(tmp), state, metrics)
        upload(tmp, directory)
    return directory


def upload(local_dir: str | Path, directory: Location) -> None:
    """Copy the checkpoint in ``local_dir`` to ``directory``: an old meta.json there is deleted
    first, state.pt goes up next and meta.json last, so an upload cut short never looks whole."""
    fs, root = resolve(directory)
    fs.create_dir(root, recursive=True)
    if fs.get_file_info(f"{root}/{META}").type != pafs.FileType.NotFound:
        fs.delete_file(f"{root}/{META}")
    for n in (STATE, META):
        pafs.copy_files(
            str(Path(local_dir) / n),
            f"{root}/{n}",
            source_filesystem=pafs.LocalFileSystem(),
            destination_filesystem=fs,
        )


META_FIELDS = {"epoch": int, "step": int, "sha256": str, "bytes": int}
"""What every reader of a meta.json takes from it (besides ``format`` and the optional
``metrics`` object), with its type; :func:`read_meta` refuses one without them."""

DAMAGED_ADVICE = (
    "the checkpoint cannot be verified: use another epoch's (a resumed run skips this one and "
    "trains its epoch again)"
)


def read_meta(directory: Location) -> dict:
    """The checkpoint's meta.json; :class:`CheckpointError` when there is none (incomplete),
    :class:`DamagedMetaError` when it is not one this project wrote (not JSON, cut short, a
    field missing or of another type), naming the file and the field."""
    fs, root = resolve(directory)
    where = describe(directory)
    meta_at = describe(join(directory, META))
    try:
        with fs.open_input_stream(f"{root}/{META}") as f:
            data = f.read()
    except FileNotFoundError:
        raise CheckpointError(
            f"{where}: no {META}: the checkpoint is incomplete (written by a run that crashed?)"
        ) from None
    except OSError as exc:
        # Object stores may report a missing key as a plain OSError.
        if fs.get_file_info(f"{root}/{META}").type == pafs.FileType.NotFound:
            raise CheckpointError(
                f"{where}: no {META}: the checkpoint is incomplete (written by a run that crashed?)"
            ) from None
        raise CheckpointError(f"{meta_at}: unreadable ({exc})") from None
    try:
        meta = json.loads(data)
    except ValueError as exc:  # UnicodeDecodeError included: binary bytes
        raise DamagedMetaError(
            f"{meta_at}: not JSON ({exc}; {len(data)} bytes): damaged or cut short; "
            f"{DAMAGED_ADVICE}"
        ) from None
    if not isinstance(meta, dict):
        raise DamagedMetaError(
            f"{meta_at}: a JSON {type(meta).__name__}, not an object: not a {META} this project "
            f"wrote; {DAMAGED_ADVICE}"
        )
    if "format" in meta and meta["format"] != FORMAT:  # another layout: its fields may differ
        raise CheckpointError(
            f"{where}: checkpoint format {meta.get('format')!r}, expected {FORMAT}"
        )
    _check_fields(meta, meta_at)
    return meta


def _check_fields(meta: dict, meta_at: str) -> None:
    """:class:`DamagedMetaError` for a field of :data:`META_FIELDS` that ``meta`` lacks or
    holds as another type (or out of range), or a ``metrics`` that is not an object."""
    missing = [k for k in ("format", *META_FIELDS) if k not in meta]
    if missing:
        raise DamagedMetaError(
            f"{meta_at}: no {', '.join(map(repr, missing))} (it has {', '.join(map(repr, meta))})"
            f": damaged, or not a {META} this project wrote; {DAMAGED_ADVICE}"
        )
    for key, kind in META_FIELDS.items():
        v = meta[key]
        ok = isinstance(v, kind) and not isinstance(v, bool)
        if ok and kind is int:
            ok = v >= 0
        if ok and key == "sha256":
            ok = len(v) == 64 and all(c in "0123456789abcdef" for c in v)
        if not ok:
            want = "64 hex digits" if key == "sha256" else "an integer >= 0"
            raise DamagedMetaError(
                f"{meta_at}: {key!r} is {repr(v)[:40]}, expected {want}; {DAMAGED_ADVICE}"
            )
    if not isinstance(meta.get("metrics", {}), dict):
        raise DamagedMetaError(
            f"{meta_at}: 'metrics' is {repr(meta['metrics'])[:40]}, expected an object; "
            f"{DAMAGED_ADVICE}"
        )


def load(directory: Location, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The verified state of a checkpoint directory, or :class:`CheckpointError` saying why not."""
    meta = read_meta(directory)
    fs, root = resolve(directory)
    where = describe(join(directory, STATE))
    info = fs.get_file_info(f"{root}/{STATE}")
    if info.type != pafs.FileType.File:
        raise IncompleteCheckpointError(f"{describe(directory)}: {STATE} is missing")
    if info.size != meta["bytes"]:  # before any download: a truncated upload costs one stat
        raise IncompleteCheckpointError(
            f"{where}: {info.size} bytes, but the checkpoint was written with {meta['bytes']}: "
            "truncated"
        )
    if isinstance(fs, pafs.LocalFileSystem):
        return _verified_load(Path(root) / STATE, where, meta, map_location)
    tmp = Path(tempfile.mkdtemp(prefix="ckpt-load-"))
    try:
        local = tmp / STATE
        try:
            pafs.copy_files(
                f"{root}/{STATE}",
                str(local),
                source_filesystem=fs,
                destination_filesystem=pafs.LocalFileSystem(),
            )
        except OSError as exc:
            raise CheckpointError(f"{where}: download failed ({exc})") from None
        return _verified_load(local, where, meta, map_location)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _verified_load(path: Path, where: str, meta: dict, map_location) -> dict[str, Any]:
    verify_file(path, meta, META, where=where)
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # pickle/zip errors, or an object weights_only refuses
        raise CheckpointError(f"{where}: {refusal(exc)}") from None


def listed(run_dir: Location) -> list[Location]:
    """Checkpoint directories of a run, newest epoch first (complete or not), as locations of
    ``run_dir``'s kind: paths of a local path, URIs of a URI."""
    fs, root = resolve(run_dir)
    try:
        infos = fs.get_file_info(pafs.FileSelector(root, allow_not_found=True))
    except NotADirectoryError:
        return []
    found = [
        (int(m.group(1)), i.base_name)
        for i in infos
        if i.type == pafs.FileType.Directory and (m := NAME.match(i.base_name))
    ]
    return [join(run_dir, n) for _, n in sorted(found, reverse=True)]


def newest_valid(run_dir: Location, log=print) -> tuple[Location, dict] | None:
    """(directory, state) of the newest checkpoint that loads; broken ones are named and
    skipped (a resume falls back to the one before)."""
    for d in listed(run_dir):
        try:
            return d, load(d)
        except CheckpointError as exc:
            log(f"trainer: skipping checkpoint {name(d)}: {exc}")
    return None


def encoder_weights(model: torch.nn.Module, directory: Location) -> list[str]:
    """Load the encoder weights of checkpoint ``directory`` whose names and shapes match
    ``model``'s (the paper's onlyCNN -> PoseConvGRU initialisation); the names loaded."""
    state = load(directory)["model"]
    own = model.state_dict()
    take = {
        k: v
        for k, v in state.items()
        if k.startswith("encoder.") and k in own and own[k].shape == v.shape
    }
    if not take:
        raise CheckpointError(
            f"{describe(directory)}: no encoder weight matches this model (other width or "
            "architecture?)"
        )
    model.load_state_dict(take, strict=False)
    return sorted(take)


# ------------------------------------------------------------------------------------------
# Retention: the newest N, and never the best


def retained(
    epochs: dict[int, float | None],
    keep: int,
    scores: dict[int, float] | None = None,
    pending: set[int] = frozenset(),
) -> set[int]:
    """The epochs to keep of a run whose complete checkpoints are ``epochs`` (epoch ->
    validation loss, None if it has none): the newest ``keep`` (0: all), the best by the eval
    service's score (``scores``: epoch -> mean t_rel, lower is better), the best by validation
    loss, and every epoch the eval service has not finished scoring (``pending``: a score that
    may still come must find its checkpoint). Ties go to the earlier epoch, as the eval
    database's best epoch does."""
    if keep <= 0:
        return set(epochs)
    keep_set = set(sorted(epochs, reverse=True)[:keep]) | (pending & set(epochs))
    scored = {e: s for e, s in (scores or {}).items() if e in epochs and s is not None}
    if scored:
        keep_set.add(min(scored, key=lambda e: (scored[e], e)))
    losses = {e: v for e, v in epochs.items() if v is not None and v == v}
    if losses:
        keep_set.add(min(losses, key=lambda e: (losses[e], e)))
    return keep_set


def prune(
    run_dir: Location,
    keep: int,
    scores: dict[int, float] | None = None,
    settled: set[int] | None = None,
    log=print,
) -> list[int]:
    """Delete the run's complete checkpoints that :func:`retained` does not keep; the epochs
    deleted. ``scores`` and ``settled`` come from the eval service (mean t_rel per scored
    epoch; the epochs it has finished with, scored or failed); with an eval service, every
    epoch not settled yet is pending and kept. ``settled`` None: no eval service. meta.json
    goes first, so a deletion cut short leaves an incomplete checkpoint (skipped by every
    reader), never one that looks whole. Incomplete ones (no meta.json: being written now) are
    left alone."""
    if keep <= 0:
        return []
    found: dict[int, tuple[Location, float | None]] = {}
    for d in listed(run_dir):
        try:
            meta = read_meta(d)
        except CheckpointError:
            continue
        found[int(meta["epoch"])] = (d, (meta.get("metrics") or {}).get("val_loss"))
    pending = set(found) - settled if settled is not None else set()
    keep_set = retained({e: v for e, (_, v) in found.items()}, keep, scores, pending)
    gone = []
    for epoch in sorted(set(found) - keep_set):
        fs, root = resolve(found[epoch][0])
        try:
            fs.delete_file(f"{root}/{META}")
            fs.delete_dir(root)
        except OSError as exc:  # another pruner got there first, or storage hiccup: next time
            log(f"trainer: could not delete checkpoint {dir_name(epoch)}: {exc}")
            continue
        gone.append(epoch)
    return gone


def refusal(exc: Exception) -> str:
    """Why ``torch.load(weights_only=True)`` refused a file, without torch's advice to retry
    with ``weights_only=False``: that runs whatever code the file holds, the one thing not to
    do with a checkpoint of unknown origin. Keeps torch's reason (the blocked global)."""
    advice = ("weights_only", "safe_globals", "documentation of torch.load", "trust")
    sentences = re.split(r"(?<=[.!?])\s+|\n+", str(exc))
    reason = [t.strip() for t in sentences if t.strip() and not any(a in t for a in advice)]
    detail = "; ".join(reason) or type(exc).__name__
    return (
        f"refused: it holds more than tensors and plain values ({detail}). Nothing of it was "
        "run. It is not a checkpoint this project wrote; do not load it with pickle "
        "(weights_only=False) unless you know who made it"
    )

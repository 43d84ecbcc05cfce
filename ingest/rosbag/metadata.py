"""A rosbag2 folder as ``ros2 bag record`` leaves it: ``metadata.yaml`` plus one file per split.

``metadata.yaml`` holds ``rosbag2_bagfile_information``: ``version``, ``storage_identifier``
(``mcap`` or ``sqlite3``), ``relative_file_paths`` (the splits, in recording order),
``compression_format`` / ``compression_mode`` and ``topics_with_message_count``. The splits
are one recording: one sequence, messages merged by time across them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ingest.errors import IngestError

__all__ = ["BagFolder", "RecordingError", "is_bag_folder", "read_bag_folder"]

METADATA = "metadata.yaml"
STORAGES = ("mcap", "sqlite3")


class RecordingError(IngestError):
    """A recording (rosbag2 folder, ROS 1 bag) is incomplete or not one this code reads."""


@dataclass(frozen=True)
class BagFolder:
    """A rosbag2 folder. ``files``: its splits in order (each checked to exist);
    ``topics``: topic -> (message type, message count) as metadata.yaml states them."""

    path: Path
    storage: str
    files: tuple[Path, ...]
    version: int
    compression_format: str
    compression_mode: str
    topics: dict[str, tuple[str, int]]

    @property
    def name(self) -> str:
        return self.path.name


def is_bag_folder(path: Path) -> bool:
    """True for a folder that holds a metadata.yaml or the split files of a recording."""
    path = Path(path)
    if not path.is_dir():
        return False
    if (path / METADATA).is_file():
        return True
    return any(path.glob("*.mcap")) or any(path.glob("*.db3"))


def read_bag_folder(path: str | Path) -> BagFolder:
    """The folder's metadata and split files, or :class:`RecordingError` naming the file and
    what is wrong (no metadata.yaml, not a rosbag2 metadata file, a split file missing, a
    storage this code does not read)."""
    import yaml

    path = Path(path)
    meta = path / METADATA
    if not meta.is_file():
        found = sorted(p.name for p in path.glob("*.mcap")) + sorted(
            p.name for p in path.glob("*.db3")
        )
        has = f" (it holds {', '.join(found)})" if found else ""
        raise RecordingError(
            f"{meta}: no such file: a rosbag2 folder{has} needs the metadata.yaml that ros2 bag "
            f"record writes; rebuild it with `ros2 bag reindex {path}`, or give the .mcap file itself"
        )
    try:
        doc = yaml.safe_load(meta.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise RecordingError(
            f"{meta}: not readable as YAML ({type(exc).__name__}: {str(exc).splitlines()[0]}); rebuild it with `ros2 bag reindex {path}`"
        ) from None
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise RecordingError(
            f"{meta}: not a rosbag2 metadata file (no rosbag2_bagfile_information); rebuild it with `ros2 bag reindex {path}`"
        )
    storage = str(info.get("storage_identifier") or "")
    if storage not in STORAGES:
        raise RecordingError(
            f"{meta}: storage_identifier {storage!r} is not one this code reads ({', '.join(STORAGES)}); convert the recording with `ros2 bag convert`"
        )
    rel = info.get("relative_file_paths") or [f.get("path") for f in info.get("files") or []]
    if not rel or not all(isinstance(r, str) and r for r in rel):
        raise RecordingError(f"{meta}: relative_file_paths lists no files")
    files = []
    for k, r in enumerate(rel):
        f = path / r
        if not f.is_file():
            raise RecordingError(
                f"{f}: no such file: metadata.yaml lists it as split {k + 1} of {len(rel)}; restore it, "
                f"or rebuild metadata.yaml from the files that are there with `ros2 bag reindex {path}`"
            )
        files.append(f)
    topics = {}
    for entry in info.get("topics_with_message_count") or []:
        tm = (entry or {}).get("topic_metadata") or {}
        if tm.get("name"):
            topics[str(tm["name"])] = (str(tm.get("type", "")), int(entry.get("message_count", 0)))
    return BagFolder(
        path=path,
        storage=storage,
        files=tuple(files),
        version=int(info.get("version") or 0),
        compression_format=str(info.get("compression_format") or ""),
        compression_mode=str(info.get("compression_mode") or ""),
        topics=topics,
    )

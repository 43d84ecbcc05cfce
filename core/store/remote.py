"""Reading shards on object storage: range reads through a bounded on-disk cache per node.

A version-2 shard holds one frame per record batch, and an Arrow IPC file ends with a footer
that says where each batch lies. :class:`RangeFile` hands pyarrow a seekable file whose reads
become ranged GETs (``pyarrow.fs`` ``read_at``), so a clip costs the footer once per shard and
then exactly its frames' bytes, never the whole shard.

Every range fetched is kept in a :class:`ShardCache`: files under one folder per node
(``$POSECONVGRU_CACHE``, default ``~/.cache/poseconvgru/shards``), keyed by the shard's sha256
(content-addressed: valid across stores, runs and processes) and the range. Each DataLoader
worker and each rank on the node shares it; when it grows past its bound the least recently
used ranges are deleted. Entries are written to a temporary name and renamed, so a process
killed mid-write leaves no half entry that another would read.

``fetch_stats()`` counts, for this process, the bytes and requests that went to the remote
filesystem and the bytes served from the cache (``bench/store.py`` prints the ratio).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pyarrow.fs as pafs

from core.store.retry import RangedReader

DEFAULT_CACHE_BYTES = 20 * 2**30
CACHE_ENV = "POSECONVGRU_CACHE"
CACHE_BYTES_ENV = "POSECONVGRU_CACHE_GB"

_stats = {"fetched_bytes": 0, "requests": 0, "cached_bytes": 0}
_stats_lock = threading.Lock()


def fetch_stats() -> dict[str, int]:
    """This process's remote reads: ``fetched_bytes`` and ``requests`` sent to the filesystem,
    ``cached_bytes`` served from the on-disk cache instead."""
    with _stats_lock:
        return dict(_stats)


def reset_fetch_stats() -> None:
    with _stats_lock:
        for k in _stats:
            _stats[k] = 0


def _count(key: str, n: int) -> None:
    with _stats_lock:
        _stats[key] += n


def default_cache_dir() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "poseconvgru" / "shards")


def default_cache_bytes() -> int:
    gb = os.environ.get(CACHE_BYTES_ENV)
    return int(float(gb) * 2**30) if gb else DEFAULT_CACHE_BYTES


class ShardCache:
    """Byte ranges of remote shards on local disk, at most ``max_bytes`` (approximately: each
    process tracks what it adds and trims the folder when its count passes the bound)."""

    def __init__(self, root: str | Path | None = None, max_bytes: int | None = None):
        self._given = (root, max_bytes)
        self.root = Path(root) if root is not None else default_cache_dir()
        self.max_bytes = default_cache_bytes() if max_bytes is None else int(max_bytes)
        self._size: int | None = None  # bytes in the folder, as this process last counted
        self._lock = threading.Lock()

    def __getstate__(self) -> dict:
        # What was given, not what it resolved to: a default cache sent to a worker on another
        # node is that node's default ($POSECONVGRU_CACHE there), not this one's folder.
        return {"root": self._given[0], "max_bytes": self._given[1]}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["root"], state["max_bytes"])

    def _path(self, key: str, offset: int, length: int) -> Path:
        return self.root / key[:2] / key / f"{offset}-{length}"

    def get(self, key: str, offset: int, length: int) -> bytes | None:
        path = self._path(key, offset, length)
        try:
            data = path.read_bytes()
        except OSError:
            return None
        if len(data) != length:  # never written short (renamed whole), but be sure
            return None
        try:
            os.utime(path)  # recently used: the last to be evicted
        except OSError:
            pass
        return data

    def put(self, key: str, offset: int, length: int, data: bytes) -> None:
        if self.max_bytes <= 0 or len(data) > self.max_bytes:
            return
        path = self._path(key, offset, length)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, path)
        except OSError:
            return  # a full or read-only disk only costs the cache, never the read
        with self._lock:
            if self._size is None:
                self._size = self.size()
            else:
                self._size += len(data)
            over = self._size > self.max_bytes
        if over:
            self.trim()

    def size(self) -> int:
        """Bytes in the cache folder now (all processes' entries)."""
        return sum(size for _, size, _ in self._entries())

    def _entries(self) -> list[tuple[float, int, Path]]:
        out = []
        for dirpath, _, files in os.walk(self.root):
            for name in files:
                p = Path(dirpath) / name
                try:
                    st = p.stat()
                except OSError:
                    continue  # evicted by another process meanwhile
                out.append((st.st_mtime, st.st_size, p))
        return out

    def trim(self, to_fraction: float = 0.8) -> None:
        """Delete the least recently used entries until the folder holds ``to_fraction`` of the
        bound (some room, so that the next puts do not each walk the folder again)."""
        entries = sorted(self._entries(), key=lambda e: e[0])
        total = sum(e[1] for e in entries)
        target = int(self.max_bytes * to_fraction)
        for _, size, path in entries:
            if total <= target:
                break
            try:
                path.unlink()
                total -= size
            except OSError:
                pass
        with self._lock:
            self._size = total


class RangeFile(RangedReader):
    """A read-only, seekable view of one remote file whose reads are ranged GETs, through
    ``cache`` under ``key`` (the shard's sha256). ``size`` comes from the manifest, so opening
    it sends no request at all; the first read opens the remote file (one HEAD request: pyarrow's
    ``open_input_file`` takes a path only)."""

    def __init__(
        self,
        fs: pafs.FileSystem,
        path: str,
        size: int,
        key: str,
        cache: ShardCache | None,
    ):
        super().__init__(size)
        self.fs, self.path, self.key, self.cache = fs, path, key, cache
        self._remote = None

    def _read_at(self, offset: int, n: int) -> bytes:
        if self.cache is not None:
            data = self.cache.get(self.key, offset, n)
            if data is not None:
                _count("cached_bytes", n)
                return data
        if self._remote is None:
            self._remote = self.fs.open_input_file(self.path)
        data = self._remote.read_at(n, offset)
        data = data if isinstance(data, bytes) else data.to_pybytes()
        _count("fetched_bytes", len(data))
        _count("requests", 1)
        if len(data) != n:
            raise OSError(
                f"{self.path}: asked for bytes {offset}..{offset + n - 1}, got {len(data)}: "
                "the object is shorter than the manifest says"
            )
        if self.cache is not None:
            self.cache.put(self.key, offset, n, data)
        return data

    def close(self) -> None:
        if self._remote is not None:
            self._remote.close()
            self._remote = None
        super().close()

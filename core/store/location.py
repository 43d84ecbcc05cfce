"""Where a store lives: a local folder or a ``pyarrow.fs`` URI (``s3://bucket/store``).

Writers go through :class:`Location` so the same guarantees hold on both: a file appears whole
or not at all. Locally that is a temporary name, fsync and rename. Object storage has no
rename, but an object becomes visible only when its upload completes (a single PUT, or the
last part of a multipart upload), so files are uploaded straight to their final names.

URIs are never passed through ``pathlib.Path``: it folds ``s3://b/x`` into the local relative
path ``s3:/b/x``.
"""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import pyarrow.fs as pafs

from core.errors import StoreError
from core.store.retry import retrying

TMP_SUFFIX = ".tmp"
_CHUNK = 1 << 22


def is_uri(where: str | Path) -> bool:
    return "://" in str(where)


def filesystem_from_uri(uri: str) -> tuple[pafs.FileSystem, str]:
    """``pyarrow.fs.FileSystem.from_uri``, except that an ``s3://`` URI with an endpoint in the
    environment (``AWS_ENDPOINT_URL_S3`` or ``AWS_ENDPOINT_URL``: MinIO, a local server) and none
    in its query goes to that endpoint with the environment's region (``AWS_REGION``,
    ``AWS_DEFAULT_REGION``, else us-east-1). from_uri would first ask AWS itself for the bucket's
    region (a HeadBucket to amazonaws.com), which fails where AWS is not reachable.

    A remote filesystem comes wrapped by :func:`core.store.retry.retrying`: its calls ride out
    an outage of ``POSECONVGRU_STORAGE_RETRY_S`` seconds (default 60)."""
    split = urlsplit(uri)
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    query = dict(parse_qsl(split.query))
    if split.scheme == "s3" and endpoint and not {"endpoint_override", "region"} & set(query):
        ep = urlsplit(endpoint if "://" in endpoint else f"https://{endpoint}")
        region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION") or "us-east-1"
        query.update(endpoint_override=ep.netloc, scheme=ep.scheme or "https", region=region)
        uri = urlunsplit(split._replace(query=urlencode(query)))
    fs, path = pafs.FileSystem.from_uri(uri)
    return retrying(fs, split.scheme), path


def resolve(where: str | Path) -> tuple[pafs.FileSystem, str]:
    """(filesystem, root path in it) of a local path or URI; local paths made absolute."""
    where = str(where)
    if is_uri(where):
        try:
            fs, path = filesystem_from_uri(where)
        except (ValueError, OSError) as e:  # pyarrow's ArrowInvalid is a ValueError
            raise StoreError(f"{where}: not a usable storage URI ({e})") from None
        return fs, path.rstrip("/")
    if str(where).startswith(("s3:", "gs:", "gcs:", "hdfs:", "abfs:")):
        # "s3:/bucket/x": a URI that lost a slash (a shell variable, a Path() somewhere)
        raise StoreError(
            f"{where}: looks like a storage URI missing a slash; write s3://bucket/path"
        )
    return pafs.LocalFileSystem(), str(Path(where).resolve())


class Location:
    """A store root. ``rel`` paths are '/'-separated, relative to the root."""

    def __init__(self, where: str | Path):
        # as the user wrote it (a local path as Path prints it), for messages
        self.uri = str(where) if is_uri(where) else str(Path(where))
        self.fs, self.root = resolve(where)
        self.local = isinstance(self.fs, pafs.LocalFileSystem)

    @classmethod
    def of(cls, where: str | Path | Location) -> Location:
        """``where`` itself when it is a Location already, else the Location of it."""
        return where if isinstance(where, Location) else cls(where)

    def __repr__(self) -> str:
        return f"Location({self.uri!r})"

    def __str__(self) -> str:
        return self.uri

    @property
    def absolute(self) -> str:
        """What to hand a process that may run elsewhere (another cwd, another node): the
        absolute path of a local folder, else the URI."""
        return self.root if self.local else self.uri

    def __getstate__(self) -> dict:
        return {"uri": self.uri}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["uri"])

    def path(self, rel: str) -> str:
        return f"{self.root}/{rel}" if rel else self.root

    def local_path(self, rel: str = "") -> Path:
        if not self.local:
            raise StoreError(f"{self.uri}: not a local folder")
        return Path(self.path(rel))

    def ensure_root(self) -> None:
        if self.local:
            Path(self.root).mkdir(parents=True, exist_ok=True)
        else:
            self.fs.create_dir(self.root, recursive=True)  # a bucket must exist already

    # -- reading -------------------------------------------------------------------------------

    def exists(self, rel: str) -> bool:
        return self.fs.get_file_info(self.path(rel)).type == pafs.FileType.File

    def read_bytes(self, rel: str) -> bytes | None:
        """The file's bytes, or None when there is none."""
        try:
            with self.fs.open_input_stream(self.path(rel)) as f:
                return f.read()
        except FileNotFoundError:
            return None
        except OSError:
            if not self.exists(rel):
                return None
            raise

    def list(self, prefix: str) -> dict[str, int]:
        """Every file under folder ``prefix`` (recursively): rel path -> size in bytes."""
        selector = pafs.FileSelector(self.path(prefix), recursive=True, allow_not_found=True)
        out = {}
        for info in self.fs.get_file_info(selector):
            if info.type == pafs.FileType.File:
                out[info.path[len(self.root) + 1 :]] = info.size
        return out

    # -- writing -------------------------------------------------------------------------------

    def put_bytes(self, rel: str, data: bytes) -> None:
        """Write a file whole or not at all (see the module docstring)."""
        if not self.local:
            with self.fs.open_output_stream(self.path(rel)) as f:
                f.write(data)
            return
        final = Path(self.path(rel))
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(final.name + TMP_SUFFIX)
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        fsync_dir(final.parent)

    def put_file(self, local: Path, rel: str) -> None:
        """Upload a finished local file to ``rel`` (object storage only)."""
        with open(local, "rb") as src, self.fs.open_output_stream(self.path(rel)) as dst:
            while chunk := src.read(_CHUNK):
                dst.write(chunk)

    def delete(self, rel: str) -> None:
        try:
            self.fs.delete_file(self.path(rel))
        except (FileNotFoundError, OSError):
            pass

    def delete_dir(self, rel: str) -> None:
        try:
            self.fs.delete_dir(self.path(rel))
        except (FileNotFoundError, OSError):
            pass


def fsync_dir(path: Path) -> None:
    # A rename is only durable once the directory entry is on disk.
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)

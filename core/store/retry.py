"""Object storage that blinks: every call to a remote filesystem retried through one wrapper.

:func:`retrying` wraps a ``pyarrow.fs`` filesystem (S3, GCS...) in a ``PyFileSystem`` whose
every call, and every read and upload of the files it opens, is retried on a transient error
(a refused or reset connection, a timeout, HTTP 5xx, throttling) with a bounded exponential
back-off: 0.5 s, 1 s, 2 s... at most 8 s apart, for ``POSECONVGRU_STORAGE_RETRY_S`` seconds of
outage per call (default 60; 0 never retries). Past that the call fails with one line naming
the URI, the error and what to do. A missing bucket or refused credentials is not retried:
one line at once.

Every writer and reader of the project gets its filesystem from
:func:`core.store.location.filesystem_from_uri`, which applies this: one place, not per call
site. pyarrow's own client retries three times in ~6 s (``AwsStandardS3RetryStrategy``); this
sits above it because that strategy is bounded by attempts, not by time, and
``FileSystem.from_uri`` takes no retry setting.

Uploads are buffered (in memory up to 16 MiB, then in a temporary file) and sent when the
file is closed, so a retried upload sends the whole object again: an object appears whole or
not at all, as before. Reads are ranged reads at an offset, so a retried read asks for the
same bytes again.
"""

from __future__ import annotations

import io
import logging
import os
import re
import tempfile
import time

import pyarrow as pa
import pyarrow.fs as pafs

from core.errors import StoreError

RETRY_ENV = "POSECONVGRU_STORAGE_RETRY_S"
DEFAULT_RETRY_S = 60.0
FIRST_DELAY_S = 0.5
MAX_DELAY_S = 8.0
_SPOOL_BYTES = 16 << 20

log = logging.getLogger("poseconvgru.storage")


class StorageUnavailable(StoreError):
    """Object storage stayed unreachable for the whole retry budget."""


class StorageAccessError(StoreError):
    """The bucket does not exist or the credentials are refused: retrying cannot help."""


# What AWS's C++ SDK (under pyarrow) and curl say for a fault that passes by itself.
_TRANSIENT = re.compile(
    r"NETWORK_CONNECTION|curlCode|connect to server|Connection reset|connection was reset|"
    r"Broken pipe|timed out|Timeout|REQUEST_TIMEOUT|SLOW_DOWN|SlowDown|SERVICE_UNAVAILABLE|"
    r"ServiceUnavailable|INTERNAL_FAILURE|InternalError|THROTTLING|Throttl|"
    r"HTTP response code: 5\d\d|Empty reply|Recv failure|Send failure",
    re.IGNORECASE,
)
# Faults a retry cannot fix.
_NO_BUCKET = re.compile(r"NO_SUCH_BUCKET|Bucket '[^']*' not found|bucket does not exist", re.I)
_DENIED = re.compile(
    r"ACCESS_DENIED|AccessDenied|INVALID_ACCESS_KEY_ID|InvalidAccessKeyId|"
    r"SIGNATURE_DOES_NOT_MATCH|SignatureDoesNotMatch|EXPIRED_TOKEN|ExpiredToken|"
    r"HTTP response code: 403",
    re.IGNORECASE,
)


def retry_budget_s() -> float:
    """Seconds of outage one call rides out (``POSECONVGRU_STORAGE_RETRY_S``, default 60)."""
    raw = os.environ.get(RETRY_ENV, "").strip()
    if not raw:
        return DEFAULT_RETRY_S
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not value >= 0:  # also NaN
        raise StoreError(f"{RETRY_ENV}={raw!r}: expected seconds >= 0 (0: never retry)")
    return value


def _aws_part(message: str) -> str:
    """The informative part of an SDK message: 'AWS Error X during Op: text', no details."""
    m = re.search(r"AWS Error .*?(?=; Details:|\(Request ID|$)", message)
    text = (m.group(0) if m else message).strip().rstrip(";")
    return text if len(text) <= 200 else text[:197] + "..."


def call(uri: str, what, *args):
    """``what(*args)``, retried while the error is transient (see the module docstring)."""
    start = time.monotonic()
    budget = None
    delay = FIRST_DELAY_S
    while True:
        try:
            return what(*args)
        except FileNotFoundError:
            raise
        except OSError as e:
            message = str(e)
            if _NO_BUCKET.search(message):
                bucket = uri.partition("://")[2].partition("/")[0]
                raise StorageAccessError(
                    f"{uri}: bucket {bucket!r} does not exist; create it first "
                    f"(aws s3 mb {uri.partition('://')[0]}://{bucket}) or fix the URI"
                ) from None
            if _DENIED.search(message):
                raise StorageAccessError(
                    f"{uri}: access refused ({_aws_part(message)}); check the credentials "
                    "(AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, AWS_PROFILE) and the bucket's "
                    "policy"
                ) from None
            if not _TRANSIENT.search(message):
                raise
            now = time.monotonic()
            if budget is None:  # read at the first fault: a test or a user may change it
                budget = retry_budget_s()
                if budget > 0:
                    _warn(uri, message, budget)
            deadline = start + budget  # counted from the first try: the SDK's own take ~6 s
            if now >= deadline:
                raise StorageUnavailable(
                    f"{uri}: object storage unreachable for {budget:g} s "
                    f"({_aws_part(message)}); check the endpoint and the network, then rerun "
                    f"the same command: it resumes from what was written ({RETRY_ENV} sets how "
                    "long to wait)"
                ) from None
            time.sleep(min(delay, deadline - now))
            delay = min(2 * delay, MAX_DELAY_S)


_last_warning = [0.0]


def _warn(uri: str, message: str, budget: float) -> None:
    # One line per outage and process, not one per call: parallel readers all see it.
    now = time.monotonic()
    if now - _last_warning[0] > budget:
        _last_warning[0] = now
        log.warning(
            "%s: object storage not answering (%s); retrying for up to %g s",
            uri,
            _aws_part(message),
            budget,
        )


def scheme_of(fs: pafs.FileSystem) -> str:
    """The URI scheme messages name ``fs`` by: ``s3`` for a wrapped S3 filesystem too."""
    handler = getattr(fs, "handler", None)
    return handler.scheme if isinstance(handler, RetryingHandler) else fs.type_name


def retrying(fs: pafs.FileSystem, scheme: str) -> pafs.FileSystem:
    """``fs`` with every call retried (a local filesystem is returned as it is)."""
    if isinstance(fs, (pafs.LocalFileSystem, pafs.PyFileSystem)):
        return fs
    return pafs.PyFileSystem(RetryingHandler(fs, scheme))


class RetryingHandler(pafs.FileSystemHandler):
    """The calls of ``pyarrow.fs.FileSystem``, each through :func:`call`."""

    def __init__(self, fs: pafs.FileSystem, scheme: str):
        self.fs, self.scheme = fs, scheme

    def __reduce__(self):  # pickled for Ray workers and process pools: a fresh client there
        return RetryingHandler, (self.fs, self.scheme)

    def __eq__(self, other) -> bool:
        return isinstance(other, RetryingHandler) and self.fs.equals(other.fs)

    def __ne__(self, other) -> bool:
        return not self == other

    def uri(self, path: str) -> str:
        return f"{self.scheme}://{path}"

    def get_type_name(self) -> str:
        return f"retrying+{self.fs.type_name}"

    def normalize_path(self, path):
        return self.fs.normalize_path(path)

    def get_file_info(self, paths):
        return call(self.uri(paths[0] if paths else ""), self.fs.get_file_info, paths)

    def get_file_info_selector(self, selector):
        return call(self.uri(selector.base_dir), self.fs.get_file_info, selector)

    def create_dir(self, path, recursive):
        call(self.uri(path), lambda: self.fs.create_dir(path, recursive=recursive))

    def delete_dir(self, path):
        call(self.uri(path), self.fs.delete_dir, path)

    def delete_dir_contents(self, path, missing_dir_ok=False):
        call(
            self.uri(path), lambda: self.fs.delete_dir_contents(path, missing_dir_ok=missing_dir_ok)
        )

    def delete_root_dir_contents(self):
        call(self.uri(""), lambda: self.fs.delete_dir_contents("/", accept_root_dir=True))

    def delete_file(self, path):
        call(self.uri(path), self.fs.delete_file, path)

    def move(self, src, dest):
        call(self.uri(src), self.fs.move, src, dest)

    def copy_file(self, src, dest):
        call(self.uri(src), self.fs.copy_file, src, dest)

    def open_input_stream(self, path):
        return self.open_input_file(path)

    def open_input_file(self, path):
        remote = call(self.uri(path), self.fs.open_input_file, path)
        return pa.PythonFile(_Reader(self.uri(path), remote), mode="r")

    def open_output_stream(self, path, metadata):
        return pa.PythonFile(_Writer(self, path, metadata), mode="w")

    def open_append_stream(self, path, metadata):
        raise OSError(f"{self.uri(path)}: object storage cannot append to a file")


class RangedReader(io.RawIOBase):
    """A read-only, seekable file of ``size`` bytes whose reads are ``_read_at(offset, n)``:
    the position bookkeeping of every remote file view (this module's, and the shard reader's
    :class:`core.store.remote.RangeFile`)."""

    def __init__(self, size: int):
        super().__init__()
        self._size, self._pos = size, 0

    def _read_at(self, offset: int, n: int) -> bytes:
        raise NotImplementedError

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def size(self) -> int:
        return self._size

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            n = self._size - self._pos
        n = max(0, min(n, self._size - self._pos))
        if n == 0:
            return b""
        data = self._read_at(self._pos, n)
        self._pos += len(data)
        return data

    def readinto(self, b) -> int:
        data = self.read(len(b))
        b[: len(data)] = data
        return len(data)


class _Reader(RangedReader):
    """A remote file read by ranged reads at an offset, each retried."""

    def __init__(self, uri: str, remote):
        super().__init__(remote.size())
        self.uri, self.remote = uri, remote

    def _read_at(self, offset: int, n: int) -> bytes:
        data = call(self.uri, self.remote.read_at, n, offset)
        return data if isinstance(data, bytes) else data.to_pybytes()

    def close(self) -> None:
        if not self.closed:
            self.remote.close()
        super().close()


class _Writer(io.RawIOBase):
    """Bytes kept until close, then uploaded whole; a failed upload is sent again whole."""

    def __init__(self, handler: RetryingHandler, path: str, metadata):
        super().__init__()
        self.handler, self.path, self.metadata = handler, path, metadata
        self.buffer = tempfile.SpooledTemporaryFile(max_size=_SPOOL_BYTES)

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        return self.buffer.write(b)

    def tell(self) -> int:
        return self.buffer.tell()

    def close(self) -> None:
        if self.closed:
            return
        try:
            call(self.handler.uri(self.path), self._upload)
        finally:
            self.buffer.close()
            super().close()

    def _upload(self) -> None:
        self.buffer.seek(0)
        with self.handler.fs.open_output_stream(self.path, metadata=self.metadata) as out:
            while chunk := self.buffer.read(1 << 22):
                out.write(chunk)

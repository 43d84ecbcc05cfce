"""``deploy`` on object storage: outputs staged in a local folder and uploaded, model packages
downloaded before they run. Checkpoints (``s3://.../epoch_NNNN``) and stores are read where
they are, through ``pyarrow.fs``.

An uploaded package keeps the local guarantee that a package with a ``model.json`` is whole:
the network file goes up first, the manifest last.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pyarrow.fs as pafs

from core.store.location import Location, is_uri
from deploy.package import MANIFEST, PackageError


@contextmanager
def local_out(out: str | Path, package: bool = False, overwrite: bool = True) -> Iterator[Path]:
    """A local folder to write ``out`` into: ``out`` itself when local; for a URI a temporary
    folder whose files are uploaded to ``out`` when the block ends without an error (for a
    ``package``, the manifest last; an existing remote package is refused unless
    ``overwrite``)."""
    if not is_uri(out):
        yield Path(out)
        return
    out = str(out).rstrip("/")
    if package and not overwrite and Location(out).exists(MANIFEST):
        raise PackageError(f"{out} exists; pass --overwrite to replace it, or choose another --out")
    staging = Path(tempfile.mkdtemp(prefix="deploy-out-"))
    try:
        local = staging / "out"
        yield local
        upload_folder(local, out, last=MANIFEST if package else None)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def upload_folder(local: Path, uri: str, last: str | None = None) -> list[str]:
    """Upload every file under ``local`` to ``uri`` (``last``, a file name, goes up last);
    returns the URIs written."""
    loc = Location(uri)
    files = sorted(p for p in local.rglob("*") if p.is_file())
    files.sort(key=lambda p: p.name == last)  # stable: ``last`` moves to the end
    written = []
    for p in files:
        rel = p.relative_to(local).as_posix()
        loc.put_file(p, rel)
        written.append(f"{uri}/{rel}")
    return written


def local_package(uri: str) -> Path:
    """Download the model package at ``uri`` to a temporary folder; :class:`PackageError` when
    ``uri`` holds no ``model.json``."""
    loc = Location(uri)
    if not loc.exists(MANIFEST):
        raise PackageError(
            f"{uri}: neither a model package (no {MANIFEST}) nor a checkpoint directory (no "
            "meta.json); give the --out of `deploy export` or a RUN_DIR/epoch_NNNN"
        )
    tmp = tempfile.mkdtemp(prefix="deploy-model-")
    atexit.register(shutil.rmtree, tmp, True)  # the model is loaded by then; ~MBs otherwise left
    local = Path(tmp) / loc.root.rsplit("/", 1)[-1]
    local.mkdir()
    pafs.copy_files(loc.root, str(local), source_filesystem=loc.fs)
    return local

"""The check of an output location (``--out``, ``run_dir``, ``--db``), made before anything is
written, so that a command refused for its output leaves nothing behind.

A local output folder must be a folder or not exist yet, below a folder (not below a file), and
must not be one of the command's inputs or lie inside one: a store written into the KITTI
folder it reads from turns up as one of that folder's sequences on the next run, and a package
exported with ``--overwrite`` over its own checkpoint deletes the checkpoint. A URI is left to
its object store (there is no folder or file to mistake there). Names inside an output (a
sequence's files) are checked by ``core.store.writer.check_sequence_name``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from core.errors import PoseConvGRUError


class OutPathError(PoseConvGRUError):
    """An output location cannot be right: a file where a folder goes (or the reverse), or
    one of the command's inputs."""


def _is_uri(where) -> bool:
    return "://" in str(where)


def check_out(
    out: str | Path | None,
    flag: str = "--out",
    inputs: Iterable[str | Path | None] = (),
    *,
    kind: str = "folder",
    replaces: bool = False,
) -> None:
    """Refuse ``out`` (named ``flag`` in the message) when it cannot be the ``kind`` of output
    wanted ("folder", or "file": a database) or when it is, or lies inside, one of ``inputs``
    (``replaces``: ``out`` is deleted and written anew, so an input inside it is refused too).
    None and URIs pass; so does an existing folder, which commands extend or refuse on their
    own terms (a store, an existing package)."""
    if out is None or _is_uri(out):
        return
    target = Path(out).resolve()
    wrong = target.is_dir() if kind == "file" else target.exists() and not target.is_dir()
    if wrong:
        there = "a folder" if kind == "file" else "a file"
        raise OutPathError(f"{flag} {out}: {there} is there, not a {kind}; choose another {flag}")
    above = next((p for p in target.parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise OutPathError(
            f"{flag} {out}: {above} is a file, so no {kind} can be made below it; choose another "
            f"{flag}"
        )
    for given in inputs:
        if not given or _is_uri(given):
            continue
        source = Path(given).resolve()
        if target == source or source in target.parents:
            where = "is" if target == source else "is inside"
            raise OutPathError(
                f"{flag} {out} {where} the input {given}: choose a {flag} outside it"
            )
        if replaces and target in source.parents:
            raise OutPathError(
                f"{flag} {out} holds the input {given}, which replacing {out} would delete; "
                f"choose another {flag}"
            )

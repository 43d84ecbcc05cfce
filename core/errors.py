"""The project's exception hierarchy.

Every error a user can cause (a bad file, a bad config, a bad request) is raised as a subclass of
:class:`PoseConvGRUError`, whose message names the file, line, frame or field at fault and what was
expected. The command-line launchers print these in one line and exit with code 1; anything else is
a bug and gets a traceback.
"""


class PoseConvGRUError(Exception):
    """Base class of every error the project raises on purpose."""


class PoseFileError(PoseConvGRUError):
    """A trajectory file (KITTI or TUM) is malformed: wrong columns, non-numbers, not a rotation."""


class GeometryError(PoseConvGRUError):
    """An array handed to the SE(3) functions has the wrong shape or is not a valid transform."""


class ModelConfigError(PoseConvGRUError):
    """A model config value is invalid (names the field), or an input does not fit the model."""


class StoreError(PoseConvGRUError):
    """A clip store is missing, incomplete, corrupt or of an unsupported format version."""


class ChecksumError(StoreError):
    """A shard's bytes do not match the checksum recorded in the manifest."""


class FormatVersionError(StoreError):
    """A store was written by a newer (or unknown) format version than this code reads."""


class ClipRangeError(StoreError):
    """A clip or frame was requested outside a sequence's frames."""


def unknown_keys(given, known, where: str = "") -> str | None:
    """The message for keys of ``given`` not in ``known`` (each with the nearest known key, a
    misspelling's likely meaning), or None when every key is known."""
    import difflib

    known = sorted(known)
    unknown = sorted(set(given) - set(known))
    if not unknown:
        return None
    parts = []
    for key in unknown:
        near = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
        parts.append(f"{key!r}" + (f" (did you mean {near[0]!r}?)" if near else ""))
    return f"unknown key(s){where}: {', '.join(parts)}; known: {', '.join(known)}"

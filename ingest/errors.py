"""Errors raised by the ingest sources (on top of the core hierarchy)."""

from core.errors import PoseConvGRUError


class IngestError(PoseConvGRUError):
    """A source (KITTI folder, MCAP log, synthetic-world request) cannot be read as asked."""

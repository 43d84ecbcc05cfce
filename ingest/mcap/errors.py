"""Errors raised while reading or writing MCAP camera logs."""

from ingest.errors import IngestError


class McapDamageError(IngestError):
    """An MCAP file is damaged: truncated, a chunk with a bad CRC or corrupt compression, or a
    record that does not parse. The message names the file, the byte offset (or the message's
    log time), what is wrong, and says to re-run with ``--salvage`` to keep the readable frames.
    """


class McapTopicError(IngestError):
    """The requested (or automatically chosen) camera or pose topic does not exist or is ambiguous."""

"""Record-level access to MCAP files that survives damage and knows byte offsets.

The ``mcap`` library readers either stop at the first problem or sort everything in memory, and
none of them tell where a record lies in the file. This module walks the records itself (using
``mcap.records`` to parse each one) so that the camera-log reader can

* say *where* a file is damaged (byte offset of the record, log-time range of a chunk),
* keep going after a damaged chunk (the record framing survives a bad CRC or a corrupt
  compressed stream), and
* remember the byte offset of the chunk (or standalone message record) that holds each frame, so
  that a worker can later seek straight to it.

Chunk CRCs are always validated (``uncompressed_crc``, when the writer set it).

Two walks: :func:`walk_indexed` follows the summary's chunk indexes (skips a damaged chunk and
goes on; message indexes say how many messages were lost) and :func:`walk_stream` reads the file
front to back (needed when there is no usable summary, e.g. a truncated file; it stops at a
truncation or at framing it cannot trust).
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    Footer,
    Message,
    MessageIndex,
    Schema,
    Statistics,
)

MAGIC = b"\x89MCAP0\r\n"
_PREFIX = 9  # opcode (1 byte) + record length (8 bytes)
_FOOTER_LEN = 20


@dataclass
class Summary:
    """Records of an intact summary section."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    statistics: Statistics | None = None
    summary_start: int = 0


@dataclass
class Damage:
    """One damaged stretch of a file. ``lost`` maps channel id -> messages lost (None: unknown)."""

    offset: int
    what: str
    start_time: int | None = None
    end_time: int | None = None
    lost: dict[int, int] | None = None
    fatal: bool = False  # the walk stopped here: everything after it is unread

    def place(self) -> str:
        span = ""
        if self.start_time is not None:
            span = f" (log time {self.start_time}..{self.end_time} ns)"
        return f"byte {self.offset}{span}"


@dataclass
class Item:
    """A message found by a walk: in chunk/record at ``container`` (byte offset), ``slot`` its
    position among the container's records."""

    container: int
    slot: int
    message: Message


class ChunkDamage(Exception):
    """A chunk (or standalone record) at ``offset`` cannot be read; ``what`` says why."""

    def __init__(
        self, offset: int, what: str, start_time: int | None = None, end_time: int | None = None
    ):
        super().__init__(what)
        self.offset, self.what, self.start_time, self.end_time = offset, what, start_time, end_time


def _stream(data: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(data))


def _opcode_name(op: int) -> str:
    try:
        return Opcode(op).name
    except ValueError:
        return f"opcode 0x{op:02x}"


def read_summary(f, file_size: int) -> tuple[Summary | None, str | None]:
    """``(summary, problem)``: the summary when the footer and summary section are intact;
    ``(None, None)`` for a complete file written without a summary; ``(None, "no footer")`` when
    the file does not end with a footer and magic (truncated: the stream walk will say where);
    ``(None, text)`` when the footer is there but the summary is damaged."""
    tail = _PREFIX + _FOOTER_LEN + len(MAGIC)
    if file_size < len(MAGIC) + tail:
        return None, "no footer"
    f.seek(file_size - tail)
    raw = f.read(tail)
    if (
        raw[-8:] != MAGIC
        or raw[0] != Opcode.FOOTER
        or struct.unpack_from("<Q", raw, 1)[0] != _FOOTER_LEN
    ):
        return None, "no footer"
    footer = Footer.read(_stream(raw[_PREFIX:-8]))
    if footer.summary_start == 0:
        return None, None
    footer_offset = file_size - tail
    if not (len(MAGIC) <= footer.summary_start <= footer_offset):
        return (
            None,
            f"footer at byte {footer_offset} points to a summary at byte {footer.summary_start}, outside the file",
        )
    f.seek(footer.summary_start)
    data = f.read(footer_offset - footer.summary_start)
    if footer.summary_crc != 0:
        crc = zlib.crc32(raw[: _PREFIX + 16], zlib.crc32(data))
        if crc != footer.summary_crc:
            return None, f"summary section at byte {footer.summary_start}: bad CRC"
    summary = Summary(summary_start=footer.summary_start)
    pos = 0
    try:
        while pos < len(data):
            op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
            body = data[pos + _PREFIX : pos + _PREFIX + length]
            if len(body) != length:
                raise ValueError("record runs past the footer")
            s = _stream(body)
            if op == Opcode.SCHEMA:
                rec = Schema.read(s)
                summary.schemas[rec.id] = rec
            elif op == Opcode.CHANNEL:
                rec = Channel.read(s)
                summary.channels[rec.id] = rec
            elif op == Opcode.CHUNK_INDEX:
                summary.chunk_indexes.append(ChunkIndex.read(s))
            elif op == Opcode.STATISTICS:
                summary.statistics = Statistics.read(s)
            pos += _PREFIX + length
    except Exception as exc:  # any parse failure means the summary cannot be trusted
        return (
            None,
            f"summary record at byte {footer.summary_start + pos} does not parse ({type(exc).__name__}: {exc})",
        )
    for ci in summary.chunk_indexes:
        if (
            ci.chunk_start_offset < len(MAGIC)
            or ci.chunk_start_offset + ci.chunk_length > summary.summary_start
        ):
            return (
                None,
                f"summary chunk index points to bytes {ci.chunk_start_offset}..{ci.chunk_start_offset + ci.chunk_length}, outside the data section",
            )
    return summary, None


def _chunk_records(offset: int, body: bytes) -> tuple[Chunk, list]:
    """Parse a chunk record body; decompress, check the CRC and split it into records."""
    try:
        chunk = Chunk.read(_stream(body))
    except Exception as exc:
        raise ChunkDamage(offset, f"chunk header does not parse ({type(exc).__name__})") from exc
    t0, t1 = chunk.message_start_time, chunk.message_end_time
    try:
        data = _decompress(chunk)
    except Exception as exc:  # zstandard.ZstdError, lz4's RuntimeError, unsupported compression
        raise ChunkDamage(
            offset,
            f"{chunk.compression or 'uncompressed'} data does not decompress ({type(exc).__name__}: {exc})",
            t0,
            t1,
        ) from exc
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise ChunkDamage(
                offset,
                f"bad CRC (expected 0x{chunk.uncompressed_crc:08x}, computed 0x{crc:08x})",
                t0,
                t1,
            )
    try:
        return chunk, _split_records(data)
    except Exception as exc:
        raise ChunkDamage(
            offset, f"records inside the chunk do not parse ({type(exc).__name__}: {exc})", t0, t1
        ) from exc


def _decompress(chunk: Chunk) -> bytes:
    """A chunk's records, as ``mcap.stream_reader.get_chunk_data_stream`` decompresses them."""
    if chunk.compression == "zstd":
        return zstandard.decompress(chunk.data, chunk.uncompressed_size)
    if chunk.compression == "lz4":
        return lz4.frame.decompress(chunk.data)
    if chunk.compression:
        raise ValueError(f"unsupported compression {chunk.compression!r}")
    return chunk.data


_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _split_records(data: bytes) -> list:
    """The Message, Channel and Schema records of a decompressed chunk, in order.

    Messages are sliced out with one struct call each rather than ``mcap.records.Message.read``
    (five stream reads): a scan splits every chunk of a log, and this is most of its time.
    """
    records = []
    n, pos = len(data), 0
    while pos < n:
        if pos + _PREFIX > n:
            raise ValueError(f"record header at chunk byte {pos} runs past the chunk end")
        op, length = data[pos], int.from_bytes(data[pos + 1 : pos + _PREFIX], "little")
        body, end = pos + _PREFIX, pos + _PREFIX + length
        if end > n:
            raise ValueError(f"record of {length} bytes runs past the chunk end")
        if op == Opcode.MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise ValueError(f"message record of {length} bytes is shorter than its header")
            cid, seq, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, body)
            records.append(
                Message(
                    channel_id=cid,
                    sequence=seq,
                    log_time=log_time,
                    publish_time=publish_time,
                    data=data[body + _MESSAGE_HEAD.size : end],
                )
            )
        elif op == Opcode.CHANNEL:
            records.append(Channel.read(_stream(data[body:end])))
        elif op == Opcode.SCHEMA:
            records.append(Schema.read(_stream(data[body:end])))
        pos = end
    return records


def read_container(f, offset: int, file_size: int) -> list:
    """Records held by the chunk or standalone Message record at ``offset`` (a list of
    ``mcap.records`` objects; a standalone message gives a one-element list)."""
    f.seek(offset)
    head = f.read(_PREFIX)
    if len(head) < _PREFIX:
        raise ChunkDamage(offset, "file ends before the record header")
    op, length = head[0], struct.unpack_from("<Q", head, 1)[0]
    if offset + _PREFIX + length > file_size:
        raise ChunkDamage(
            offset,
            f"{_opcode_name(op)} record needs {length} bytes but the file ends at byte {file_size}",
        )
    body = f.read(length)
    if op == Opcode.CHUNK:
        return _chunk_records(offset, body)[1]
    if op == Opcode.MESSAGE:
        try:
            return [Message.read(_stream(body), length)]
        except Exception as exc:
            raise ChunkDamage(
                offset, f"message record does not parse ({type(exc).__name__})"
            ) from exc
    raise ChunkDamage(offset, f"expected a Chunk or Message record, found {_opcode_name(op)}")


def record_bytes(f, offset: int, file_size: int) -> bytes:
    """The bytes of the record at ``offset`` as :func:`read_container` reads them: header and
    body, cut at the end of the file for a record that claims to run past it."""
    f.seek(offset)
    head = f.read(_PREFIX)
    if len(head) < _PREFIX:
        return head
    length = struct.unpack_from("<Q", head, 1)[0]
    return head + f.read(max(0, min(length, file_size - offset - _PREFIX)))


def _index_counts(f, ci: ChunkIndex, file_size: int) -> dict[int, int] | None:
    """Messages per channel in a chunk, from its message indexes (None when there are none)."""
    if not ci.message_index_offsets:
        return None
    counts = {}
    try:
        for channel_id, off in ci.message_index_offsets.items():
            f.seek(off)
            head = f.read(_PREFIX)
            if head[0] != Opcode.MESSAGE_INDEX:
                return None
            length = struct.unpack_from("<Q", head, 1)[0]
            counts[channel_id] = len(MessageIndex.read(_stream(f.read(length))).records)
    except Exception:
        return None
    return counts


def walk_indexed(f, summary: Summary, file_size: int) -> Iterator[Item | Damage]:
    """Messages of every chunk listed in the summary, chunk by chunk in file order; a damaged
    chunk yields a :class:`Damage` (with lost-message counts from its message indexes) and the
    walk goes on with the next chunk."""
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        try:
            f.seek(ci.chunk_start_offset)
            head = f.read(_PREFIX)
            if (
                head[0] != Opcode.CHUNK
                or _PREFIX + struct.unpack_from("<Q", head, 1)[0] != ci.chunk_length
            ):
                raise ChunkDamage(
                    ci.chunk_start_offset,
                    "record header does not match the chunk index (not a chunk, or a wrong length)",
                )
            records = read_container(f, ci.chunk_start_offset, file_size)
        except ChunkDamage as d:
            yield Damage(
                ci.chunk_start_offset,
                d.what,
                ci.message_start_time,
                ci.message_end_time,
                _index_counts(f, ci, file_size),
            )
            continue
        for slot, rec in enumerate(records):
            if isinstance(rec, Message):
                yield Item(ci.chunk_start_offset, slot, rec)


class StreamState:
    """Schemas and channels met so far by :func:`walk_stream`."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.reached_footer = False


def walk_stream(f, file_size: int, state: StreamState) -> Iterator[Item | Damage]:
    """Every message from the front of the file to the footer, in file order.

    Schema/Channel records (top level or inside chunks) go into ``state``. A chunk whose content
    is damaged (bad CRC, corrupt compression, records that do not parse) yields a Damage and the
    walk continues after it, because its record length was still consistent; the message indexes
    that follow it, when present, give the lost counts. A record that runs past the end of the
    file (truncation, or a corrupt length) or an invalid opcode yields a fatal Damage and stops.
    """
    pos = len(MAGIC)
    pending: Damage | None = None  # chunk damage waiting for its message indexes
    while True:
        f.seek(pos)
        head = f.read(_PREFIX)
        if len(head) < _PREFIX:
            if pending:
                yield pending
            yield Damage(
                pos,
                f"file ends at byte {file_size} inside a record header: the file is truncated",
                fatal=True,
            )
            return
        op, length = head[0], struct.unpack_from("<Q", head, 1)[0]
        if op == 0 or pos + _PREFIX + length > file_size:
            if pending:
                yield pending
            span = (None, None)
            if op == Opcode.CHUNK:  # the chunk header (first 16 bytes) may have survived the cut
                part = f.read(16)
                if len(part) == 16:
                    span = struct.unpack("<QQ", part)
            what = (
                "invalid opcode 0x00 (corrupt data)"
                if op == 0
                else f"{_opcode_name(op)} record of {length} bytes runs past the end of the file at byte {file_size}: the file is truncated (or the record length is corrupt)"
            )
            yield Damage(pos, what, span[0], span[1], fatal=True)
            return
        body = f.read(length)
        if pending and op != Opcode.MESSAGE_INDEX:
            yield pending
            pending = None
        try:
            if op == Opcode.CHUNK:
                try:
                    _, records = _chunk_records(pos, body)
                except ChunkDamage as d:
                    pending = Damage(pos, d.what, d.start_time, d.end_time, lost={})
                    records = []
                for slot, rec in enumerate(records):
                    if isinstance(rec, Message):
                        yield Item(pos, slot, rec)
                    elif isinstance(rec, Schema):
                        state.schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        state.channels[rec.id] = rec
            elif op == Opcode.MESSAGE_INDEX:
                if pending is not None and pending.lost is not None:
                    mi = MessageIndex.read(_stream(body))
                    pending.lost[mi.channel_id] = len(mi.records)
            elif op == Opcode.MESSAGE:
                yield Item(pos, 0, Message.read(_stream(body), length))
            elif op == Opcode.SCHEMA:
                rec = Schema.read(_stream(body))
                state.schemas[rec.id] = rec
            elif op == Opcode.CHANNEL:
                rec = Channel.read(_stream(body))
                state.channels[rec.id] = rec
            elif op == Opcode.FOOTER:
                state.reached_footer = True
                return
        except Exception as exc:  # a top-level record whose content does not parse
            yield Damage(
                pos, f"{_opcode_name(op)} record does not parse ({type(exc).__name__}: {exc})"
            )
        pos += _PREFIX + length

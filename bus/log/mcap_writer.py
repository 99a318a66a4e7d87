"""The recorder's MCAP writer: the file `mcap.writer.Writer` writes (chunked, uncompressed,
every index, statistics, summary offsets, CRCs), byte for byte, at a fraction of its cost
per message.

The library writes a message through a record object and six small writes into a
seekable buffer, and a chunk's message index with two writes per message. Here a message
is one `struct.pack` onto the open chunk, and each channel's message index one more (what
that saves a run: docs/benchmarks.md). Every
other record (header, schemas, channels, chunks, chunk indexes, the summary, the footer)
is the library's own record class, written where and as its writer writes it.
`tests/test_logs.py` holds the two writers to the same bytes over random sequences of
schemas, channels and messages.
"""

from __future__ import annotations

import struct
import zlib
from typing import IO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, McapRecord, Schema, Statistics, SummaryOffset,
)

MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log time, publish time
_FOOTER = struct.Struct("<BQQQ")  # the footer's start, over which the summary CRC also runs


class ChunkedWriter:
    """`start`, `register_schema`, `register_channel`, `add_message` and `finish`, as
    `mcap.writer.Writer(stream, compression=CompressionType.NONE, chunk_size=...)` has them."""

    def __init__(self, stream: IO[bytes], chunk_size: int):
        self._out = stream
        self._chunk_size = chunk_size
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._counts: dict[int, int] = {}  # messages per channel, in the order channels first carried one
        self._messages = 0
        self._first = self._last = 0  # the run's log times
        self._chunks = 0
        self._reset_chunk()

    def _reset_chunk(self) -> None:
        self._chunk = bytearray()  # the open chunk's records
        self._index: dict[int, list[int]] = {}  # per channel: log time, offset in the chunk, log time, ...
        self._in_chunk = 0
        self._chunk_first = self._chunk_last = 0

    def _write(self, *records: McapRecord) -> int:
        """Write records to the file; their length."""
        rb = RecordBuilder()
        for r in records:
            r.write(rb)
        data = rb.end()
        self._out.write(data)
        return len(data)

    def start(self, profile: str = "", library: str = "") -> None:
        self._out.write(MAGIC)
        self._write(Header(profile, library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        self._schemas[sid] = s = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._into_chunk(s)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        cid = len(self._channels) + 1
        self._channels[cid] = c = Channel(id=cid, topic=topic, message_encoding=message_encoding,
                                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._into_chunk(c)
        return cid

    def _into_chunk(self, record: McapRecord) -> None:
        rb = RecordBuilder()
        record.write(rb)
        self._chunk += rb.end()
        if len(self._chunk) > self._chunk_size:
            self._close_chunk()

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        if self._messages:
            self._first = min(self._first, log_time)
        else:
            self._first = log_time
        self._last = max(self._last, log_time)
        self._counts[channel_id] = self._counts.get(channel_id, 0) + 1
        self._messages += 1
        if self._in_chunk:
            self._chunk_first = min(self._chunk_first, log_time)
        else:
            self._chunk_first = log_time
        self._chunk_last = max(self._chunk_last, log_time)
        chunk = self._chunk
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index += (log_time, len(chunk))
        self._in_chunk += 1
        chunk += _MESSAGE.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time)
        chunk += data
        if len(chunk) > self._chunk_size:
            self._close_chunk()

    def _close_chunk(self) -> None:
        if not self._in_chunk:
            return  # a chunk of schemas and channels alone is kept open, as the library keeps it
        self._chunks += 1
        data = bytes(self._chunk)
        chunk = Chunk(compression="", data=data, message_start_time=self._chunk_first,
                      message_end_time=self._chunk_last, uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data))
        start = self._out.tell()
        length = self._write(chunk)
        index = ChunkIndex(message_start_time=self._chunk_first, message_end_time=self._chunk_last,
                           chunk_start_offset=start, chunk_length=length, message_index_offsets={},
                           message_index_length=0, compression="", compressed_size=len(data),
                           uncompressed_size=len(data))
        at = self._out.tell()
        records = bytearray()
        for cid, entries in self._index.items():  # MessageIndex records, each packed at once
            index.message_index_offsets[cid] = at + len(records)
            n = 8 * len(entries)
            records += struct.pack(f"<BQHI{len(entries)}Q", Opcode.MESSAGE_INDEX, 6 + n, cid, n, *entries)
        index.message_index_length = len(records)
        self._out.write(records)
        self._chunk_indexes.append(index)
        self._reset_chunk()

    def finish(self) -> None:
        """The last chunk, the summary (schemas, channels, statistics, chunk indexes, and
        the empty attachment and metadata index groups, each with its offset), the footer.
        The stream is left open."""
        self._close_chunk()
        self._write(DataEnd(0))
        summary_start = self._out.tell()
        stats = Statistics(attachment_count=0, channel_count=len(self._channels), channel_message_counts=self._counts,
                           chunk_count=self._chunks, message_count=self._messages, message_end_time=self._last,
                           message_start_time=self._first, metadata_count=0, schema_count=len(self._schemas))
        sb = RecordBuilder()
        offsets = []
        for opcode, records in ((Opcode.SCHEMA, self._schemas.values()), (Opcode.CHANNEL, self._channels.values()),
                                (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                                (Opcode.ATTACHMENT_INDEX, ()), (Opcode.METADATA_INDEX, ())):
            group = sb.count
            for r in records:
                r.write(sb)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group,
                                         group_length=sb.count - group))
        offsets_start = summary_start + sb.count
        for o in offsets:
            o.write(sb)
        summary = sb.end()
        start = summary_start if summary else 0
        crc = zlib.crc32(_FOOTER.pack(Opcode.FOOTER, 8 + 8 + 4, start, offsets_start), zlib.crc32(summary))
        self._out.write(summary)
        self._write(Footer(summary_start=start, summary_offset_start=offsets_start, summary_crc=crc))
        self._out.write(MAGIC)

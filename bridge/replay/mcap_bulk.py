"""An MCAP writer that takes its messages in batches: the file the ``mcap`` package's ``Writer``
writes (default options: zstd chunks, message and chunk indexes, statistics, summary offsets),
byte for byte, at a fraction of the cost per message.

``Writer.add_message`` builds a record object and packs five fields one by one for every message
(~10 µs each); a replay writes five messages per IMU sample. Here the Message records of a batch
and the MessageIndex records of a chunk are laid out at once (numpy and one compiled copy loop);
every other record (Header, Schema, Channel, Chunk, ChunkIndex, Statistics, SummaryOffset,
DataEnd, Footer) is still written by the package's own record classes. The chunking rule is the
package's — a chunk is closed once its records exceed ``chunk_size`` — so the file depends only
on the messages, not on how they were batched (the tests compare the bytes with ``Writer``'s).
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import BinaryIO

import numba
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Schema, Statistics, SummaryOffset
from mcap.writer import MCAP0_MAGIC
from numpy.typing import ArrayLike, NDArray

_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, record length, channel, sequence, log and publish time


class BulkMcapWriter:
    """Write an MCAP file to the binary stream ``out``: :meth:`register_schema`,
    :meth:`register_channel`, :meth:`add_messages` (any number of batches), :meth:`finish`."""

    def __init__(self, out: BinaryIO, chunk_size: int = 1 << 20, profile: str = "", library: str = "mavatt"
                 ) -> None:
        self._out = out
        self.chunk_size = chunk_size
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._stats = Statistics(message_count=0, schema_count=0, channel_count=0, attachment_count=0,
                                 metadata_count=0, chunk_count=0, message_start_time=0, message_end_time=0,
                                 channel_message_counts=defaultdict(int))
        # The open chunk: its records so far, their size, and per channel (in order of first message)
        # the (log time, offset in the chunk) of each message.
        self._parts: list[bytes] = []
        self._size = 0
        self._index: dict[int, list[NDArray[np.uint64]]] = {}
        self._messages = 0
        self._start = 0
        self._end = 0
        self._pos = len(MCAP0_MAGIC)
        out.write(MCAP0_MAGIC)
        self._write_records(Header(profile, library))

    # Schemas and channels go into the open chunk, as Writer puts them.

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas[schema.id] = schema
        self._stats.schema_count += 1
        self._add_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels[channel.id] = channel
        self._stats.channel_count += 1
        self._add_record(channel)
        return channel.id

    def _add_record(self, record) -> None:
        b = RecordBuilder()
        record.write(b)
        data = b.end()
        self._parts.append(data)
        self._size += len(data)
        if self._size > self.chunk_size:
            self._close_chunk()

    def add_messages(self, channel_id: ArrayLike, log_time_ns: ArrayLike, publish_time_ns: ArrayLike,
                     sequence: ArrayLike, data: list[bytes]) -> None:
        """Messages in file order: per message its channel, log and publish time (ns), sequence
        number (taken modulo 2³²) and data."""
        n = len(data)
        if n == 0:
            return
        channel = np.broadcast_to(np.asarray(channel_id, np.uint16), n)
        log_time = np.broadcast_to(np.asarray(log_time_ns, np.uint64), n)
        publish = np.broadcast_to(np.asarray(publish_time_ns, np.uint64), n)
        seq = np.broadcast_to(np.asarray(sequence, np.int64) & 0xFFFFFFFF, n)
        lengths = np.fromiter(map(len, data), np.int64, n)
        ends = np.cumsum(lengths + _MESSAGE_HEAD)  # end of each record from the batch's start
        blob = np.frombuffer(b"".join(data), np.uint8)
        starts = np.concatenate([[0], np.cumsum(lengths)])
        a = 0
        while a < n:
            # The message that takes the chunk past chunk_size is the chunk's last (Writer's rule).
            base = int(ends[a - 1]) if a else 0
            b = int(np.searchsorted(ends, base + self.chunk_size - self._size, side="right")) + 1
            b = min(max(b, a + 1), n)
            offsets = self._size + ends[a:b] - base - (lengths[a:b] + _MESSAGE_HEAD)
            records = np.empty(int(ends[b - 1]) - base, np.uint8)
            _message_records(channel[a:b], seq[a:b], log_time[a:b], publish[a:b], blob, starts[a:b + 1], records)
            self._parts.append(records.tobytes())
            self._size += records.size
            self._note(channel[a:b], log_time[a:b], offsets)
            if self._size > self.chunk_size:
                self._close_chunk()
            a = b

    def _note(self, channel: NDArray[np.uint16], log_time: NDArray[np.uint64], offsets: NDArray[np.int64]) -> None:
        """Statistics and the chunk's message index for messages just added."""
        lo, hi = int(log_time.min()), int(log_time.max())
        st = self._stats
        st.message_start_time = lo if st.message_count == 0 else min(st.message_start_time, lo)
        st.message_end_time = max(st.message_end_time, hi)
        self._start = lo if self._messages == 0 else min(self._start, lo)
        self._end = max(self._end, hi)
        st.message_count += channel.size
        self._messages += channel.size
        uniq, first = np.unique(channel, return_index=True)
        for k in np.argsort(first, kind="stable"):  # channels in order of first appearance
            cid = int(uniq[k])
            sel = channel == cid
            st.channel_message_counts[cid] += int(np.count_nonzero(sel))
            entries = np.column_stack([log_time[sel], offsets[sel].astype(np.uint64)])
            self._index.setdefault(cid, []).append(entries)

    def _close_chunk(self) -> None:
        if self._messages == 0:  # Writer keeps schema and channel records until a message comes
            return
        data = b"".join(self._parts)
        compressed = zstandard.compress(data)
        chunk = Chunk(compression="zstd", data=compressed, message_start_time=self._start,
                      message_end_time=self._end, uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data))
        chunk_start = self._pos
        chunk_length = self._write_records(chunk)
        index = ChunkIndex(message_start_time=self._start, message_end_time=self._end, chunk_start_offset=chunk_start,
                           chunk_length=chunk_length, message_index_offsets={}, message_index_length=0,
                           compression="zstd", compressed_size=len(compressed), uncompressed_size=len(data))
        start = self._pos
        for cid, parts in self._index.items():
            index.message_index_offsets[cid] = self._pos
            entries = np.concatenate(parts)
            head = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + entries.nbytes, cid, entries.nbytes)
            self._write(head + entries.astype("<u8").tobytes())
        index.message_index_length = self._pos - start
        self._chunk_indexes.append(index)
        self._stats.chunk_count += 1
        self._parts, self._size, self._index, self._messages, self._start, self._end = [], 0, {}, 0, 0, 0

    def finish(self) -> None:
        """Close the last chunk and write the summary and footer (the stream stays open)."""
        self._close_chunk()
        self._write_records(DataEnd(0))
        summary_start = self._pos
        summary = RecordBuilder()
        offsets = []
        groups = [(Opcode.SCHEMA, self._schemas.values()), (Opcode.CHANNEL, self._channels.values()),
                  (Opcode.STATISTICS, [self._stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.ATTACHMENT_INDEX, []), (Opcode.METADATA_INDEX, [])]
        for opcode, records in groups:
            group_start = summary.count
            for r in records:
                r.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=summary.count - group_start))
        summary_offset_start = summary_start + summary.count
        for o in offsets:
            o.write(summary)
        data = summary.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
                         zlib.crc32(data))
        self._write(data)
        self._write_records(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                   summary_crc=crc))
        self._write(MCAP0_MAGIC)

    def _write_records(self, *records) -> int:
        b = RecordBuilder()
        for r in records:
            r.write(b)
        data = b.end()
        self._write(data)
        return len(data)

    def _write(self, data: bytes) -> None:
        self._out.write(data)
        self._pos += len(data)


@numba.njit(cache=True, nogil=True)
def _message_records(channel, seq, log_time, publish, blob, starts, out):  # pragma: no cover - compiled
    """Message records into ``out``: per message its head (opcode 5, record length, channel,
    sequence, log and publish time; little-endian), then its data blob[starts[k]:starts[k+1]]."""
    p = 0
    for k in range(channel.size):
        a, b = starts[k], starts[k + 1]
        out[p] = 5
        _put(out, p + 1, np.uint64(b - a + 22), 8)
        _put(out, p + 9, np.uint64(channel[k]), 2)
        _put(out, p + 11, np.uint64(seq[k]), 4)
        _put(out, p + 15, np.uint64(log_time[k]), 8)
        _put(out, p + 23, np.uint64(publish[k]), 8)
        p += 31
        for j in range(a, b):
            out[p] = blob[j]
            p += 1


@numba.njit(cache=True, nogil=True, inline="always")
def _put(out, p, value, width):  # pragma: no cover - compiled
    for i in range(width):
        out[p + i] = (value >> np.uint64(8 * i)) & np.uint64(0xFF)

"""An MCAP writer that takes its messages as arrays: blocks of ``K`` rows, each row one
message on each of a fixed list of channels, every channel's messages of one size.

A recording's samples are such blocks (one message per group and one for the leaders per
sample, every one of a channel laid out alike), so their message records are built as one
numpy structured array per block instead of one Python call per message; at 1,000 followers
a run has 22,000 of them. The file is laid out as ``mcap.Writer`` lays it out, record for
record (chunks that hold the schemas, channels and messages, closed after the message that
takes them past ``chunk_size``; each chunk's message indexes after it; a summary with the
schemas, channels, statistics, chunk indexes and summary offsets; CRCs of chunks and
summary): with the same compression the bytes are the same (``tests/test_record.py``).
The records other than messages are written by the ``mcap`` package's own classes.
"""

from __future__ import annotations

import struct
import zlib
from collections import deque
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_PENDING = 4
"""Closed chunks that may wait for their compression before the writer waits for them."""
_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8
"""A message record's bytes before its data: opcode, length, channel, sequence, two times."""


def _message_dtype(sizes: Sequence[int]) -> np.dtype:
    """One row of a block: a message record per channel, packed, of the given data sizes."""
    names, formats, offsets = [], [], []
    off = 0
    for c, n in enumerate(sizes):
        for name, fmt, width in (("op", "u1", 1), ("len", "<u8", 8), ("ch", "<u2", 2),
                                 ("seq", "<u4", 4), ("log", "<u8", 8), ("pub", "<u8", 8)):
            names.append(f"{name}{c}"), formats.append(fmt), offsets.append(off)
            off += width
        if n:
            names.append(f"data{c}"), formats.append(f"V{n}"), offsets.append(off)
            off += n
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": off})


class BlockWriter:
    """Writes an MCAP file to ``stream`` (binary, at its start): :meth:`start`, schemas and
    channels, messages (:meth:`add_block`, :meth:`add_message`), :meth:`flush` to close a
    chunk early, :meth:`finish` for the summary. Chunks are zstd-compressed at ``level`` on
    a thread of the writer's while the next ones are built; the stream sees them in order,
    and all of them after :meth:`flush`."""

    def __init__(self, stream: BinaryIO, chunk_size: int = 1024 * 1024, level: int = 3):
        self._stream = stream
        self._chunk_size = int(chunk_size)
        self._zstd = zstandard.ZstdCompressor(level=level)
        self._records = RecordBuilder()  # outside chunks
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._counts: dict[int, int] = {}
        self._messages = 0
        self._t_first = 0
        self._t_last = 0
        # the open chunk: its records' bytes, its messages' (log time, offset) per channel
        self._parts: list[bytes | np.ndarray] = []
        self._size = 0
        self._index: dict[int, list[np.ndarray]] = {}
        self._chunk_messages = 0
        self._chunk_first = 0
        self._chunk_last = 0
        # closed chunks being compressed on a thread of their own, oldest first
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="mcap-zstd")
        self._pending: deque = deque()

    # ------------------------------------------------------------------ structure
    def start(self, profile: str, library: str) -> None:
        self._stream.write(MAGIC)
        Header(profile, library).write(self._records)
        self._stream.write(self._records.end())

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._append_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._append_record(channel)
        return channel.id

    def _append_record(self, record) -> None:
        b = RecordBuilder()
        record.write(b)
        data = b.end()
        self._parts.append(data)
        self._size += len(data)
        if self._size > self._chunk_size:
            self._close_chunk()

    # ------------------------------------------------------------------ messages
    def add_message(self, channel: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """One message (as ``mcap.Writer.add_message``)."""
        self.add_block([channel], [np.frombuffer(data, np.uint8).reshape(1, -1)],
                       np.array([log_time]), np.array([publish_time]), np.array([sequence]))

    def add_block(self, channels: Sequence[int], data: Sequence[np.ndarray], log_time,
                  publish_time, sequence) -> None:
        """``K`` rows of messages: row ``k`` holds one message on each of ``channels``, in
        that order, with ``data[c][k]`` (``(K, size_c)`` bytes as ``uint8``), ``log_time[k]``,
        ``publish_time[k]`` and ``sequence[k]`` (nanoseconds; ``uint32``)."""
        log_time = np.asarray(log_time, np.uint64).reshape(-1)
        K, C = len(log_time), len(channels)
        if K == 0:
            return
        sizes = [int(np.shape(d)[1]) for d in data]
        dtype = _message_dtype(sizes)
        rows = np.empty(K, dtype)
        raw = rows.view(np.uint8).reshape(K, dtype.itemsize)
        for c, (ch, d) in enumerate(zip(channels, data, strict=True)):
            rows[f"op{c}"] = Opcode.MESSAGE
            rows[f"len{c}"] = _MESSAGE_HEAD - 9 + sizes[c]
            rows[f"ch{c}"] = ch
            rows[f"seq{c}"] = sequence
            rows[f"log{c}"] = log_time
            rows[f"pub{c}"] = publish_time
            if sizes[c]:
                at = dtype.fields[f"data{c}"][1]
                raw[:, at:at + sizes[c]] = d  # as bytes: a strided copy, not per element
        buf = raw.reshape(-1)
        # message m = k·C + c: where its record starts and ends in buf
        record = np.array([_MESSAGE_HEAD + n for n in sizes], np.int64)
        within = np.concatenate([[0], np.cumsum(record)[:-1]])
        starts = (np.arange(K)[:, None] * rows.dtype.itemsize + within).reshape(-1)
        ends = starts + np.tile(record, K)
        times = np.repeat(log_time, C)
        m0 = 0
        while m0 < K * C:
            # the chunk closes after the message that takes it past chunk_size
            room = self._chunk_size - self._size + starts[m0]
            m1 = min(int(np.searchsorted(ends, room, side="right")), K * C - 1)
            offsets = self._size + starts[m0:m1 + 1] - starts[m0]
            for j in range(min(C, m1 + 1 - m0)):  # channels in the order they appear
                pairs = np.stack([times[m0 + j:m1 + 1:C],
                                  offsets[j::C].astype(np.uint64)], axis=1)
                self._index.setdefault(channels[(m0 + j) % C], []).append(pairs)
            t = times[m0:m1 + 1]
            if self._chunk_messages == 0:
                self._chunk_first = int(t.min())
            else:
                self._chunk_first = min(self._chunk_first, int(t.min()))
            self._chunk_last = max(self._chunk_last, int(t.max()))
            self._chunk_messages += m1 + 1 - m0
            self._parts.append(buf[starts[m0]:ends[m1]])
            self._size += int(ends[m1] - starts[m0])
            m0 = m1 + 1
            if self._size > self._chunk_size:
                self._close_chunk()
        for ch in channels:
            self._counts[ch] = self._counts.get(ch, 0) + K
        self._t_first = int(log_time.min()) if self._messages == 0 \
            else min(self._t_first, int(log_time.min()))
        self._t_last = max(self._t_last, int(log_time.max()))
        self._messages += K * C

    # ------------------------------------------------------------------ chunks and end
    def _close_chunk(self) -> None:
        if self._chunk_messages == 0:
            return  # its schemas and channels go into the next chunk
        raw = b"".join(self._parts)
        self._pending.append((self._pool.submit(self._pack, raw), self._chunk_first,
                              self._chunk_last, self._index, len(raw)))
        self._parts, self._size, self._index = [], 0, {}
        self._chunk_messages, self._chunk_first, self._chunk_last = 0, 0, 0
        while len(self._pending) > _PENDING:
            self._write_chunk()

    def _pack(self, raw: bytes) -> tuple[bytes, int]:
        """On the compressing thread (zstd and zlib let go of the interpreter meanwhile)."""
        return self._zstd.compress(raw), zlib.crc32(raw)

    def _write_all(self) -> None:
        while self._pending:
            self._write_chunk()

    def _write_chunk(self) -> None:
        """The oldest chunk compressed, with its message indexes, to the stream."""
        job, first, last, index, size = self._pending.popleft()
        data, crc = job.result()
        chunk = Chunk(compression="zstd", data=data, message_start_time=first,
                      message_end_time=last, uncompressed_crc=crc, uncompressed_size=size)
        b = RecordBuilder()
        chunk.write(b)
        chunk_record = b.end()
        start = self._stream.tell()
        self._stream.write(chunk_record)
        offsets, parts, at = {}, [], start + len(chunk_record)
        for ch, pieces in index.items():
            pairs = np.concatenate(pieces).astype("<u8")
            offsets[ch] = at + sum(map(len, parts))
            parts.append(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + pairs.nbytes, ch,
                                     pairs.nbytes) + pairs.tobytes())
        indexes = b"".join(parts)
        self._stream.write(indexes)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=first, message_end_time=last, chunk_start_offset=start,
            chunk_length=len(chunk_record), message_index_offsets=offsets,
            message_index_length=len(indexes), compression="zstd", compressed_size=len(data),
            uncompressed_size=size))

    def flush(self) -> None:
        """Close the open chunk (if it holds a message) and write out and flush everything."""
        self._close_chunk()
        self._write_all()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end, the summary and the footer (the stream stays open)."""
        self._close_chunk()
        self._write_all()
        self._pool.shutdown()
        DataEnd(0).write(self._records)
        self._stream.write(self._records.end())
        summary_start = self._stream.tell()
        s = RecordBuilder()
        groups = []

        def group(opcode, records) -> None:
            begin = s.count
            for r in records:
                r.write(s)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + begin,
                                        group_length=s.count - begin))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            message_count=self._messages, schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0, metadata_count=0,
            chunk_count=len(self._chunk_indexes), message_start_time=self._t_first,
            message_end_time=self._t_last, channel_message_counts=dict(self._counts))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, [])
        offsets_start = summary_start + s.count
        for g in groups:
            g.write(s)
        summary = s.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start),
                         zlib.crc32(summary))
        self._stream.write(summary)
        Footer(summary_start=summary_start, summary_offset_start=offsets_start,
               summary_crc=crc).write(self._records)
        self._stream.write(self._records.end())
        self._stream.write(MAGIC)

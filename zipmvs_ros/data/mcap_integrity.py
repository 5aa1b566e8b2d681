"""MCAP chunk checksums: find the damaged chunks of a bag, and write the checksums a writer left out.

An MCAP file stores its messages in Chunk records, each with the CRC-32 of its uncompressed
records (0 means "not computed"; rosbags' writer leaves it 0). The summary at the end of the file
lists every chunk (ChunkIndex records: offset, length, log-time range); each chunk is followed by
MessageIndex records (one entry per message). :func:`check_mcap` reads every chunk and compares
its CRC, so damage inside the data, which the record structure alone does not show, is found
with the byte range and the log-time range it covers. :func:`stamp_chunk_crcs` fills the CRC
fields in place (4 bytes per chunk; nothing else changes), which every bag writer here does on close.

Layout (https://mcap.dev/spec): magic (8 bytes), records ``opcode u8, length u64, body``, footer
``summary_start u64, summary_offset_start u64, summary_crc u32`` then the magic again.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from zipmvs_ros.errors import BagError

MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX = 0x02, 0x06, 0x07, 0x08
FOOTER_LEN = 1 + 8 + 20  # opcode, length, body
CRC_OFFSET = 1 + 8 + 24  # from the chunk record's start: opcode, length, start, end, uncompressed size


@dataclass(frozen=True)
class ChunkCheck:
    """One chunk and what its checksum says.

    Attributes:
        index: position among the file's chunks (0-based).
        offset, length: byte range of the chunk record in the file.
        start_ns, end_ns: log-time range of its messages.
        messages: how many messages it holds (from its message index).
        crc: the stored CRC-32 (0: none was written).
        ok: True when the CRC matches, False when it does not or the chunk cannot be read, None
            when there is no CRC to compare with (the chunk was read without error).
        reason: why ``ok`` is False ("" otherwise).
    """

    index: int
    offset: int
    length: int
    start_ns: int
    end_ns: int
    messages: int
    crc: int
    ok: bool | None
    reason: str = ""

    def describe(self) -> str:
        return (f"chunk {self.index} (bytes {self.offset}..{self.offset + self.length - 1}, log time "
                f"{self.start_ns / 1e9:.3f}..{self.end_ns / 1e9:.3f} s, {self.messages} message(s)): {self.reason}")


@dataclass(frozen=True)
class McapIntegrity:
    """Result of :func:`check_mcap` for one file."""

    path: Path
    chunks: tuple[ChunkCheck, ...]

    @property
    def damaged(self) -> list[ChunkCheck]:
        return [c for c in self.chunks if c.ok is False]

    @property
    def unchecked(self) -> int:
        """Chunks without a stored CRC (their damage cannot be detected)."""
        return sum(c.ok is None for c in self.chunks)

    @property
    def damaged_messages(self) -> int:
        return sum(c.messages for c in self.damaged)

    def describe_damage(self) -> str:
        """One line naming every damaged chunk ("" when none is)."""
        bad = self.damaged
        if not bad:
            return ""
        return (f"{len(bad)} of {len(self.chunks)} chunk(s) of {self.path} damaged: "
                + "; ".join(c.describe() for c in bad))


def _read(f: BinaryIO, offset: int, size: int) -> bytes:
    f.seek(offset)
    data = f.read(size)
    if len(data) != size:
        raise BagError(f"unexpected end of file at byte {offset + len(data)} (wanted {size} bytes at {offset})")
    return data


def _string(body: bytes, at: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", body, at)
    return body[at + 4:at + 4 + n].decode("utf-8", "replace"), at + 4 + n


def _chunk_index(f: BinaryIO, size: int) -> list[tuple[int, int, int, int, int, int]]:
    """(offset, length, start_ns, end_ns, message_index_offset, message_index_length) from the summary."""
    footer = _read(f, size - len(MAGIC) - FOOTER_LEN, FOOTER_LEN)
    if footer[0] != OP_FOOTER or _read(f, size - len(MAGIC), len(MAGIC)) != MAGIC:
        raise BagError("no MCAP footer at the end of the file (truncated?)")
    (summary_start,) = struct.unpack_from("<Q", footer, 9)
    if summary_start == 0:
        raise BagError("the MCAP file has no summary section (no chunk index)")
    out = []
    pos = summary_start
    end = size - len(MAGIC) - FOOTER_LEN
    while pos < end:
        op, length = struct.unpack("<BQ", _read(f, pos, 9))
        if op == OP_CHUNK_INDEX:
            body = _read(f, pos + 9, length)
            start, stop, offset, clen = struct.unpack_from("<QQQQ", body, 0)
            (map_len,) = struct.unpack_from("<I", body, 32)
            (mi_len,) = struct.unpack_from("<Q", body, 36 + map_len)
            out.append((offset, clen, start, stop, offset + clen, mi_len))
        pos += 9 + length
    return sorted(out)


def _message_count(f: BinaryIO, offset: int, length: int) -> int:
    count, pos = 0, offset
    while pos < offset + length:
        op, rlen = struct.unpack("<BQ", _read(f, pos, 9))
        if op == OP_MESSAGE_INDEX:
            (n,) = struct.unpack("<I", _read(f, pos + 9 + 2, 4))
            count += n // 16
        pos += 9 + rlen
    return count


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise BagError(f"unknown chunk compression {compression!r}")


def _chunk_payload(record: bytes) -> tuple[int, bytes]:
    """(stored CRC, uncompressed records) of a chunk record (opcode included)."""
    op, length = struct.unpack_from("<BQ", record, 0)
    if op != OP_CHUNK or length != len(record) - 9:
        raise BagError(f"not a chunk record (opcode 0x{op:02x}, length {length})")
    _, _, usize, crc = struct.unpack_from("<QQQI", record, 9)
    compression, at = _string(record, 9 + 28)
    (csize,) = struct.unpack_from("<Q", record, at)
    data = record[at + 8:at + 8 + csize]
    if len(data) != csize:
        raise BagError(f"chunk data is {len(data)} bytes, its header says {csize}")
    raw = _decompress(data, compression, usize)
    if len(raw) != usize:
        raise BagError(f"chunk decompresses to {len(raw)} bytes, its header says {usize}")
    return crc, raw


def check_mcap(path: str | Path) -> McapIntegrity:
    """Read every chunk of an MCAP file and check its CRC (see the module docstring).

    Raises:
        BagError: the file is no MCAP file or its summary cannot be read.
    """
    p = Path(path)
    checks = []
    try:
        with open(p, "rb") as f:
            size = p.stat().st_size
            if _read(f, 0, len(MAGIC)) != MAGIC:
                raise BagError("not an MCAP file (bad magic)")
            for i, (offset, length, start, stop, mi_off, mi_len) in enumerate(_chunk_index(f, size)):
                try:
                    messages = _message_count(f, mi_off, mi_len)
                except (BagError, struct.error):
                    messages = 0
                try:
                    crc, raw = _chunk_payload(_read(f, offset, length))
                    actual = zlib.crc32(raw)
                    ok, reason = (None, "") if crc == 0 else (actual == crc, "" if actual == crc else
                                                              f"CRC {actual:08x} != stored {crc:08x}")
                except (BagError, struct.error, ValueError, RuntimeError) as err:  # zstd/lz4 raise their own
                    crc, ok, reason = 0, False, f"unreadable ({err})"
                checks.append(ChunkCheck(i, offset, length, start, stop, messages, crc, ok, reason))
    except (OSError, struct.error, BagError) as err:
        raise BagError(f"cannot check the chunks of {p}: {err} - the bag is truncated or corrupt") from err
    return McapIntegrity(p, tuple(checks))


def stamp_chunk_crcs(path: str | Path) -> int:
    """Write the CRC-32 of every chunk whose CRC field is 0, in place; the number written.

    Raises:
        BagError: a chunk cannot be read (the file is damaged already).
    """
    p = Path(path)
    written = 0
    with open(p, "r+b") as f:
        for offset, length, *_ in _chunk_index(f, p.stat().st_size):
            crc, raw = _chunk_payload(_read(f, offset, length))
            if crc == 0:
                f.seek(offset + CRC_OFFSET)
                f.write(struct.pack("<I", zlib.crc32(raw)))
                written += 1
    return written

"""The replay's durable log: append-only record files of encoded segments (docs/DESIGN.md Sec. 4).

The replay server acks a segment only after it is in this log, so an acked segment survives a
kill -9 (and, with fsync "always", a power cut); on restart the ring is rebuilt from it.

Files are `<dir>/seg-<n:08d>.log`, numbered from 0, rotated when one passes `max_file_bytes`.
A file is a sequence of records:

    record  = MAGIC (4 bytes) | u32 payload length | u32 crc32(payload) | payload
    payload = u32 frame count | u32 length of each frame | the frames' bytes, in order

all little-endian. The frames are exactly a SEGMENT message as `shared.wire.segment_to_frames`
builds it, so reading back goes through `shared.wire.decode_segment` and its validation: nothing
here interprets the bytes, and nothing is ever unpickled.

A torn write (the process died inside `append`) leaves a short or mismatching last record. Reading
stops at the first record whose magic, length or crc is wrong, reports it, and truncates that file
there so later appends follow the good records. Older files are deleted by the caller as the ring
evicts their rows (`delete_files_before`), which keeps disk use within capacity plus one file.
"""

from __future__ import annotations

import logging
import os
import re
import struct
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from shared.files import fsync_dir

MAGIC = b"LZS1"
_HEAD = struct.Struct("<4sII")  # magic, payload length, crc32
_U32 = struct.Struct("<I")
_NAME = re.compile(r"^seg-(\d{8})\.log$")
MAX_RECORD_BYTES = 1 << 31  # a length field above this is corruption, not a record
MAX_FRAMES = 1024

FsyncPolicy = Literal["always", "none"]

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LogRecord:
    """One record read back: where it lies and its frames (memoryviews of one buffer)."""

    file_no: int
    offset: int
    frames: list[memoryview]


@dataclass(frozen=True)
class TornRecord:
    """A record that failed its checks while reading; the file was truncated at `offset`."""

    file_no: int
    offset: int
    reason: str
    bytes_dropped: int


def _file_name(n: int) -> str:
    return f"seg-{n:08d}.log"



def encode_record(frames: Sequence[Any]) -> list[memoryview | bytes]:
    """The pieces of one record (header, frame table, frames), ready for a gathered write."""
    return _encode_record(frames)[0]


def _encode_record(frames: Sequence[Any]) -> tuple[list[memoryview | bytes], int]:
    """`encode_record` and the record's size in bytes."""
    views = []
    for f in frames:
        v = memoryview(f)
        if v.ndim != 1 or v.format != "B" or not v.c_contiguous:
            v = v.cast("B")
        views.append(v)
    if not 0 < len(views) <= MAX_FRAMES:
        raise ValueError(f"a record holds 1..{MAX_FRAMES} frames, got {len(views)}")
    sizes = [v.nbytes for v in views]
    table = struct.pack(f"<{len(sizes) + 1}I", len(sizes), *sizes)
    length = len(table) + sum(sizes)
    if length > MAX_RECORD_BYTES:
        raise ValueError(f"record of {length} bytes exceeds {MAX_RECORD_BYTES}")
    crc = zlib.crc32(table)
    for v in views:
        crc = zlib.crc32(v, crc)
    return [_HEAD.pack(MAGIC, length, crc), table, *views], _HEAD.size + length


def decode_payload(payload: memoryview) -> list[memoryview]:
    """Split a record payload into its frames; ValueError if the frame table is inconsistent."""
    if payload.nbytes < 4:
        raise ValueError("payload shorter than its frame count")
    (count,) = _U32.unpack_from(payload, 0)
    if not 0 < count <= MAX_FRAMES or 4 + 4 * count > payload.nbytes:
        raise ValueError(f"payload frame count {count} does not fit")
    lengths = struct.unpack_from(f"<{count}I", payload, 4)
    pos = 4 + 4 * count
    if pos + sum(lengths) != payload.nbytes:
        raise ValueError("payload frame lengths do not add up to its size")
    frames = []
    for n in lengths:
        frames.append(payload[pos:pos + n])
        pos += n
    return frames


class SegmentLog:
    """Append-only, crc-checked record files in one directory (see the module docstring).

    Call `replay()` once before appending (an `append` without it runs the same recovery): it
    checks every record and cuts a torn tail, so new records never follow garbage. Not
    thread-safe: the replay server's loop is its only user.
    """

    def __init__(self, directory: str | Path, max_file_bytes: int = 256 << 20,
                 fsync: FsyncPolicy = "always") -> None:
        if fsync not in ("always", "none"):
            raise ValueError(f"fsync policy must be 'always' or 'none', got {fsync!r}")
        if max_file_bytes < 1:
            raise ValueError("max_file_bytes must be positive")
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.max_file_bytes = int(max_file_bytes)
        self.fsync = fsync
        self.torn: list[TornRecord] = []  # what the last replay() cut
        self._fd: int | None = None
        self._file_no = -1  # the file appends go to
        self._size = 0  # its size
        self._recovered = False
        self._dirty = False  # written since the last fsync

    # ------------------------------------------------------------------------------------------
    def file_numbers(self) -> list[int]:
        """Numbers of the record files present, ascending."""
        out = []
        for p in self.dir.iterdir():
            m = _NAME.match(p.name)
            if m:
                out.append(int(m.group(1)))
        return sorted(out)

    def path(self, file_no: int) -> Path:
        return self.dir / _file_name(file_no)

    @property
    def current_file(self) -> int:
        """The file the next append goes to (-1 before the first append or replay)."""
        return self._file_no

    def disk_bytes(self) -> int:
        """Bytes in all record files."""
        return sum(self.path(n).stat().st_size for n in self.file_numbers())

    # ------------------------------------------------------------------------------------------
    def replay(self) -> Iterator[LogRecord]:
        """Every good record of every file, oldest first. A bad record (magic, length, crc, frame
        table) ends its file: it is logged, listed in `self.torn`, and the file is truncated
        there. Later files are still read (a torn write can only be the newest file's last
        record; anything else is corruption, and the records after it are still good)."""
        self._close_fd()
        self.torn = []
        numbers = self.file_numbers()
        for n in numbers:
            yield from self._read_file(n)
        self._recovered = True
        self._file_no = numbers[-1] if numbers else 0
        self._size = self.path(self._file_no).stat().st_size if numbers else 0

    def _read_file(self, n: int) -> Iterator[LogRecord]:
        path = self.path(n)
        size = path.stat().st_size
        with open(path, "rb") as f:
            offset = 0
            while offset < size:
                reason = None
                head = f.read(_HEAD.size)
                if len(head) < _HEAD.size:
                    reason = f"torn header ({len(head)} of {_HEAD.size} bytes)"
                else:
                    magic, length, crc = _HEAD.unpack(head)
                    if magic != MAGIC:
                        reason = f"bad magic {magic!r}"
                    elif length > size - offset - _HEAD.size:
                        reason = f"torn payload ({size - offset - _HEAD.size} of {length} bytes)"
                    else:
                        payload = f.read(length)
                        if len(payload) != length or zlib.crc32(payload) != crc:
                            reason = "crc mismatch"
                        else:
                            try:
                                frames = decode_payload(memoryview(payload))
                            except ValueError as e:
                                reason = f"bad frame table: {e}"
                if reason is not None:
                    self._cut(n, offset, size, reason)
                    return
                yield LogRecord(n, offset, frames)
                offset += _HEAD.size + length

    def _cut(self, n: int, offset: int, size: int, reason: str) -> None:
        torn = TornRecord(n, offset, reason, size - offset)
        self.torn.append(torn)
        _log.warning("replay log %s: %s at offset %d; dropping the last %d bytes",
                     self.path(n), reason, offset, size - offset)
        with open(self.path(n), "r+b") as f:
            f.truncate(offset)
            f.flush()
            os.fsync(f.fileno())

    # ------------------------------------------------------------------------------------------
    def append(self, frames: Sequence[Any], sync: bool | None = None) -> tuple[int, int]:
        """Write one record; return (file number, offset). With the "always" policy it is on disk
        (fsync) when this returns, unless `sync=False` asks to defer that to `sync()` (group
        commit: several appends, one fsync, then the acks)."""
        return self.append_many([frames], sync)[0]

    def append_many(self, records: Sequence[Sequence[Any]], sync: bool | None = None
                    ) -> list[tuple[int, int]]:
        """Write several records, in order, with one gathered write per file they land in;
        return (file number, offset) of each. Rotation and `sync` as for `append`: every record
        is written (and under "always", unless sync=False, on disk) when this returns."""
        if not self._recovered:
            for _ in self.replay():
                pass
        out: list[tuple[int, int]] = []
        pending: list[memoryview | bytes] = []  # pieces for the current file, not yet written
        pending_bytes = 0
        for frames in records:
            pieces, nbytes = _encode_record(frames)
            size = self._size + pending_bytes
            if self._fd is not None and size > 0 and size + nbytes > self.max_file_bytes:
                self._write_pending(pending, pending_bytes)
                pending, pending_bytes = [], 0
                self._rotate()
            if self._fd is None:
                self._open(self._file_no)
            out.append((self._file_no, self._size + pending_bytes))
            pending += pieces
            pending_bytes += nbytes
        self._write_pending(pending, pending_bytes)
        if sync is None:
            sync = self.fsync == "always"
        if sync:
            self.sync()
        return out

    def _write_pending(self, pieces: list[memoryview | bytes], nbytes: int) -> None:
        if pieces:
            _write_all(self._fd, pieces)  # type: ignore[arg-type]
            self._size += nbytes
            self._dirty = True

    def sync(self) -> None:
        """fsync the current file if it was written since the last sync (policy "always" only)."""
        if self._dirty and self._fd is not None and self.fsync == "always":
            os.fdatasync(self._fd)
        self._dirty = False

    def _open(self, n: int) -> None:
        path = self.path(n)
        new = not path.exists()
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._file_no = n
        self._size = os.fstat(self._fd).st_size
        if new and self.fsync == "always":
            fsync_dir(self.dir)  # the new name must survive a crash too

    def _rotate(self) -> None:
        self.sync()
        self._close_fd()
        self._open(self._file_no + 1)

    def delete_files_before(self, file_no: int) -> list[int]:
        """Delete the record files numbered below `file_no` (never the current one); return them."""
        gone = []
        for n in self.file_numbers():
            if n >= file_no or n >= self._file_no:
                break
            self.path(n).unlink(missing_ok=True)
            gone.append(n)
        if gone and self.fsync == "always":
            fsync_dir(self.dir)
        return gone

    def _close_fd(self) -> None:
        if self._fd is not None:
            if self._dirty and self.fsync == "always":
                os.fdatasync(self._fd)
            os.close(self._fd)
            self._fd = None
            self._dirty = False

    def close(self) -> None:
        """Flush (fsync under "always") and close."""
        self._close_fd()


def _write_all(fd: int, pieces: list[memoryview | bytes]) -> None:
    views = [memoryview(p) for p in pieces]
    i = 0
    while i < len(views):
        batch = views[i:i + 512]  # under IOV_MAX
        n = os.writev(fd, batch)
        for v in batch:  # skip what was written; a partial write resumes inside a piece
            if n >= v.nbytes:
                n -= v.nbytes
                i += 1
            else:
                views[i] = v[n:]
                break

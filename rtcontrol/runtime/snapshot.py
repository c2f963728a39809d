"""A byte string one process publishes and another reads, in shared memory, without locks.

The region is a memfd (anonymous, gone with the last process that maps it; passed to the reader
as an inherited file descriptor) laid out as

    seq u64 | length u32 | crc32 u32 | data[capacity]

The writer makes `seq` odd, writes data, length and checksum, then makes `seq` even (a seqlock).
A reader copies length, checksum and data between two reads of an even, unchanged `seq` and
checks the CRC, so a torn copy is never returned even where the CPU reorders stores. The writer
never waits for a reader; a reader retries (a write takes microseconds).
"""

from __future__ import annotations

import mmap
import os
import struct
import time
import zlib

_HEAD = struct.Struct("<QII")
CAPACITY = 1 << 18     # a status reply is a few kB


class SnapshotError(ValueError):
    """Too large to publish, or no consistent copy could be read."""


class SharedSnapshot:
    def __init__(self, fd: int, capacity: int, *, owner: bool) -> None:
        self.fd = fd
        self.capacity = capacity
        self.owner = owner
        self._mm = mmap.mmap(fd, _HEAD.size + capacity, mmap.MAP_SHARED,
                             mmap.PROT_READ | (mmap.PROT_WRITE if owner else 0))
        self._seq = 0
        self._cached: tuple[int, bytes] | None = None

    @classmethod
    def create(cls, capacity: int = CAPACITY) -> SharedSnapshot:
        """A new region; its `fd` is inheritable by a child (pass_fds) and closed with close()."""
        fd = os.memfd_create("rtcontrol-snapshot", os.MFD_CLOEXEC)
        os.ftruncate(fd, _HEAD.size + capacity)
        return cls(fd, capacity, owner=True)

    @classmethod
    def attach(cls, fd: int) -> SharedSnapshot:
        """Map a region created by another process, read-only."""
        size = os.fstat(fd).st_size
        if size <= _HEAD.size:
            raise SnapshotError(f"snapshot region of {size} bytes is too small")
        return cls(fd, size - _HEAD.size, owner=False)

    # -- writer ------------------------------------------------------------------------------------

    def publish(self, data: bytes) -> None:
        if not self.owner:
            raise SnapshotError("this side only reads the snapshot")
        if len(data) > self.capacity:
            raise SnapshotError(f"snapshot of {len(data)} bytes exceeds {self.capacity}")
        mm = self._mm
        self._seq += 1                                   # odd: a write is under way
        struct.pack_into("<Q", mm, 0, self._seq)
        mm[_HEAD.size:_HEAD.size + len(data)] = data
        struct.pack_into("<II", mm, 8, len(data), zlib.crc32(data))
        self._seq += 1                                   # even: consistent again
        struct.pack_into("<Q", mm, 0, self._seq)

    # -- reader ------------------------------------------------------------------------------------

    def sequence(self) -> int:
        """The current sequence number (0: nothing published yet)."""
        return int(struct.unpack_from("<Q", self._mm, 0)[0])

    def read(self, timeout_s: float = 0.1) -> bytes | None:
        """The last published bytes (None before the first publication)."""
        mm = self._mm
        deadline = time.monotonic() + timeout_s
        while True:
            s1 = self.sequence()
            if s1 == 0:
                return None
            cached = self._cached
            if cached is not None and cached[0] == s1:
                return cached[1]
            if not s1 & 1:
                _, length, crc = _HEAD.unpack_from(mm, 0)
                if length <= self.capacity:
                    data = mm[_HEAD.size:_HEAD.size + length]
                    if self.sequence() == s1 and zlib.crc32(data) == crc:
                        self._cached = (s1, data)
                        return data
            if time.monotonic() > deadline:
                raise SnapshotError("no consistent snapshot within the timeout")
            time.sleep(0)   # let the writer finish

    def close(self) -> None:
        try:
            self._mm.close()
        except (BufferError, ValueError):
            pass
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

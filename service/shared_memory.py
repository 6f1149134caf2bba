"""System shared memory, as Triton's extension has it: a client on the same host registers a
region (a POSIX shared-memory object, `key`, and a byte range of it) under a name, and names it
in an inference request instead of sending tensor bytes. `tritonclient.utils.shared_memory`
makes such objects.

The object is never mapped: inputs are copied out with pread and outputs written with pwrite.
A client that truncates a mapped object while the server reads or writes it kills the server
with SIGBUS (a fault no Python handler can resume from); a short pread is an error instead, and
a pwrite past the end only extends the client's own object. Each use also re-checks that the
object is still the one registered and long enough, so a truncation or unlink is an error
naming the region. A client must not change an input region until its answer has arrived (as
with Triton).

A key opens only a regular file in /dev/shm itself, never through a symlink (O_NOFOLLOW), and
at most MAX_REGIONS are registered at once: each holds a descriptor.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import stat
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mlvq.service.errors import BadRequest, NotFound, TooLarge

logger = logging.getLogger(__name__)

SHM_DIR = Path("/dev/shm")  # where Linux keeps POSIX shared-memory objects
MAX_REGIONS = 64  # registered at once; http_limits keeps their descriptors in reserve
_KEY = re.compile(r"/?[A-Za-z0-9._-]{1,250}")
_OPEN_FLAGS = os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC  # NONBLOCK: a FIFO


@dataclass(eq=False)
class Region:
    name: str
    key: str
    offset: int
    byte_size: int
    fd: int
    identity: tuple[int, int]  # (st_dev, st_ino) of the object registered

    def status(self) -> dict[str, int | str]:
        return {"name": self.name, "key": self.key, "offset": self.offset,
                "byte_size": self.byte_size}


def _path(key: Any) -> Path:
    bare = key.lstrip("/") if isinstance(key, str) else ""
    if not isinstance(key, str) or not _KEY.fullmatch(key) or bare in (".", ".."):
        raise BadRequest(f"shared memory key {str(key)[:80]!r} is not a POSIX shared-memory name "
                         "(\"/name\", letters, digits, '.', '_', '-')")
    return SHM_DIR / bare


def _count(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise BadRequest(f"{what} must be a non-negative integer, got {value!r}")
    return value


class SharedMemoryRegistry:
    """Registered regions by name; thread-safe (decoding runs on worker threads too)."""

    def __init__(self) -> None:
        self._regions: dict[str, Region] = {}
        self._lock = threading.Lock()

    @property
    def active(self) -> bool:
        """Whether any region is registered."""
        return bool(self._regions)

    def register(self, name: str, key: Any, offset: object, byte_size: object) -> None:
        offset, byte_size = _count(offset, "offset"), _count(byte_size, "byte_size")
        if not name:
            raise BadRequest("a shared memory region needs a name")
        if byte_size == 0:
            raise BadRequest(f"shared memory region {name!r}: byte_size must be above 0")
        path = _path(key)
        with self._lock:
            if name in self._regions:
                raise BadRequest(f"shared memory region {name!r} is already registered; "
                                 "unregister it first")
            if len(self._regions) >= MAX_REGIONS:
                raise TooLarge(f"{MAX_REGIONS} shared memory regions are registered, the most "
                               "this server holds; unregister one first")
            fd = _open(name, key, path)
            try:
                st = os.fstat(fd)
                if offset + byte_size > st.st_size:
                    raise BadRequest(f"shared memory region {name!r}: bytes [{offset}, "
                                     f"{offset + byte_size}) are not inside {key!r}, which "
                                     f"has {st.st_size} bytes")
            except BaseException:
                os.close(fd)
                raise
            self._regions[name] = Region(name, key, offset, byte_size, fd,
                                         (st.st_dev, st.st_ino))
        logger.info("registered shared memory region %s: %s [%d, %d)", name, key, offset,
                    offset + byte_size)

    def unregister(self, name: str = "") -> None:
        """Unregister `name`, or every region when it is empty; an unknown name is no error
        (as with Triton)."""
        with self._lock:
            names = [name] if name else list(self._regions)
            regions = [self._regions.pop(n) for n in names if n in self._regions]
        for region in regions:
            os.close(region.fd)
            logger.info("unregistered shared memory region %s", region.name)

    def status(self, name: str = "") -> list[dict[str, int | str]]:
        with self._lock:
            if name and name not in self._regions:
                raise NotFound(f"no shared memory region {name!r} is registered")
            return [r.status() for n, r in sorted(self._regions.items()) if not name or n == name]

    def check(self, name: str, offset: object, byte_size: object, what: str) -> None:
        """That bytes [offset, offset + byte_size) of region `name` can be used now; `what`
        names the tensor in errors."""
        self._locate(name, offset, byte_size, what)

    def read(self, name: str, offset: object, byte_size: object, what: str,
             take: Callable[[int], None]) -> memoryview:
        """A copy of bytes [offset, offset + byte_size) of region `name`; `take` accounts them
        (the in-flight budget) before they are read."""
        fd, start, n = self._locate(name, offset, byte_size, what)
        take(n)
        # a NumPy buffer: in huge pages where the kernel offers them (a 22 MB frame read in
        # 18 ms here, against 50 ms into bytes, page-faulted 4 KiB at a time)
        buf = np.empty(n, np.uint8)
        got = os.preadv(fd, [buf], start) if n else 0
        if got != n:  # truncated since the check: nothing past the end was touched
            raise BadRequest(f"{what}: shared memory region {name!r} shrank while it was read; "
                             "unregister the region")
        return memoryview(buf)

    def write(self, name: str, offset: int, data: memoryview, what: str) -> None:
        """Write `data` at `offset` of region `name` (checked again first: the object may have
        shrunk or gone while the answer was computed)."""
        fd, start, n = self._locate(name, offset, data.nbytes, what)
        done = 0
        while done < n:  # pwrite may write less than asked
            done += os.pwrite(fd, data[done:], start + done)

    def _locate(self, name: str, offset: object, byte_size: object,
                what: str) -> tuple[int, int, int]:
        """(descriptor, start in the object, byte count) of a checked range of region `name`."""
        offset, byte_size = _count(offset, f"{what}: shared_memory_offset"), \
            _count(byte_size, f"{what}: shared_memory_byte_size")
        with self._lock:
            region = self._regions.get(name)
            if region is None:
                raise BadRequest(f"{what}: shared memory region {name!r} is not registered")
            if offset + byte_size > region.byte_size:
                raise BadRequest(f"{what}: bytes [{offset}, {offset + byte_size}) run past "
                                 f"shared memory region {name!r} ({region.byte_size} bytes)")
            self._check_alive(region)
            return region.fd, region.offset + offset, byte_size

    def _check_alive(self, region: Region) -> None:
        """The object must still exist under its key, be the one registered, and be long
        enough."""
        try:
            st = os.stat(_path(region.key), follow_symlinks=False)
            size = os.fstat(region.fd).st_size
        except OSError:
            st, size = None, 0
        if st is None or (st.st_dev, st.st_ino) != region.identity:
            raise BadRequest(f"shared memory region {region.name!r}: {region.key!r} no longer "
                             "exists (it was unlinked or replaced); unregister the region")
        if size < region.offset + region.byte_size:
            raise BadRequest(f"shared memory region {region.name!r}: {region.key!r} shrank to "
                             f"{size} bytes; unregister the region")

    def close(self) -> None:
        self.unregister("")


def _open(name: str, key: str, path: Path) -> int:
    """A descriptor of the regular file `path` in SHM_DIR, not followed through a symlink."""
    try:
        fd = os.open(path, _OPEN_FLAGS)
    except OSError as exc:
        reason = "it is a symbolic link" if exc.errno == errno.ELOOP else exc.strerror
        raise BadRequest(f"shared memory region {name!r}: cannot open {key!r} ({reason})") \
            from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_dev != os.stat(SHM_DIR).st_dev:
            raise BadRequest(f"shared memory region {name!r}: {key!r} is not a shared-memory "
                             f"object (a regular file in {SHM_DIR})")
    except BaseException:
        os.close(fd)
        raise
    return fd


class RequestRegions:
    """The registry as one request's decoding sees it (wire.Regions): each input read is
    accounted with `take` (the request's share of the in-flight budget)."""

    def __init__(self, registry: SharedMemoryRegistry,
                 take: Callable[[int], None] = lambda n: None):
        self._registry, self._take = registry, take

    def read(self, name: str, offset: Any, byte_size: Any, what: str) -> memoryview:
        return self._registry.read(name, offset, byte_size, what, self._take)

    def check(self, name: str, offset: Any, byte_size: Any, what: str) -> None:
        self._registry.check(name, offset, byte_size, what)

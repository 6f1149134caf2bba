"""Memory figures the benchmarks report, read from /proc/PID/status (Linux)."""

from __future__ import annotations

import resource
from pathlib import Path


def _status_kib(key: str, pid: int | str = "self") -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(f"{key}:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def rss_bytes(pid: int) -> int:
    """A process's resident memory now (0 where /proc has none)."""
    return (_status_kib("VmRSS", pid) or 0) * 1024


def peak_rss_mb() -> float:
    """This process's own peak resident memory. Linux keeps ru_maxrss across fork and exec, so
    a spawned child would report its parent's peak if that were larger; VmHWM belongs to the
    process's own address space. ru_maxrss where there is no /proc."""
    kib = _status_kib("VmHWM")
    return (kib if kib is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1024

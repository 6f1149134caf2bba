"""Progress on stderr, the one place the encoder reports long work: a bar with an ETA on a
terminal, plain lines at intervals in a log (a batch job's log showed nothing for 4 minutes:
a bar only draws on a terminal), or nothing.

A stage's `progress` is a mode: "bar", "lines" or "off" (True and False mean "bar" and "off");
`mode("auto")` picks "bar" on a terminal and "lines" elsewhere."""

from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

from tqdm import tqdm

MODES = ("auto", "bar", "lines", "off")
LINE_SECONDS = 30.0  # a plain line at most this often per stage (and one when the stage ends)


def mode(choice: str, stream: TextIO | None = None) -> str:
    """The mode `choice` (one of MODES) means on `stream` (stderr by default)."""
    if choice not in MODES:
        raise ValueError(f"unknown progress mode {choice!r} (one of: {', '.join(MODES)})")
    if choice != "auto":
        return choice
    return "bar" if (stream or sys.stderr).isatty() else "lines"


def bar(stage: str, total: int, progress: bool | str, unit: str = "texel"):
    """Progress of one stage (reading, setup, resampling, search, scales, writing): a tqdm bar
    with the rate and the time left, plain lines, or nothing (which costs nothing)."""
    if progress == "lines":
        return Lines(stage, total, unit)
    return tqdm(total=total, desc=f"{stage:<10}", unit=unit,
                disable=progress not in (True, "bar"), file=sys.stderr, leave=True,
                dynamic_ncols=True, smoothing=0.05, unit_scale=unit == "texel")


class Lines:
    """A stage's progress as plain lines, `search: 12288/16384 texels (75%), 41 s, about 14 s
    left`, at most every `every` seconds, and a last one when it ends; the part of tqdm's
    interface the encoder uses (update, close, a context manager)."""

    def __init__(self, stage: str, total: int, unit: str, *, every: float = LINE_SECONDS,
                 stream: TextIO | None = None, clock: Callable[[], float] = time.monotonic):
        self.stage, self.total, self.unit, self.every = stage, total, unit, every
        self.stream, self.clock = stream or sys.stderr, clock
        self.done = 0
        self.started = self.last = clock()
        self.closed = False

    def update(self, n: int = 1) -> None:
        self.done += n
        now = self.clock()
        if now - self.last >= self.every:
            self.last = now
            self._line(now)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._line(self.clock(), ended=True)

    def __enter__(self) -> "Lines":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _line(self, now: float, ended: bool = False) -> None:
        spent = now - self.started
        where = f"{self.done}/{self.total} {self.unit}{'s' if len(self.unit) > 1 else ''}"
        if ended:
            text = f"{self.stage}: {where}, done in {spent:.0f} s"
        else:
            share = self.done / self.total if self.total else 1.0
            left = f", about {spent * (1 - share) / share:.0f} s left" if share > 0 else ""
            text = f"{self.stage}: {where} ({100 * share:.0f}%), {spent:.0f} s{left}"
        print(text, file=self.stream, flush=True)

"""The order of the device thread's work: which rows of which queued requests go into the next
dispatch. It holds no lock and reads no clock (the worker locks it; tests drive it with their
own clock), and it never touches the device.

- A request is decoded in slices of at most `slice_rows` rows, so no request waits behind more
  than one slice of another's.
- A request of at most one slice is small. Small work goes first: after a slice of a big
  request, the queued small requests are next (merged where their key allows), so one that
  arrives while a slice decodes waits behind that slice only (a big request's last slice
  too is big work).
- No request starves. Once small work has taken a slice's worth of rows while a big request
  waited, the big request gets the next dispatch: a flood of small requests takes at most
  half the rows. Among requests of one kind the earliest deadline goes first: the time it
  was queued plus the time its remaining rows take (at the measured seconds per row). A
  shorter request passes a longer one only while it would finish before the longer one's
  deadline, which newer requests cannot move.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Hashable, Protocol

# A request of this many rows goes to the device alone: its launch is amortized already, and
# merging it would copy its rows into the merged batch (7 ms a 1920x1080 frame sent in chunks).
ALONE_ROWS = 1 << 16
# Seconds per row before the first dispatch is measured (PoCL on a 2-core VM, standard).
INITIAL_ROW_SECONDS = 5e-8


class Work(Protocol):
    """What the scheduler needs of a queued request (worker.Job)."""

    key: Hashable     # requests of one key can share a dispatch
    rows: int
    done_rows: int    # rows decoded so far (slices before this one)
    queued_at: float  # seconds, on the clock the caller uses


@dataclass(frozen=True)
class Part:
    """Rows [start, stop) of one request, decoded in the next dispatch."""

    job: Work
    start: int
    stop: int

    @property
    def rows(self) -> int:
        return self.stop - self.start


class Scheduler:
    def __init__(self, slice_rows: int, merge_rows: int,
                 row_seconds: float = INITIAL_ROW_SECONDS):
        if slice_rows < 1:
            raise ValueError("slice_rows must be at least 1")
        self.slice_rows = slice_rows
        self.merge_rows = max(1, min(merge_rows, slice_rows))  # a merged batch is one slice
        self.row_seconds = row_seconds
        self._queue: list[Work] = []
        self._small_rows = 0  # rows of small work dispatched while a big request waited

    def __len__(self) -> int:
        return len(self._queue)

    def __contains__(self, job: Work) -> bool:
        return job in self._queue

    def add(self, job: Work) -> None:
        self._queue.append(job)

    def remove(self, job: Work) -> None:
        self._queue.remove(job)

    def small(self, job: Work) -> bool:
        return job.rows <= self.slice_rows

    def mergeable(self, job: Work) -> bool:
        """Whether a dispatch led by this request can take others (merge)."""
        return job.rows < ALONE_ROWS and self.small(job)

    def deadline(self, job: Work) -> float:
        return job.queued_at + (job.rows - job.done_rows) * self.row_seconds

    def next(self) -> list[Part]:
        """The parts of the next dispatch, taken off the queue (a big request's slice; its
        request goes back with `requeue` once decoded); [] when nothing waits."""
        if not self._queue:
            return []
        small = [j for j in self._queue if self.small(j)]
        big = [j for j in self._queue if not self.small(j)]
        if not big:
            self._small_rows = 0  # no one is owed a slice
        take_small = bool(small) and self._small_rows < self.slice_rows
        head = min(small if take_small else big, key=self.deadline)
        self._queue.remove(head)
        stop = min(head.rows, head.done_rows + self.slice_rows)
        parts = [Part(head, head.done_rows, stop)]
        if take_small:
            self._small_rows += max(1, parts[0].rows)  # an empty request costs a launch
            self.merge(parts)
        else:
            self._small_rows = 0
        return parts

    def merge(self, parts: list[Part]) -> None:
        """Add to a dispatch of small work the queued small requests of its key, oldest first,
        while the dispatch stays within merge_rows (a request of ALONE_ROWS goes alone)."""
        head = parts[0].job
        if not self.mergeable(head):
            return
        rows = sum(p.rows for p in parts)
        for job in sorted(self._queue, key=lambda j: j.queued_at):
            if rows >= self.merge_rows:
                break
            left = job.rows - job.done_rows
            if job.key == head.key and job.rows < ALONE_ROWS and rows + left <= self.merge_rows:
                self._queue.remove(job)
                parts.append(Part(job, job.done_rows, job.rows))
                rows += left
                self._small_rows += max(1, left)

    def requeue(self, job: Work) -> None:
        """A request whose slice was decoded (done_rows advanced) and has rows left."""
        if job.done_rows < job.rows:
            self._queue.append(job)

    def observe(self, rows: int, seconds: float) -> None:
        """A dispatch's measured time: the deadlines' seconds per row follow it (a moving
        average over about 16 dispatches of at least a slice's tenth)."""
        if rows >= max(1, self.slice_rows // 10) and seconds > 0:
            self.row_seconds += (seconds / rows - self.row_seconds) / 16

"""The device thread's order of work (service/scheduler.py), on a fake clock: slices cover a
request once, small requests go first and wait behind one slice at most, and neither a flood
of small requests nor a stream of shorter big ones starves a request."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from mlvq.service.scheduler import ALONE_ROWS, Scheduler

SLICE = 1 << 18
ROW_S = 5e-8      # the fake device: seconds per row
LAUNCH_S = 2e-4   # and per dispatch


@dataclass(eq=False)
class FakeJob:
    name: str
    rows: int
    queued_at: float = 0.0
    key: str = "a"
    done_rows: int = 0


def simulate(sched: Scheduler, arrivals: list[FakeJob]) -> list[tuple[float, list]]:
    """Run the fake device until every request is decoded: each job enters the queue at its
    queued_at; returns (start time, parts) per dispatch."""
    pending = sorted(arrivals, key=lambda j: j.queued_at)
    clock, log = 0.0, []
    while pending or len(sched):
        while pending and pending[0].queued_at <= clock:
            sched.add(pending.pop(0))
        parts = sched.next()
        if not parts:
            clock = pending[0].queued_at
            continue
        log.append((clock, parts))
        clock += sum(p.rows for p in parts) * ROW_S + LAUNCH_S
        for p in parts:
            p.job.done_rows = p.stop
            sched.requeue(p.job)
    return log


def finished_at(log, job) -> float:
    start, parts = [(t, ps) for t, ps in log if any(p.job is job for p in ps)][-1]
    return start + sum(p.rows for p in parts) * ROW_S + LAUNCH_S


def test_a_big_request_is_decoded_in_slices_that_cover_it_once():
    job = FakeJob("frame", 10 * SLICE + 7)
    log = simulate(Scheduler(SLICE, 1 << 21), [job])
    spans = [(p.start, p.stop) for _, parts in log for p in parts]
    assert spans == [(k * SLICE, min((k + 1) * SLICE, job.rows)) for k in range(11)]


@pytest.mark.parametrize("rows", [0, 1, SLICE])
def test_a_request_of_one_slice_or_less_is_one_dispatch(rows):
    job = FakeJob("one", rows)
    log = simulate(Scheduler(SLICE, 1 << 21), [job])
    assert [(p.start, p.stop) for _, parts in log for p in parts] == [(0, rows)]


def test_a_small_request_goes_before_the_rest_of_an_earlier_frame():
    sched = Scheduler(SLICE, 1 << 21)
    frame, small = FakeJob("frame", 8 * SLICE), FakeJob("small", 1000, queued_at=1.0)
    sched.add(frame)
    first = sched.next()
    assert first[0].job is frame
    frame.done_rows = first[0].stop
    sched.requeue(frame)
    sched.add(small)
    assert [p.job for p in sched.next()] == [small]


def test_small_requests_wait_behind_one_slice_at_most_under_frames():
    """The issue's load: three render nodes' 1920x1080 frames queued back to back, and a
    1000-row request every 50 ms."""
    frames = [FakeJob(f"frame{k}.{n}", 1920 * 1080, queued_at=0.0, key="f")
              for n in range(3) for k in range(3)]
    smalls = [FakeJob(f"small{k}", 1000, queued_at=0.05 * k + 0.013, key="s")
              for k in range(20)]
    log = simulate(Scheduler(SLICE, 1 << 21), frames + smalls)
    for small in smalls:
        started = next(t for t, ps in log if any(p.job is small for p in ps))
        # only the dispatch under way when it arrived, at most one slice, went before it
        assert not [t for t, _ in log if small.queued_at < t < started], small.name
        assert started - small.queued_at <= SLICE * ROW_S + LAUNCH_S
    # the frames finish one after another, not interleaved: each frame's rate is kept
    order = [ps[0].job.name for _, ps in log if ps[0].job.key == "f"]
    assert order == sorted(order, key=lambda name: [j.name for j in frames].index(name))


def test_a_flood_of_small_requests_leaves_a_big_one_half_the_rows():
    big = FakeJob("big", 6 * SLICE, queued_at=0.0, key="b")
    # five times the small work the device can do: 10 000 rows (0.5 ms) every 0.1 ms
    flood = [FakeJob(f"s{k}", 10000, queued_at=1e-4 * k, key=f"k{k % 3}") for k in range(2000)]
    log = simulate(Scheduler(SLICE, 1 << 21), [big, *flood])
    big_at = [i for i, (_, ps) in enumerate(log) if ps[0].job is big]
    assert len(big_at) == 6
    for before, after in zip([-1, *big_at], big_at):
        small_rows = sum(p.rows for _, ps in log[before + 1:after] for p in ps)
        assert small_rows < 2 * SLICE
    assert finished_at(log, big) < finished_at(log, flood[-1]) / 2


def test_a_long_request_is_not_starved_by_a_stream_of_shorter_ones():
    """Shortest-first alone would decode the long request after every frame; by deadline it
    goes once newer frames could no longer finish before it would have."""
    long = FakeJob("long", 40 * SLICE, queued_at=0.0, key="l")
    alone = 40 * SLICE * ROW_S
    # a 4-slice frame always waiting, for 10 times the long request's own time
    frames = [FakeJob(f"f{k}", 4 * SLICE, queued_at=k * 4 * SLICE * ROW_S, key="f")
              for k in range(100)]
    log = simulate(Scheduler(SLICE, 1 << 21), [long, *frames])
    assert finished_at(log, long) < 3 * alone
    # and the frames that would finish before its deadline passed it
    assert finished_at(log, frames[0]) <= next(t for t, ps in log if ps[0].job is long)


def test_a_shorter_big_request_passes_a_longer_one_queued_just_before():
    sched = Scheduler(SLICE, 1 << 21)
    frame, tile = FakeJob("frame", 8 * SLICE), FakeJob("tile", 2 * SLICE, queued_at=1e-3)
    sched.add(frame)
    sched.add(tile)
    assert sched.next()[0].job is tile


def test_small_requests_of_one_key_share_a_dispatch_up_to_the_merge_budget():
    sched = Scheduler(SLICE, 5000)
    jobs = [FakeJob(f"j{k}", 2000, queued_at=k, key="a" if k != 1 else "b") for k in range(5)]
    alone = FakeJob("alone", ALONE_ROWS, queued_at=0.5)
    for job in [*jobs, alone]:
        sched.add(job)
    assert [p.job.name for p in sched.next()] == ["j0", "j2"]  # j3 would pass 5000 rows
    assert [p.job.name for p in sched.next()] == ["alone"]  # earlier deadline than j1
    assert [p.job.name for p in sched.next()] == ["j1"]
    assert [p.job.name for p in sched.next()] == ["j3", "j4"]
    assert sched.next() == [] and len(sched) == 0


def test_the_row_cost_follows_the_measured_dispatches():
    sched = Scheduler(SLICE, 1 << 21, row_seconds=1e-6)
    for _ in range(200):
        sched.observe(SLICE, SLICE * 2e-8)
    sched.observe(10, 1.0)  # a tiny dispatch is all launch: not a row cost
    assert sched.row_seconds == pytest.approx(2e-8, rel=1e-3)


def test_a_slice_size_below_one_row_is_refused():
    with pytest.raises(ValueError, match="slice_rows"):
        Scheduler(0, 1 << 21)

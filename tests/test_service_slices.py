"""Requests decoded in slices by the device worker (service/scheduler.py): the answers are
those of one unsliced dispatch, bit for bit, for every size, mask and preset,
and a small request queued behind a big one is decoded before the big one's first slice."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest

from mlvq.service.config import ServiceConfig
from mlvq.service.core import Core
from mlvq.service.errors import BadRequest
from mlvq.service.testing import Intercepted, available_backend, write_material_set
from mlvq.service.wire import query
from mlvq.testing import random_coords

SLICE = 1000


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    path, _ = write_material_set(tmp_path_factory.mktemp("slices"), seed=4)
    return path


async def started(core: Core) -> Core:
    core.start()
    while not core.ready:
        await asyncio.sleep(0.01)
    return core


def answers(path, slice_rows: int, cases: list[dict]) -> list:
    """Each case's answer (rgb and preset used) from a core slicing at slice_rows."""
    core = Core(ServiceConfig(materials=[str(path)], backend=available_backend(),
                              slice_rows=slice_rows))

    async def run():
        await started(core)
        try:
            got = []
            for case in cases:
                q = query(case["coords"], material="first", quality=case.get("quality"),
                          mask=case.get("mask"), max_error=case.get("max_error"))
                answer = await core.evaluate(q)
                got.append((answer.rgb.copy(), answer.quality))
            return got
        finally:
            core.stop()
    return asyncio.run(run())


def test_slicing_changes_no_answer_bit_for_bit(material):
    rng = np.random.default_rng(3)
    cases = []
    for n in (0, 1, SLICE - 1, SLICE, SLICE + 1, 4 * SLICE + 17):
        x = random_coords(n, seed=n, below_horizon=0.3)  # skipped rows in every slice
        cases += [{"coords": x}, {"coords": x, "quality": "full"},
                  {"coords": x, "mask": rng.random(n) < 0.6},
                  {"coords": x, "quality": "auto", "max_error": 0.05}]
    sliced = answers(material, SLICE, cases)
    whole = answers(material, 1 << 21, cases)
    for case, (a, qa), (b, qb) in zip(cases, sliced, whole):
        assert qa == qb
        assert a.shape == b.shape == (case["coords"].shape[0], 3)
        assert a.tobytes() == b.tobytes(), f"{case['coords'].shape[0]} rows differ when sliced"


def test_an_invalid_row_in_a_later_slice_is_named(material):
    x = random_coords(3 * SLICE, seed=1)
    x[2 * SLICE + 5, 2] = np.nan

    core = Core(ServiceConfig(materials=[str(material)], backend=available_backend(),
                              slice_rows=SLICE))

    async def run():
        await started(core)
        try:
            with pytest.raises(BadRequest, match=str(2 * SLICE + 5)):
                await core.evaluate(query(x, material="first"))
            # the worker goes on with the next request
            assert (await core.evaluate(query(x[:10], material="first"))).rgb.shape == (10, 3)
        finally:
            core.stop()
    asyncio.run(run())


def test_a_small_request_queued_behind_a_big_one_goes_first(material):
    core = Core(ServiceConfig(materials=[str(material)], backend=available_backend(),
                              slice_rows=SLICE, batch_wait_ms=0))
    calls: list[int] = []
    make = core.worker.new_evaluator

    def recorded(inner, material, coords, *args, **kw):
        calls.append(len(coords))
        return inner.evaluate(material, coords, *args, **kw)
    core.worker.new_evaluator = lambda mset: Intercepted(make(mset), recorded)

    async def run():
        await started(core)
        try:
            await core.evaluate(query(random_coords(5), material="first"))  # resident now
            release = threading.Event()
            core.worker.control(lambda: release.wait(30))
            await asyncio.sleep(0.05)  # the device thread is parked
            calls.clear()
            big = asyncio.ensure_future(core.evaluate(query(random_coords(3 * SLICE + 1),
                                                            material="first")))
            await asyncio.sleep(0.01)
            small = asyncio.ensure_future(core.evaluate(query(random_coords(20),
                                                              material="first")))
            while len(core.worker._jobs) < 2:
                await asyncio.sleep(0.005)
            release.set()
            await asyncio.gather(big, small)
        finally:
            core.stop()
    asyncio.run(run())
    assert calls == [20, SLICE, SLICE, SLICE, 1]

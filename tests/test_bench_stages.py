"""The stages of one request from the server's own timers (bench/stages.py, as bench scene and
bench service print them): every stage a transport times is there, once per request; the
times are not asserted (the benchmarks measure them)."""

from __future__ import annotations

import http.client
import io

import numpy as np
import pytest
import tritonclient.grpc as tgrpc

from mlvq.bench import stages
from mlvq.bench.mixed_load import post_rows
from mlvq.service.config import ServiceConfig
from mlvq.service.server import ServerThread
from mlvq.service.testing import write_material_set
from mlvq.testing import random_coords

ROWS = 20_000


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    path, _ = write_material_set(tmp_path_factory.mktemp("stages"))
    config = ServiceConfig(materials=[str(path)], port=0, grpc_port=0, backend="numpy")
    with ServerThread(config) as running:
        yield running


def test_a_rest_frame_has_every_stage(server):
    body = random_coords(ROWS).tobytes()
    conn = http.client.HTTPConnection("127.0.0.1", server.config.port, timeout=60)
    got = stages.measure(server.url, lambda: post_rows(conn, "/evaluate?material=first", body,
                                                       ROWS))
    conn.close()
    assert got["requests"] == 1
    assert all(got[s] is not None and got[s] >= 0 for s in stages.STAGES), got
    assert got["decode"] > 0 and got["outside"] is not None
    assert sum(got[s] for s in stages.STAGES) + got["outside"] == pytest.approx(got["total"])


def test_grpc_has_no_receive_or_send_of_its_own(server):
    """gRPC receives and sends the message outside the handler: those stages are outside."""
    client = tgrpc.InferenceServerClient(server.grpc_target)
    x = random_coords(ROWS)
    inp = tgrpc.InferInput("COORDS", list(x.shape), "FP32")
    inp.set_data_from_numpy(x)
    got = stages.measure(server.url, lambda: client.infer("first", [inp]))
    client.close()
    assert got["receive"] is None and got["send"] is None
    assert got["parse"] > 0 and got["decode"] > 0 and got["encode"] > 0 and got["requests"] == 1


def test_the_table_shows_each_stage_against_a_copy():
    rates = stages.copy_rates(1 << 20, repeats=2)
    assert rates["warm_bytes_per_s"] > 0 and rates["fresh_bytes_per_s"] > 0
    got = {**dict.fromkeys(stages.STAGES, 0.001), "receive": None, "outside": 0.002,
           "total": 0.01, "requests": 3}
    out = io.StringIO()
    stages.print_stages({"http": got}, 24 * ROWS, 12 * ROWS, rates, out)
    text = out.getvalue()
    assert "memcpy" in text and "as 3 requests in flight" in text
    lines = [line for line in text.splitlines() if line.startswith("http ")]
    assert [line.split()[1] for line in lines] == [*stages.STAGES, "outside", "total"]
    assert lines[0].split()[2] == "-"  # receive: not timed

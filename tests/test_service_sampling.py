"""Importance sampling through the service (service/sampling.py, docs/protocol.md): POST /sample
and /evaluate?pdf=true answer what the local reference draws and decodes, bad rows are a 400
naming the first bad row and column and lose nothing else, and the Python client speaks both."""

from __future__ import annotations

import asyncio
import io
import json

import httpx
import numpy as np
import pytest

from mlvq.clients.client import AsyncClient, Client, EvaluateError
from mlvq.kernels.reference import ReferenceEvaluator
from mlvq.service.config import ServiceConfig
from mlvq.service.server import ServerThread
from mlvq.service.testing import available_backend, write_material_set
from mlvq.testing import random_coords, to_vectors

RAW = {"Content-Type": "application/octet-stream"}


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    path, mset = write_material_set(tmp_path_factory.mktemp("materials"), "set_a", seed=1)
    config = ServiceConfig(materials=[str(path)], port=0, grpc_port=-1,
                           backend=available_backend())
    with ServerThread(config) as server:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            yield server, http, ReferenceEvaluator(mset)


def sample_rows(n: int, layout: str = "angles", seed: int = 0) -> np.ndarray:
    """float32 rows (u, v, view, xi1, xi2) with views above the horizon."""
    x = random_coords(n, seed=seed)
    rng = np.random.default_rng(seed)
    xi = rng.uniform(0, 1, (n, 2))
    view = x[:, 4:6] if layout == "angles" else to_vectors(x)[:, 5:8]
    return np.concatenate([x[:, :2], view, xi], axis=1).astype(np.float32)


def post(http, route, rows, **params):
    return http.post(route, params={"material": "first", **params},
                     content=np.ascontiguousarray(rows, np.float32).tobytes(), headers=RAW)


def floats(response, width: int) -> np.ndarray:
    assert response.status_code == 200, response.text
    return np.frombuffer(response.content, np.float32).reshape(-1, width)


@pytest.mark.parametrize("layout", ["angles", "vectors"])
def test_sample_answers_the_reference_draw(served, layout):
    _, http, ref = served
    rows = sample_rows(3000, layout)
    d = 2 if layout == "angles" else 3
    got = floats(post(http, "/sample", rows, layout=layout), d + 4)
    want = ref.sample("first", rows.astype(np.float64), "standard", layout)
    np.testing.assert_array_equal(got[:, :d], want.direction.astype(np.float32))
    np.testing.assert_array_equal(got[:, -1], want.pdf.astype(np.float32))
    np.testing.assert_allclose(got[:, d:d + 3], want.value, rtol=2e-4, atol=1e-6)


def test_sample_json_and_npy_and_auto(served):
    _, http, ref = served
    rows = sample_rows(50, seed=3)
    r = http.post("/sample", json={"material": "first", "rows": rows.tolist(),
                                   "quality": "half"})
    assert r.status_code == 200, r.text
    body = r.json()
    want = ref.sample("first", rows.astype(np.float64), "half")
    np.testing.assert_allclose(body["direction"], want.direction, rtol=1e-6)
    np.testing.assert_allclose(body["pdf"], want.pdf, rtol=1e-6)
    np.testing.assert_allclose(body["rgb"], want.value, rtol=2e-4, atol=1e-6)
    buf = io.BytesIO()
    np.save(buf, rows)
    r = http.post("/sample", params={"material": "first", "quality": "auto"},
                  content=buf.getvalue(), headers={"Content-Type": "application/x-npy",
                                                   "Accept": "application/x-npy"})
    assert r.status_code == 200, r.text
    assert r.headers["x-quality"] in ("standard", "full", "fast", "half")
    assert np.load(io.BytesIO(r.content)).shape == (50, 6)


@pytest.mark.parametrize("layout, row, column, value, message", [
    ("angles", 3, 4, 1.0, "row 3, column 4 (xi1) is 1.0: xi must lie in [0, 1)"),
    ("angles", 5, 5, -0.25, "row 5, column 5 (xi2) is -0.25: xi must lie in [0, 1)"),
    ("angles", 2, 2, 2.0, "row 2, column 2 (theta_v) is 2.0: theta_v must lie in [0, pi/2]"),
    ("angles", 7, 3, np.nan, "row 7, column 3 (phi_v) is nan: sample rows must be finite"),
    ("vectors", 4, 4, -0.5, "row 4, column 4 (wv.z) is -0.5: the view wv must be a nonzero"),
])
def test_bad_rows_are_a_400_naming_the_first_bad_row_and_column(served, layout, row, column,
                                                                value, message):
    _, http, ref = served
    rows = sample_rows(10, layout)
    rows[row, column] = value
    rows[row + 1:, -1] = 7.0  # later bad rows are not the first
    r = post(http, "/sample", rows, layout=layout)
    assert r.status_code == 400 and r.json()["error"].startswith(message), r.text
    good = sample_rows(20, seed=5)  # the service goes on answering the others
    np.testing.assert_array_equal(floats(post(http, "/sample", good), 6)[:, -1],
                                  ref.sample("first", good.astype(np.float64)).pdf
                                  .astype(np.float32))


def test_bad_shapes_and_parameters(served):
    _, http, _ = served
    r = http.post("/sample", params={"material": "first"}, content=b"\0" * 20, headers=RAW)
    assert r.status_code == 400 and "multiple of 24" in r.json()["error"]
    r = http.post("/sample", json={"material": "first", "rows": [[0.1] * 5]})
    assert r.status_code == 400 and "rows row 0 has 5 values" in r.json()["error"]
    r = post(http, "/sample", sample_rows(2), quality="nearest")
    assert r.status_code == 400 and "unknown quality" in r.json()["error"]
    r = post(http, "/sample", sample_rows(2), material="nothing")
    assert r.status_code == 404 and "nothing" in r.json()["error"]
    r = http.post("/sample", params={"material": "first"}, content=b"", headers=RAW)
    assert r.status_code == 200 and r.content == b""
    r = post(http, "/evaluate", random_coords(3), pdf="maybe")
    assert r.status_code == 400 and "pdf 'maybe' must be true or false" in r.json()["error"]


@pytest.mark.parametrize("layout", ["angles", "vectors"])
def test_evaluate_with_pdf_is_the_value_and_the_pdf_in_one_answer(served, layout):
    _, http, ref = served
    x = random_coords(2000, seed=4, layout=layout, below_horizon=0.1).astype(np.float32)
    got = floats(post(http, "/evaluate", x, layout=layout, pdf="true"), 4)
    plain = floats(post(http, "/evaluate", x, layout=layout), 3)
    np.testing.assert_array_equal(got[:, :3], plain)
    np.testing.assert_array_equal(got[:, 3], ref.pdf("first", x.astype(np.float64), "standard",
                                                     layout).astype(np.float32))
    r = http.post("/evaluate", params={"pdf": "1"},
                  json={"material": "first", "coords": x[:5].tolist(), "layout": layout})
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["pdf"], got[:5, 3], rtol=1e-6)
    np.testing.assert_allclose(r.json()["rgb"], got[:5, :3], rtol=1e-6)
    bad = x.copy()
    bad[9, 1] = np.nan
    r = post(http, "/evaluate", bad, layout=layout, pdf="true")
    assert r.status_code == 400 and r.json()["error"].startswith("row 9, column 1"), r.text


def test_client_sample_and_evaluate_pdf_in_chunks(served):
    server, _, ref = served
    rows = sample_rows(1000, "vectors", seed=8)
    with Client(server.url, chunk_rows=300) as client:
        s = client.sample("first", rows, layout="vectors")
        want = ref.sample("first", rows.astype(np.float64), "standard", "vectors")
        np.testing.assert_array_equal(s.direction, want.direction.astype(np.float32))
        np.testing.assert_array_equal(s.pdf, want.pdf.astype(np.float32))
        coords = np.concatenate([rows[:, :2], s.direction, rows[:, 2:5]], 1)
        mask = np.arange(1000) % 3 > 0
        rgb, pdf = client.evaluate_pdf("first", coords, layout="vectors", mask=mask)
        np.testing.assert_allclose(pdf[mask], s.pdf[mask], rtol=1e-5)
        np.testing.assert_allclose(rgb[mask], s.value[mask], rtol=1e-5, atol=1e-7)
        assert not rgb[~mask].any() and not pdf[~mask].any()
        rows[600, 5] = 1.5
        with pytest.raises(EvaluateError, match="row 0, column 5 \\(xi1\\)"):
            client.sample("first", rows[600:], layout="vectors")
        with pytest.raises(ValueError, match="rows must have shape \\[N, 7\\]"):
            client.sample("first", rows[:, :6], layout="vectors")
    assert json.loads(json.dumps(s.pdf.tolist()))  # plain floats


def test_async_client_sample_and_evaluate_pdf(served):
    server, _, ref = served
    rows = sample_rows(700, seed=9)

    async def run():
        async with AsyncClient(server.url, chunk_rows=256) as client:
            s = await client.sample("first", rows)
            coords = np.concatenate([rows[:, :2], s.direction, rows[:, 2:4]], 1)
            return s, await client.evaluate_pdf("first", coords)
    s, (rgb, pdf) = asyncio.run(run())
    np.testing.assert_array_equal(s.pdf, ref.sample("first", rows.astype(np.float64)).pdf
                                  .astype(np.float32))
    np.testing.assert_allclose(pdf, s.pdf, rtol=1e-5)
    np.testing.assert_allclose(rgb, s.value, rtol=1e-5, atol=1e-7)

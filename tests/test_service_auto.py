"""quality=auto with an error budget through the service: each set's calibration in
GET /materials and the v2 metadata, the preset chosen named in the answer (X-Quality, the v2
output parameter) over REST, v2 HTTP and gRPC, and bad budgets refused."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
import tritonclient.grpc as tgrpc

from mlvq.service.config import ServiceConfig
from mlvq.service.server import ServerThread
from mlvq.service.testing import available_backend, write_material_set
from mlvq.testing import random_coords


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    path, _ = write_material_set(tmp_path_factory.mktemp("auto"))
    config = ServiceConfig(materials=[str(path)], port=0, grpc_port=0,
                           backend=available_backend())
    with ServerThread(config) as server, httpx.Client(base_url=server.url) as http:
        yield server, http


def _rgb(r: httpx.Response) -> np.ndarray:
    assert r.status_code == 200, r.text
    return np.frombuffer(r.content, np.float32).reshape(-1, 3)


def test_calibration_is_reported_once_ready(served):
    """Readiness waits for each set's calibration: the first request, `auto` or not, is not
    the one that pays for it (it took 7-10 s on a cold PoCL cache)."""
    _, http = served
    materials = http.get("/materials").json()["materials"]
    assert not any(m["resident"] for m in materials)  # uploaded again on first use
    cal = {m["name"]: m["calibration"] for m in materials}
    assert cal["first"] == cal["second"]  # one calibration per set
    presets = cal["first"]["presets"]
    assert set(presets) == {"standard", "full", "fast", "half"}
    assert min(p["cost"] for p in presets.values()) == 1.0
    assert presets["full"]["rel_rmse"] < presets["fast"]["rel_rmse"]
    assert cal["first"]["auto"] in presets
    meta = http.get("/v2/models/first").json()["parameters"]
    assert meta["calibration"]["presets"] == presets and "auto" in meta["qualities"]


def test_auto_honours_its_budget_and_says_what_it_used(served):
    _, http = served
    x = random_coords(500, seed=3)
    http.post("/evaluate?material=first", content=x[:1].tobytes())  # resident, calibrated
    presets = http.get("/materials").json()["materials"][0]["calibration"]["presets"]
    fastest = min(presets, key=lambda p: presets[p]["cost"])
    for budget, want in (("0", "full"), ("1e9", fastest)):
        r = http.post(f"/evaluate?material=first&quality=auto&max_error={budget}",
                      content=x.tobytes())
        assert r.headers["X-Quality"] == want, (budget, r.headers)
        direct = http.post(f"/evaluate?material=first&quality={want}", content=x.tobytes())
        assert direct.headers["X-Quality"] == want
        np.testing.assert_array_equal(_rgb(r), _rgb(direct))  # the same decode, bit for bit
    # the tightest budget one preset meets picks that preset or a faster one as accurate
    name = max(presets, key=lambda p: presets[p]["rel_rmse"])
    r = http.post(f"/evaluate?material=first&quality=auto&max_error="
                  f"{presets[name]['rel_rmse']!r}", content=x.tobytes())
    chosen = r.headers["X-Quality"]
    assert presets[chosen]["rel_rmse"] <= presets[name]["rel_rmse"]
    assert presets[chosen]["cost"] <= presets[name]["cost"] or chosen == name
    r = http.post("/evaluate", json={"material": "first", "coords": x[:2].tolist(),
                                     "quality": "auto", "max_error": 0})
    assert r.headers["X-Quality"] == "full" and len(r.json()["rgb"]) == 2


def test_auto_over_v2_http_and_grpc(served):
    server, http = served
    x = random_coords(40, seed=5)
    body = {"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": list(x.shape),
                        "data": x.reshape(-1).tolist()}],
            "parameters": {"quality": "auto", "max_error": 0}}
    out = http.post("/v2/models/first/infer", json=body).json()["outputs"][0]
    assert out["parameters"]["quality"] == "full"
    client = tgrpc.InferenceServerClient(server.grpc_target)
    try:
        inp = tgrpc.InferInput("COORDS", list(x.shape), "FP32")
        inp.set_data_from_numpy(x)
        # tritonclient 2.41 sends no float parameters: the budget goes as a string
        result = client.infer("first", [inp], parameters={"quality": "auto", "max_error": "1e9"})
        quality = result.get_output("RGB").parameters["quality"].string_param
        presets = http.get("/materials").json()["materials"][0]["calibration"]["presets"]
        assert quality == min(presets, key=lambda p: presets[p]["cost"])
        assert result.as_numpy("RGB").shape == (40, 3)
    finally:
        client.close()


@pytest.mark.parametrize("params, words", [
    ("quality=standard&max_error=0.1", ["max_error applies to quality 'auto' only"]),
    ("max_error=0.1", ["max_error applies to quality 'auto' only"]),
    ("quality=auto&max_error=-1", ["max_error", ">= 0"]),
    ("quality=auto&max_error=nan", ["max_error", "finite"]),
    ("quality=auto&max_error=lots", ["max_error 'lots' is not a number"]),
    ("quality=best", ["unknown quality 'best'", "auto"]),
])
def test_bad_budgets_are_refused(served, params, words):
    _, http = served
    r = http.post(f"/evaluate?material=first&{params}", content=random_coords(2).tobytes())
    assert r.status_code == 400
    for word in words:
        assert word in r.json()["error"], (word, r.json())

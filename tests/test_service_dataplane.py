"""The service's structure: one validation (wire.query), one set of rules for every transport
(the dataplane: token, readiness), the evaluator interface of both backends, the readiness
probe, and the OpenAPI description of POST /evaluate that /docs' "Try it out" uses."""

from __future__ import annotations

import asyncio
import threading

import grpc
import httpx
import numpy as np
import pytest

from mlvq.kernels import Evaluator, make_evaluator
from mlvq.kernels import parametrization as pm
from mlvq.service import wire
from mlvq.service.config import ServiceConfig
from mlvq.service.core import Core
from mlvq.service.errors import BadRequest, Unavailable
from mlvq.service.probe import probe_set
from mlvq.service.server import ServerThread
from mlvq.service.testing import Intercepted, Reference, available_backend, write_material_set
from mlvq.testing import random_coords, random_material_set


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    path, mset = write_material_set(tmp_path_factory.mktemp("dp"))
    config = ServiceConfig(materials=[str(path)], port=0, grpc_port=0, backend="numpy",
                           token="s3cret")
    with ServerThread(config) as server, httpx.Client(
            base_url=server.url, headers={"Authorization": "Bearer s3cret"}) as http:
        yield server, http, Reference(mset)


# -- the evaluator interface ----------------------------------------------------------------------

@pytest.mark.parametrize("backend", sorted({"numpy", available_backend()}))
def test_both_backends_implement_the_evaluator_interface(backend):
    mset = random_material_set(1)
    ev = make_evaluator(mset, backend)
    assert isinstance(ev, Evaluator)
    ev.prepare("half", pm.VECTORS)
    assert ev.resident_bytes >= mset.nbytes  # the float32 layout and the compact one
    assert ev.max_rows_per_dispatch(pm.ANGLES) >= ev.max_rows_per_dispatch(pm.VECTORS) > 0
    x = random_coords(10, layout=pm.VECTORS)
    assert ev.evaluate("first", x, "half", pm.VECTORS).shape == (10, 3)
    with_half = ev.resident_bytes
    ev.forget("half")
    assert ev.resident_bytes < with_half
    assert ev.evaluate("first", x, "half", pm.VECTORS).shape == (10, 3)  # derived again
    assert ev.resident_bytes == with_half
    ev.release()
    with pytest.raises(RuntimeError, match="released"):
        ev.evaluate("first", x, "half", pm.VECTORS)


# -- one validation -------------------------------------------------------------------------------

def test_query_checks_its_form_and_keeps_request_rows():
    x = random_coords(6)
    x[4, 3] = np.nan
    mask = np.array([1, 1, 0, 1, 0, 1], bool)
    q = wire.query(x, mask=mask)
    assert q.rows == 6 and q.coords.shape == (4, 6) and q.layout == pm.ANGLES
    with pytest.raises(BadRequest, match=r"shape \[6, 6\]; the vectors layout takes \[N, 8\]"):
        wire.query(x, layout="vectors")
    with pytest.raises(BadRequest, match="unknown quality"):
        wire.query(x, quality="ultra")
    with pytest.raises(BadRequest, match="mask has 2 entries"):
        wire.query(x, mask=np.ones(2, bool))
    with pytest.raises(BadRequest, match="row 3, column 2 .theta_i."):  # rows of the request
        wire.validate_coords(np.array([[0, 0, -1, 0, 0, 0]], np.float32), pm.ANGLES,
                             np.array([3]))


def test_invalid_rows_are_named_after_the_decode_and_spoil_no_other_request(tmp_path):
    """Row values are not scanned before the decode: the device answers an invalid row with
    NaN, and only then is the request's first bad row named. A masked-out NaN row is never
    looked at; requests merged into the same dispatch get their right answers."""
    path, mset = write_material_set(tmp_path)
    ref = Reference(mset)

    async def run() -> None:
        core = Core(ServiceConfig(materials=[str(path)], backend=available_backend()))
        core.start()
        try:
            while not core.ready:
                await asyncio.sleep(0.02)
            x = random_coords(6)
            x[4, 3] = np.nan
            mask = np.array([1, 1, 0, 1, 0, 1], bool)
            masked = await core.evaluate(wire.query(x, mask=mask, material="first"))
            ref.check(masked.rgb[mask], "first", x[mask])
            assert (masked.rgb[~mask] == 0).all()
            bad = x.copy()
            bad[3, 2] = -1.0
            v = random_coords(3, layout="vectors")
            v[1, 5] = np.inf
            good = [random_coords(50, seed=k) for k in range(4)]
            results = await asyncio.gather(
                core.evaluate(wire.query(bad, mask=mask, material="first")),
                core.evaluate(wire.query(v, layout="vectors", material="first")),
                *(core.evaluate(wire.query(g, material="first")) for g in good),
                return_exceptions=True)
            assert isinstance(results[0], BadRequest) and "row 3, column 2 (theta_i)" in \
                results[0].message
            assert isinstance(results[1], BadRequest) and "column 5 (wv.x)" in results[1].message
            for g, answer in zip(good, results[2:]):
                ref.check(answer.rgb, "first", g)
        finally:
            core.stop()
    asyncio.run(run())


# -- the dataplane's rules, on both transports ----------------------------------------------------

def test_one_token_rule_for_rest_and_grpc(served):
    server, http, _ = served
    assert httpx.get(server.url + "/v2/health/ready").status_code == 200  # probes stay open
    assert httpx.get(server.url + "/v2/models/first").status_code == 401
    from mlvq.service import open_inference_pb2 as pb
    with grpc.insecure_channel(server.grpc_target) as channel:
        ready = channel.unary_unary("/inference.GRPCInferenceService/ServerReady",
                                    request_serializer=pb.ServerReadyRequest.SerializeToString,
                                    response_deserializer=pb.ServerReadyResponse.FromString)
        assert ready(pb.ServerReadyRequest(), timeout=10).ready
        meta = channel.unary_unary("/inference.GRPCInferenceService/ModelMetadata",
                                   request_serializer=pb.ModelMetadataRequest.SerializeToString,
                                   response_deserializer=pb.ModelMetadataResponse.FromString)
        with pytest.raises(grpc.RpcError) as err:
            meta(pb.ModelMetadataRequest(name="first"), timeout=10)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert "bearer token" in err.value.details()
        got = meta(pb.ModelMetadataRequest(name="first"), timeout=10,
                   metadata=[("authorization", "Bearer s3cret")])
        assert got.inputs[0].name == "COORDS"
        with pytest.raises(grpc.RpcError) as err:
            meta(pb.ModelMetadataRequest(name="first", version="2"), timeout=10,
                 metadata=[("authorization", "Bearer s3cret")])
        assert err.value.code() == grpc.StatusCode.NOT_FOUND and "only version 1" in \
            err.value.details()
    assert http.get("/v2/models/first/versions/2").status_code == 404


# -- readiness ------------------------------------------------------------------------------------

def test_ready_means_the_probe_evaluated_correctly(tmp_path):
    """A device that answers wrongly is live but never ready; the probe is tiny."""
    assert probe_set().nbytes < 32 << 10
    path, _ = write_material_set(tmp_path)

    async def ready_after_start(wrong: bool) -> bool:
        core = Core(ServiceConfig(materials=[str(path)], backend="numpy"))
        make = core.worker.new_evaluator
        if wrong:
            core.worker.new_evaluator = lambda mset: Intercepted(
                make(mset), lambda inner, *args, **kw: inner.evaluate(*args, **kw) * 1.01)
        core.start()
        try:
            probed = threading.Event()
            core.worker.control(probed.set)  # controls run in order: after the probe
            assert await asyncio.get_running_loop().run_in_executor(None, probed.wait, 30)
            if not core.ready:
                with pytest.raises(Unavailable, match="not ready"):
                    await core.evaluate(wire.query(random_coords(2), material="first"))
            return core.ready and core.live
        finally:
            core.stop()
    assert asyncio.run(ready_after_start(wrong=False))
    assert not asyncio.run(ready_after_start(wrong=True))


def test_ready_waits_for_each_sets_calibration(tmp_path, monkeypatch):
    """Ready means a request is answered at its usual speed: not before every configured set
    is calibrated (its kernels built), so no first request waits for that. A calibration held
    up holds readiness; once it is done the server is ready, with the set's calibration known
    and the set not kept on the device (no --preload)."""
    from mlvq.service import worker

    path, _ = write_material_set(tmp_path)
    release = threading.Event()
    measure = worker.calibration

    def slow_calibration(ev):
        assert release.wait(30)
        return measure(ev)
    monkeypatch.setattr(worker, "calibration", slow_calibration)

    async def run() -> None:
        core = Core(ServiceConfig(materials=[str(path)], backend="numpy"))
        core.start()
        try:
            await asyncio.sleep(0.5)
            assert not core.ready
            lset = core.registry.sets()[0]
            assert lset.calibration is None
            release.set()
            for _ in range(600):
                if core.ready:
                    break
                await asyncio.sleep(0.05)
            assert core.ready and lset.calibration is not None and lset.evaluator is None
            answer = await core.evaluate(wire.query(random_coords(4), material="first",
                                                    quality="auto"))
            assert answer.quality in lset.calibration.presets
        finally:
            release.set()
            core.stop()
    asyncio.run(run())


# -- /docs ----------------------------------------------------------------------------------------

def test_openapi_describes_evaluate_so_try_it_out_works(served):
    _, http, ref = served
    spec = http.get("/openapi.json").json()
    op = spec["paths"]["/evaluate"]["post"]
    params = {p["name"]: p for p in op["parameters"]}
    assert set(params) >= {"material", "quality", "layout", "Mask-Length"}
    assert params["material"]["schema"]["enum"] == ["first", "second"]
    assert {"half", "auto"} <= set(params["quality"]["schema"]["enum"])
    assert params["max_error"]["schema"]["minimum"] == 0
    assert params["layout"]["schema"]["enum"] == list(pm.LAYOUT_COLUMNS)
    content = op["requestBody"]["content"]
    assert set(content) == {wire.OCTETS, wire.NPY, wire.JSON}
    assert content[wire.JSON]["schema"]["required"] == ["coords"]
    for status in ("200", "400", "401", "404", "413", "415", "503"):
        assert status in op["responses"], status
    assert op["responses"]["400"]["content"][wire.JSON]["schema"]["required"] == ["error"]
    # what "Try it out" sends: the example body with the offered material
    example = content[wire.JSON]["example"]
    r = http.post("/evaluate", params={"material": params["material"]["example"]},
                  json=example)
    assert r.status_code == 200, r.text
    ref.check(np.array(r.json()["rgb"], np.float32), example["material"],
              np.array(example["coords"], np.float32))


# -- residency ------------------------------------------------------------------------------------

@pytest.mark.parametrize("preload", [False, True])
def test_sets_upload_on_first_use_unless_preloaded(tmp_path, preload):
    (path_a, set_a), (path_b, _) = (write_material_set(tmp_path, "set_a", seed=1),
                                    write_material_set(tmp_path, "set_b", seed=2,
                                                       materials={"third": (5, 4)}))
    config = ServiceConfig(materials=[str(path_a), str(path_b)], port=0, grpc_port=-1,
                           backend=available_backend(), preload=preload)
    with ServerThread(config) as server, httpx.Client(base_url=server.url) as http:
        def resident() -> dict[str, bool]:
            return {m["name"]: m["resident"] for m in http.get("/materials").json()["materials"]}
        assert http.get("/v2/health/ready").status_code == 200  # the probe, not the sets
        assert resident() == dict.fromkeys(["first", "second", "third"], preload)
        assert "mlvq_resident_material_sets %.1f" % (2 if preload else 0) in \
            http.get("/metrics").text
        x = random_coords(20)
        r = http.post("/evaluate?material=second", content=x.tobytes())
        Reference(set_a).check(np.frombuffer(r.content, np.float32).reshape(-1, 3), "second", x)
        assert resident() == {"first": True, "second": True, "third": preload}
        sizes = {m["name"]: m["resident_bytes"] for m in http.get("/materials").json()["materials"]}
        assert sizes["first"] == sizes["second"] >= set_a.nbytes
        # calibration measured every preset, but the float16 copy of `half` stays only once a
        # request asks for it
        plain = make_evaluator(set_a, available_backend())
        assert sizes["first"] == plain.resident_bytes
        plain.release()
        assert http.post("/evaluate?material=second&quality=half",
                         content=x.tobytes()).status_code == 200
        grown = {m["name"]: m["resident_bytes"] for m in http.get("/materials").json()["materials"]}
        assert grown["second"] > sizes["second"]

"""The Open Inference Protocol (KServe v2) over HTTP (JSON and binary tensors) and gRPC, with
raw requests and with the stock tritonclient package; repository, statistics, errors."""

from __future__ import annotations

import base64
import json

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
from tritonclient.utils import InferenceServerException

from mlvq.service.config import ServiceConfig
from mlvq.service.server import ServerThread
from mlvq.service.testing import Reference, available_backend, write_material_set
from mlvq.testing import random_coords

pytestmark = pytest.mark.usefixtures("collect_garbage_here")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    folder = tmp_path_factory.mktemp("v2")
    repo = folder / "repo"
    repo.mkdir()
    path_a, set_a = write_material_set(folder, "set_a", seed=1)
    _, set_r = write_material_set(repo, "extra", seed=3, materials={"rmat": (6, 6)})
    config = ServiceConfig(materials=[str(path_a)], port=0, grpc_port=0,
                           backend=available_backend(), model_repository=str(repo),
                           max_body_bytes=1 << 20, allow_repository_writes=True)
    with ServerThread(config) as server, httpx.Client(base_url=server.url, timeout=30) as http:
        yield server, http, Reference(set_a, set_r)


def infer_json(http, model, coords, **extra):
    body = {"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": list(coords.shape),
                        "data": coords.reshape(-1).tolist()}], **extra}
    return http.post(f"/v2/models/{model}/infer", json=body)


def test_health_and_metadata(served):
    _, http, _ = served
    assert http.get("/v2/health/live").status_code == 200
    assert http.get("/v2/health/ready").json() == {"ready": True}
    meta = http.get("/v2").json()
    assert meta["name"] == "mlvq" and "binary_tensor_data" in meta["extensions"]
    model = http.get("/v2/models/first").json()
    # COORDS' width depends on the layout: both are advertised, with their columns
    assert model["inputs"][0] == {"name": "COORDS", "datatype": "FP32", "shape": [-1, -1]}
    layouts = model["parameters"]["layouts"]
    assert layouts["angles"]["shape"] == [-1, 6] and layouts["vectors"]["shape"] == [-1, 8]
    assert layouts["vectors"]["columns"][2:5] == ["wi.x", "wi.y", "wi.z"]
    assert "half" in model["parameters"]["qualities"]
    assert model["outputs"][0]["name"] == "RGB"
    assert http.get("/v2/models/first/ready").status_code == 200
    assert http.get("/v2/models/first/versions/1").status_code == 200
    r = http.get("/v2/models/nothing/ready")
    assert r.status_code == 404 and "unknown material 'nothing'" in r.json()["error"]
    assert http.get("/v2/models/first/versions/7").status_code == 404


def test_infer_json(served):
    _, http, ref = served
    x = random_coords(50, seed=1)
    r = infer_json(http, "second", x, id="req-9", parameters={"quality": "full"})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["id"] == "req-9" and out["model_name"] == "second"
    tensor = out["outputs"][0]
    assert tensor["name"] == "RGB" and tensor["shape"] == [50, 3] and tensor["datatype"] == "FP32"
    ref.check(np.array(tensor["data"], np.float32).reshape(50, 3), "second", x, quality="full")


def test_infer_binary_extension(served):
    _, http, ref = served
    x = random_coords(300, seed=2, layout="vectors")
    head = json.dumps({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [300, 8],
                                   "parameters": {"binary_data_size": x.nbytes}}],
                       "outputs": [{"name": "RGB", "parameters": {"binary_data": True}}]}).encode()
    r = http.post("/v2/models/first/infer", content=head + x.tobytes(),
                  headers={"Inference-Header-Content-Length": str(len(head)),
                           "Content-Type": "application/octet-stream"})
    assert r.status_code == 200, r.text
    hlen = int(r.headers["inference-header-content-length"])
    meta = json.loads(r.content[:hlen])
    assert meta["outputs"][0]["parameters"]["binary_data_size"] == 300 * 12
    got = np.frombuffer(r.content[hlen:], np.float32).reshape(300, 3)
    ref.check(got, "first", x, layout="vectors")


def test_infer_with_mask(served):
    _, http, ref = served
    x = random_coords(40, seed=4)
    mask = np.arange(40) % 3 == 0
    body = {"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [40, 6],
                        "data": x.reshape(-1).tolist()},
                       {"name": "MASK", "datatype": "BOOL", "shape": [40], "data": mask.tolist()}]}
    r = http.post("/v2/models/first/infer", json=body)
    got = np.array(r.json()["outputs"][0]["data"], np.float32).reshape(40, 3)
    assert np.all(got[~mask] == 0)
    ref.check(got[mask], "first", x[mask])


@pytest.mark.parametrize("body, status, words", [
    ({"inputs": [{"name": "COORDS", "datatype": "FP64", "shape": [1, 6], "data": [0] * 6}]}, 400,
     ["datatype 'FP64'", "FP32"]),
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [1, 5], "data": [0] * 5}]}, 400,
     ["shape [1, 5]"]),
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [2, 6], "data": [0] * 6}]}, 400,
     ["6 elements", "needs 12"]),
    ({"inputs": [{"name": "XYZ", "datatype": "FP32", "shape": [1, 6], "data": [0] * 6}]}, 400,
     ["unknown input 'XYZ'"]),
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [1, 6],
                  "data": [0, 0, 0.5, 0, -1, 0]}]}, 400, ["row 0, column 4", "theta_v"]),
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [1, 6], "data": [0] * 6}],
      "outputs": [{"name": "COLOUR"}]}, 400, ["unknown output 'COLOUR'"]),
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [1, 6],
                  "parameters": {"binary_data_size": 24}}]}, 400, ["runs past"]),
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [1, 6], "data": [0] * 6}],
      "parameters": {"quality": "best"}}, 400, ["unknown quality 'best'"]),
    ({"no_inputs": []}, 400, ["\"inputs\" list"]),
    # a shape whose element count wraps around int64 (np.prod gave 0: a reshape crash, 500)
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [2 ** 62, 8], "data": []}]}, 400,
     ["data has 0 elements", str(2 ** 65)]),
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [1, 6],
                  "data": [10 ** 400, 0, 0, 0, 0, 0]}]}, 400, ["row 0, column 0", "finite"]),
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [1, 6],
                  "data": ["0.5", 0, 0, 0, 0, 0]}]}, 400, ["only numbers"]),
    ({"inputs": [{"name": "COORDS", "datatype": "FP32", "shape": [1, 6], "data": [0] * 6},
                 {"name": "MASK", "datatype": "BOOL", "shape": [1], "data": ["false"]}]}, 400,
     ["MASK", "booleans"]),
])
def test_v2_errors(served, body, status, words):
    _, http, ref = served
    r = http.post("/v2/models/first/infer", json=body)
    assert r.status_code == status, r.text
    for word in words:
        assert word in r.json()["error"], (word, r.json())
    x = random_coords(9, seed=11)
    ok = infer_json(http, "first", x)
    ref.check(np.array(ok.json()["outputs"][0]["data"], np.float32).reshape(9, 3), "first", x)


def test_v2_unknown_model_and_bad_json(served):
    _, http, _ = served
    r = infer_json(http, "ghost", random_coords(2))
    assert r.status_code == 404 and "ghost" in r.json()["error"]
    r = http.post("/v2/models/first/infer", content=b"{nope")
    assert r.status_code == 400 and "not valid JSON" in r.json()["error"]
    r = http.post("/v2/models/first/infer", content=b"{}",
                  headers={"Inference-Header-Content-Length": "99"})
    assert r.status_code == 400 and "outside the body" in r.json()["error"]


def test_statistics(served):
    _, http, _ = served
    infer_json(http, "first", random_coords(10))
    stats = http.get("/v2/models/first/stats").json()["model_stats"][0]
    assert stats["name"] == "first" and stats["inference_count"] >= 10
    assert stats["inference_stats"]["success"]["count"] >= 1
    assert len(http.get("/v2/models/stats").json()["model_stats"]) >= 2


def test_repository_load_unload(served):
    _, http, ref = served
    index = {m["name"]: m["state"] for m in http.post("/v2/repository/index").json()}
    assert index["first"] == "READY" and index["extra"] == "UNAVAILABLE"
    r = http.post("/v2/repository/models/missing/load")
    assert r.status_code == 404 and "no material set 'missing'" in r.json()["error"]
    assert http.post("/v2/repository/models/extra/load").status_code == 200
    x = random_coords(20, seed=5)
    ref.check(np.array(infer_json(http, "rmat", x).json()["outputs"][0]["data"],
                       np.float32).reshape(20, 3), "rmat", x)
    assert http.post("/v2/repository/models/extra/unload").status_code == 200
    assert infer_json(http, "rmat", x).status_code == 404
    assert http.post("/v2/repository/models/extra/unload").status_code == 404


@pytest.mark.parametrize("path, body, words", [
    ("/v2/repository/index", [1], ["must be a JSON object"]),
    ("/v2/repository/models/x/load", [1], ["must be a JSON object"]),
    ("/v2/repository/models/x/load", {"parameters": {"file:x.mlvq": 5}}, ["base64 string", "int"]),
    ("/v2/repository/models/x/load", {"parameters": {"file:x.mlvq": {}}}, ["base64 string"]),
])
def test_repository_bodies_are_checked(served, path, body, words):
    _, http, _ = served
    r = http.post(path, json=body)
    assert r.status_code == 400, r.text
    for word in words:
        assert word in r.json()["error"], (word, r.json())


def test_grpc_shape_past_int64(served):
    server, _, _ = served
    from mlvq.service import open_inference_pb2 as pb
    request = pb.ModelInferRequest(model_name="first", inputs=[pb.ModelInferRequest.InferInputTensor(
        name="COORDS", datatype="FP32", shape=[2 ** 62, 8])], raw_input_contents=[b""])
    with grpc.insecure_channel(server.grpc_target) as channel:
        call = channel.unary_unary("/inference.GRPCInferenceService/ModelInfer",
                                   request_serializer=pb.ModelInferRequest.SerializeToString,
                                   response_deserializer=pb.ModelInferResponse.FromString)
        with pytest.raises(grpc.RpcError) as err:
            call(request, timeout=10)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, err.value.details()
        assert "binary data is 0 bytes" in err.value.details()
        request.raw_input_contents[0] = b"\0" * 20  # not 24: the size disagrees with the shape
        request.inputs[0].shape[:] = [1, 6]
        with pytest.raises(grpc.RpcError) as err:
            call(request, timeout=10)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "20 bytes" in err.value.details() and "needs 24" in err.value.details()


def test_repository_upload_is_validated(served, tmp_path):
    _, http, ref = served
    path, mset = write_material_set(tmp_path, "up", seed=8, materials={"upmat": (3, 3)})
    data = path.read_bytes()
    bad = http.post("/v2/repository/models/broken/load",
                    json={"parameters": {"file:broken.mlvq": base64.b64encode(data[:200]).decode()}})
    assert bad.status_code == 400 and "broken" in bad.json()["error"]
    r = http.post("/v2/repository/models/up/load",
                  json={"parameters": {"file:up.mlvq": base64.b64encode(data).decode()}})
    assert r.status_code == 200, r.text
    x = random_coords(7, seed=6)
    got = np.array(infer_json(http, "upmat", x).json()["outputs"][0]["data"], np.float32)
    Reference(mset).check(got.reshape(7, 3), "upmat", x)
    clash = http.post("/v2/repository/models/up2/load",
                      json={"parameters": {"file:x.mlvq": base64.b64encode(data).decode()}})
    assert clash.status_code == 400 and "already served" in clash.json()["error"]
    http.post("/v2/repository/models/up/unload")


# -- stock clients --------------------------------------------------------------------------------

def test_tritonclient_http(served):
    server, _, ref = served
    client = thttp.InferenceServerClient(server.url.removeprefix("http://"))
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready("first")
    assert client.get_model_metadata("first")["inputs"][0]["name"] == "COORDS"
    for binary in (True, False):
        x = random_coords(1000, seed=7)
        inp = thttp.InferInput("COORDS", list(x.shape), "FP32")
        inp.set_data_from_numpy(x, binary_data=binary)
        out = thttp.InferRequestedOutput("RGB", binary_data=binary)
        result = client.infer("second", [inp], outputs=[out])
        ref.check(result.as_numpy("RGB"), "second", x)
    inp = thttp.InferInput("COORDS", [1, 6], "FP32")
    inp.set_data_from_numpy(np.full((1, 6), np.nan, np.float32))
    with pytest.raises(InferenceServerException, match="row 0, column 0"):
        client.infer("second", [inp])
    assert client.get_inference_statistics("second")["model_stats"][0]["inference_count"] >= 2000
    client.close()


def test_tritonclient_grpc(served):
    server, _, ref = served
    client = tgrpc.InferenceServerClient(server.grpc_target)
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready("first")
    meta = client.get_model_metadata("first")
    assert meta.inputs[0].name == "COORDS" and meta.inputs[0].datatype == "FP32"
    assert "binary_tensor_data" in client.get_server_metadata().extensions
    x = random_coords(2000, seed=8)
    inp = tgrpc.InferInput("COORDS", list(x.shape), "FP32")
    inp.set_data_from_numpy(x)
    result = client.infer("first", [inp], outputs=[tgrpc.InferRequestedOutput("RGB")],
                          parameters={"quality": "full"})
    ref.check(result.as_numpy("RGB"), "first", x, quality="full")
    with pytest.raises(InferenceServerException, match="unknown material 'ghost'"):
        client.infer("ghost", [inp])
    bad = tgrpc.InferInput("COORDS", [1, 6], "FP32")
    bad.set_data_from_numpy(np.array([[0, 0, -1, 0, 0, 0]], np.float32))
    with pytest.raises(InferenceServerException, match="theta_i"):
        client.infer("first", [bad])
    wrong = tgrpc.InferInput("COORDS", [1, 6], "INT32")
    wrong.set_data_from_numpy(np.zeros((1, 6), np.int32))
    with pytest.raises(InferenceServerException, match="datatype 'INT32'"):
        client.infer("first", [wrong])
    stats = client.get_inference_statistics("first")
    assert stats.model_stats[0].inference_count >= 2000
    index = client.get_model_repository_index()
    assert {m.name for m in index.models} >= {"first", "second"}
    result = client.infer("first", [inp])  # still serving after the errors
    ref.check(result.as_numpy("RGB"), "first", x)
    client.close()


def test_grpc_status_codes_and_size_limit(served):
    server, _, _ = served
    client = tgrpc.InferenceServerClient(server.grpc_target)
    big = tgrpc.InferInput("COORDS", [50_000, 6], "FP32")  # 1.2 MB > the 1 MiB limit
    big.set_data_from_numpy(random_coords(50_000))
    with pytest.raises(InferenceServerException) as info:
        client.infer("first", [big])
    assert "RESOURCE_EXHAUSTED" in str(info.value.status())
    with pytest.raises(InferenceServerException) as info:
        client.get_model_metadata("ghost")
    assert "NOT_FOUND" in str(info.value.status())
    client.close()
    with grpc.insecure_channel(server.grpc_target) as channel:
        call = channel.unary_unary("/inference.GRPCInferenceService/ModelStreamInfer")
        with pytest.raises(grpc.RpcError) as err:
            call(b"")
        assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED


@pytest.mark.parametrize("rows", [0, 1, 5, 40_000])
@pytest.mark.parametrize("region", [None, "out"])
def test_the_serialized_grpc_answer_is_the_message(rows, region):
    """ModelInfer answers bytes serialized with the RGB appended in one copy: they parse to
    the message grpc_answer builds, field for field."""
    from mlvq.service import open_inference_pb2 as pb
    from mlvq.service import wire
    rgb = np.random.default_rng(rows).random((rows, 3), np.float32)
    q = wire.Query("first", np.zeros((rows, 6), np.float32), rows, id="req-7",
                   output_region=wire.Shared(region, rgb.nbytes, 12) if region else None)
    answer = wire.Answer("first", rgb, "fast")
    got = pb.ModelInferResponse.FromString(wire.grpc_answer_bytes(q, answer))
    assert got == wire.grpc_answer(q, answer)
    if region is None:
        assert np.frombuffer(got.raw_output_contents[0], np.float32).tobytes() == rgb.tobytes()


def _infer_request(raws: int, region: bool = False):
    from mlvq.service import open_inference_pb2 as pb
    req = pb.ModelInferRequest(model_name="first", model_version="1", id="x" * 200)
    req.parameters["quality"].string_param = "fast"
    for k in range(raws):
        t = req.inputs.add(name=f"IN{k}", datatype="FP32", shape=[k + 1, 6])
        t.parameters["note"].int64_param = k
        req.raw_input_contents.append(np.full((k + 1, 6), k, np.float32).tobytes() * (k + 1))
    if region:
        t = req.inputs.add(name="MASK", datatype="BOOL", shape=[3])
        t.parameters["shared_memory_region"].string_param = "r"
    req.outputs.add(name="RGB")
    return req


@pytest.mark.parametrize("raws", [0, 1, 3])
def test_a_received_infer_request_keeps_its_tensors_in_place(raws):
    """split_infer_request parses what protobuf parses, the raw tensors as views of the
    received bytes (not copies)."""
    from mlvq.service import open_inference_pb2 as pb
    from mlvq.service import wire
    req = _infer_request(raws, region=raws == 1)
    data = req.SerializeToString()
    split = wire.split_infer_request(data)
    whole = pb.ModelInferRequest.FromString(data)
    assert [bytes(r) for r in split.raw_inputs] == list(whole.raw_input_contents)
    del whole.raw_input_contents[:]
    assert split.message == whole and split.nbytes == len(data)
    assert all(r.obj is data for r in split.raw_inputs)


def test_an_infer_request_of_many_fields_is_parsed_by_protobuf_whole():
    """Thousands of parameters would make the walk slow (it runs in Python): past a bound
    protobuf parses the message, the same request."""
    from mlvq.service import open_inference_pb2 as pb
    from mlvq.service import wire
    req = _infer_request(2)
    for k in range(5000):
        req.parameters[f"p{k}"].int64_param = k
    data = req.SerializeToString()
    split = wire.split_infer_request(data)
    assert split.raw_inputs is None and len(split.message.raw_input_contents) == 2
    assert split.message == pb.ModelInferRequest.FromString(data)
    assert len(split.message.parameters) == 5001


@pytest.mark.parametrize("cut", [1, 5, -1, -7])
def test_a_cut_infer_request_is_refused(cut):
    from mlvq.service import wire
    data = _infer_request(2).SerializeToString()
    with pytest.raises(Exception):
        wire.split_infer_request(data[:cut] if cut > 0 else data[:len(data) + cut])

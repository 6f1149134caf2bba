"""Triton's system shared-memory extension with the stock tritonclient: inputs and outputs by
region over v2 HTTP and gRPC, status and unregister, and the error cases (unregistered region,
range past the region, wrong byte size, a region that vanished, a remote client)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
import tritonclient.utils.shared_memory as shm
from tritonclient.utils import InferenceServerException

from mlvq.service.config import ServiceConfig
from mlvq.service.dataplane import DataPlane
from mlvq.service.core import Core
from mlvq.service.errors import Forbidden
from mlvq.service.server import ServerThread
from mlvq.service.testing import Reference, available_backend, write_material_set
from mlvq.testing import random_coords

pytestmark = pytest.mark.usefixtures("collect_garbage_here")

N = 1000
OUT_BYTES = N * 12 + 48  # the output region, with room for an offset


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    path, mset = write_material_set(tmp_path_factory.mktemp("shm"))
    config = ServiceConfig(materials=[str(path)], port=0, grpc_port=0,
                           backend=available_backend())
    with ServerThread(config) as server:
        yield server, Reference(mset)


@pytest.fixture
def regions():
    """An input region holding N angles rows and an output region for their RGB."""
    tag = f"mlvq_test_{os.getpid()}_{id(object())}"
    x = random_coords(N, seed=4)
    handles = {"in": shm.create_shared_memory_region("in", f"/{tag}_in", x.nbytes + 64),
               "out": shm.create_shared_memory_region("out", f"/{tag}_out", OUT_BYTES)}
    shm.set_shared_memory_region(handles["in"], [x], offset=64)
    yield x, tag, handles
    for h in handles.values():
        try:
            shm.destroy_shared_memory_region(h)
        except shm.SharedMemoryException:
            pass  # a test destroyed it already


def _http(server):
    return thttp.InferenceServerClient(server.url.removeprefix("http://"))


def _request(module, x, in_region="in", in_size=None, in_offset=64, out_size=N * 12,
             out_offset=0):
    """infer()'s inputs and outputs keywords for N rows and RGB by region."""
    inp = module.InferInput("COORDS", list(x.shape), "FP32")
    inp.set_shared_memory(in_region, x.nbytes if in_size is None else in_size, in_offset)
    out = module.InferRequestedOutput("RGB")
    out.set_shared_memory("out", out_size, out_offset)
    return {"inputs": [inp], "outputs": [out]}


@pytest.mark.parametrize("protocol", ["http", "grpc"])
def test_round_trip_through_shared_memory(served, regions, protocol):
    server, ref = served
    x, tag, handles = regions
    module = thttp if protocol == "http" else tgrpc
    client = _http(server) if protocol == "http" else tgrpc.InferenceServerClient(
        server.grpc_target)
    try:
        client.register_system_shared_memory("in", f"/{tag}_in", x.nbytes, 64)
        client.register_system_shared_memory("out", f"/{tag}_out", OUT_BYTES)
        status = client.get_system_shared_memory_status()
        names = [r["name"] for r in status] if protocol == "http" else list(status.regions)
        assert sorted(names) == ["in", "out"]
        request = _request(module, x, in_offset=0, out_offset=48)  # offsets within the region
        result = client.infer("first", **request, parameters={"quality": "full"})
        out = result.get_output("RGB")  # no data: it went to the region
        if protocol == "http":
            params = out["parameters"]
            assert "data" not in out
        else:
            params = {k: v.string_param or v.int64_param for k, v in out.parameters.items()}
            assert not result.get_response().raw_output_contents
        assert params == {"shared_memory_region": "out", "shared_memory_byte_size": N * 12,
                          "shared_memory_offset": 48, "quality": "full"}
        got = shm.get_contents_as_numpy(handles["out"], np.float32, [N, 3], offset=48)
        ref.check(got, "first", x, quality="full")
        client.unregister_system_shared_memory("in")
        client.unregister_system_shared_memory("in")  # unknown names are no error
        with pytest.raises(InferenceServerException, match="not registered"):
            client.infer("first", **request)
    finally:
        client.unregister_system_shared_memory()
        client.close()
    status = _http(server)
    assert status.get_system_shared_memory_status() == []
    status.close()


def test_grpc_mixes_region_and_raw_inputs(served, regions):
    """COORDS from a region, MASK as raw_input_contents: raw entries belong to the inputs
    not in shared memory, in order."""
    server, ref = served
    x, tag, handles = regions
    client = tgrpc.InferenceServerClient(server.grpc_target)
    try:
        client.register_system_shared_memory("in", f"/{tag}_in", x.nbytes, 64)
        client.register_system_shared_memory("out", f"/{tag}_out", N * 12)
        request = _request(tgrpc, x, in_offset=0)
        mask = np.arange(N) % 3 != 0
        m = tgrpc.InferInput("MASK", [N], "BOOL")
        m.set_data_from_numpy(mask)
        client.infer("first", inputs=[request["inputs"][0], m], outputs=request["outputs"])
        got = shm.get_contents_as_numpy(handles["out"], np.float32, [N, 3])
        ref.check(got[mask], "first", x[mask])
        assert not got[~mask].any()
    finally:
        client.unregister_system_shared_memory()
        client.close()


def test_error_cases_name_what_is_wrong(served, regions):
    server, ref = served
    x, tag, handles = regions
    client = _http(server)
    try:
        with pytest.raises(InferenceServerException, match="are not inside"):
            client.register_system_shared_memory("in", f"/{tag}_in", x.nbytes + 65, 0)
        with pytest.raises(InferenceServerException, match="cannot open"):
            client.register_system_shared_memory("in", f"/{tag}_nothing", 10)
        with pytest.raises(InferenceServerException, match="not a POSIX shared-memory name"):
            client.register_system_shared_memory("in", "/../etc/passwd", 10)
        client.register_system_shared_memory("in", f"/{tag}_in", x.nbytes + 64)
        with pytest.raises(InferenceServerException, match="already registered"):
            client.register_system_shared_memory("in", f"/{tag}_in", 10)
        client.register_system_shared_memory("out", f"/{tag}_out", OUT_BYTES)
        cases = [
            (dict(in_region="ghost"), "region 'ghost' is not registered"),
            (dict(in_offset=128), r"bytes \[128, 24128\) run past"),  # past the region
            (dict(in_size=x.nbytes - 4), "needs 24000"),                 # wrong byte size
            (dict(out_size=N * 12 - 12), "cannot hold"),
            (dict(out_offset=60), r"output RGB: bytes \[60, 12060\) run past"),
        ]
        for kwargs, words in cases:
            with pytest.raises(InferenceServerException, match=words):
                client.infer("first", **_request(thttp, x, **kwargs))
        client.infer("first", **_request(thttp, x))  # the regions still serve
        ref.check(shm.get_contents_as_numpy(handles["out"], np.float32, [N, 3]), "first", x)
        os.truncate(f"/dev/shm/{tag}_out", 12)  # shrunk: reading on would be a SIGBUS
        with pytest.raises(InferenceServerException, match="shrank to 12 bytes"):
            client.infer("first", **_request(thttp, x))
        shm.destroy_shared_memory_region(handles.pop("in"))  # unlinked behind the server's back
        with pytest.raises(InferenceServerException, match="no longer exists"):
            client.infer("first", **_request(thttp, x))
        status = client.get_system_shared_memory_status("out")
        assert status == [{"name": "out", "key": f"/{tag}_out", "offset": 0,
                           "byte_size": OUT_BYTES}]
        with pytest.raises(InferenceServerException, match="no shared memory region 'x'"):
            client.get_system_shared_memory_status("x")
    finally:
        client.unregister_system_shared_memory()
        client.close()


def test_only_local_clients_may_register(tmp_path):
    dataplane = DataPlane(Core(ServiceConfig(backend="numpy")))
    with pytest.raises(Forbidden, match="loopback"):
        dataplane.register_shared_memory("r", "/anything", 0, 8, local=False)


def test_an_answer_in_shared_memory_is_not_copied_into_the_message():
    """The gRPC answer of a frame decoded into its output region carries no RGB bytes, and
    encoding it made none (it copied the whole answer into bytes, then dropped them)."""
    import tracemalloc

    from mlvq.service import wire
    rgb = np.zeros((682_280, 3), np.float32)
    q = wire.Query("first", np.zeros((682_280, 6), np.float32), 682_280,
                   output_region=wire.Shared("out", rgb.nbytes, 0))
    tracemalloc.start()
    try:
        response = wire.grpc_answer(q, wire.Answer("first", rgb, "standard"))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert not response.raw_output_contents
    assert response.outputs[0].parameters["shared_memory_byte_size"].int64_param == rgb.nbytes
    assert peak < rgb.nbytes // 8, f"encoding allocated {peak} bytes"

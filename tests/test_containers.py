"""The container images, built and run (pytest -m container). scripts/containers.sh prepares an
engine (a Docker engine, or podman, which it installs with apt where none runs) and builds
mlvq:pocl, mlvq:nvidia and mlvq:nginx; every container runs read-only on loopback ports.

Checked here: the contract vectors over REST, v2 HTTP and gRPC; a bad material file refused while
the others are served; the PoCL cache reused on a restart; the NVIDIA image's one-line failure
without a driver; three replicas behind nginx under load with one killed and restarted; the
Kubernetes Deployment played with `podman kube play`. Where no engine can run, all skip with the
reason."""

from __future__ import annotations

import base64
import json
import logging
import os
import re
import statistics
import subprocess
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import httpx
import numpy as np
import pytest
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
from tritonclient.utils import InferenceServerException
import yaml

from conftest import assert_matches_reference
from mlvq.clients import Client
from mlvq.service.testing import ATOL, RTOL, Reference, free_port, write_material_set
from mlvq.testing import random_coords

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "containers.sh"
VECTORS = ROOT / "tests" / "contract_vectors"
CASES = json.loads((VECTORS / "index.json").read_text())
COORDS = np.load(VECTORS / "coords.npy")
UNSUPPORTED = 3  # containers.sh: this host cannot run containers
READY_S = 240    # a cold start compiles the kernels with PoCL, on CPUs other tests share

pytestmark = [pytest.mark.container, pytest.mark.slow,
              pytest.mark.usefixtures("collect_garbage_here")]


def sh(*args: object, timeout: float = 120, check: bool = True,
       env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(a) for a in args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout, env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, args))} exited {proc.returncode}:\n"
                             f"{(proc.stderr or proc.stdout).strip()[-3000:]}")
    return proc


@pytest.fixture(scope="module")
def engine() -> str:
    """docker or podman, prepared (installed where apt allows) and with the images built."""
    t0 = time.monotonic()
    proc = sh("bash", SCRIPT, "prepare", timeout=1200, check=False)
    if proc.returncode == UNSUPPORTED:
        pytest.skip(proc.stderr.strip().splitlines()[-1])
    assert proc.returncode == 0, proc.stderr
    t1 = time.monotonic()
    sh("bash", SCRIPT, "build", timeout=1800)
    print(f"\nengine prepared in {t1 - t0:.0f} s, images built in {time.monotonic() - t1:.0f} s")
    return sh("bash", SCRIPT, "engine").stdout.strip()


def shareable(folder: Path) -> Path:
    """The container's user (uid 10001) reads the folder: pytest makes tmp folders private."""
    folder.chmod(0o755)
    for f in folder.iterdir():
        f.chmod(0o644)
    return folder


@dataclass
class Container:
    engine: str
    name: str
    http_port: int
    grpc_port: int
    started: float = field(default_factory=time.monotonic)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def logs(self) -> str:
        proc = sh(self.engine, "logs", self.name, check=False)
        return proc.stdout + proc.stderr

    def running(self) -> bool:
        proc = sh(self.engine, "inspect", "--format", "{{.State.Running}}", self.name, check=False)
        return proc.stdout.strip() == "true"

    def wait_ready(self, headers: dict[str, str] | None = None) -> float:
        """Seconds from `run` to a 200 from /v2/health/ready on the published port."""
        deadline = self.started + READY_S
        while True:
            try:
                if httpx.get(self.url + "/v2/health/ready", timeout=2).status_code == 200:
                    return time.monotonic() - self.started
            except httpx.TransportError:
                pass
            if not self.running():
                pytest.fail(f"{self.name} exited before it was ready:\n{self.logs()[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"{self.name} not ready after {READY_S} s:\n{self.logs()[-3000:]}")
            time.sleep(0.25)


def healthcheck(engine: str, name: str) -> subprocess.CompletedProcess:
    """The image's own HEALTHCHECK command, run inside the container."""
    test = json.loads(sh(engine, "inspect", "--format", "{{json .Config.Healthcheck.Test}}",
                         name).stdout)
    assert test and test[0] == "CMD", f"the image has no exec-form HEALTHCHECK: {test}"
    return sh(engine, "exec", name, *test[1:], check=False, timeout=30)


@pytest.fixture
def run_container(engine: str) -> Iterator[Callable[..., Container]]:
    """Start mlvq images read-only with a tmpfs /tmp on loopback ports; removed at the end."""
    names: list[str] = []

    def start(image: str = "mlvq:pocl", *args: str, volumes: tuple[str, ...] = (),
              env: dict[str, str] | None = None) -> Container:
        c = Container(engine, f"mlvq-test-{uuid.uuid4().hex[:8]}", free_port(), free_port())
        cmd = [engine, "run", "-d", "--name", c.name, "--read-only", "--tmpfs", "/tmp",
               "-p", f"127.0.0.1:{c.http_port}:8000", "-p", f"127.0.0.1:{c.grpc_port}:8001"]
        for v in volumes:
            cmd += ["-v", v]
        for k, v in (env or {}).items():
            cmd += ["-e", f"{k}={v}"]
        names.append(c.name)
        c.started = time.monotonic()
        sh(*cmd, image, *args, timeout=60)
        return c

    yield start
    for name in names:
        sh(engine, "rm", "-f", "-v", name, check=False, timeout=60)


@pytest.fixture
def volume(engine: str) -> Iterator[str]:
    name = f"mlvq-test-cache-{uuid.uuid4().hex[:8]}"
    sh(engine, "volume", "create", name)
    yield name
    sh(engine, "volume", "rm", "-f", name, check=False)


def rest_evaluate(url: str, material: str, coords: np.ndarray, quality: str | None = None,
                  headers: dict[str, str] | None = None, client: httpx.Client | None = None,
                  ) -> np.ndarray:
    params = {"material": material, **({"quality": quality} if quality else {})}
    r = (client or httpx).post(url + "/evaluate", params=params, content=coords.tobytes(),
                               headers={"content-type": "application/octet-stream",
                                        **(headers or {})}, timeout=120)
    assert r.status_code == 200, f"/evaluate {material}: {r.status_code} {r.text[:300]}"
    return np.frombuffer(r.content, np.float32).reshape(-1, 3)


def test_contract_vectors_over_rest_v2_http_and_grpc(run_container, engine):
    """Each contract file is loaded from the mounted folder through the repository API, checked
    over all three protocols, and unloaded (the files share material names; unloading takes the
    token)."""
    token = uuid.uuid4().hex
    auth = {"authorization": f"Bearer {token}"}
    c = run_container(volumes=(f"{VECTORS}:/materials:ro",), env={"MLVQ_TOKEN": token})
    print(f"\ncold start to ready: {c.wait_ready():.1f} s")
    assert healthcheck(engine, c.name).returncode == 0
    assert httpx.get(c.url + "/materials").status_code == 401
    http = thttp.InferenceServerClient(f"127.0.0.1:{c.http_port}")
    grpc = tgrpc.InferenceServerClient(f"127.0.0.1:{c.grpc_port}")
    files = sorted({case["file"] for case in CASES})
    for k, file in enumerate(files):
        loader = (http, grpc)[k % 2]  # the repository API over both protocols
        loader.load_model(Path(file).stem, headers=auth)
        for case in (case for case in CASES if case["file"] == file):
            want = np.load(VECTORS / case["expected"])
            what = f"{file}:{case['material']}:{case['quality']}"
            got = rest_evaluate(c.url, case["material"], COORDS, case["quality"], headers=auth)
            assert_matches_reference(got, want, "REST " + what)
            inp = thttp.InferInput("COORDS", list(COORDS.shape), "FP32")
            inp.set_data_from_numpy(COORDS, binary_data=True)
            res = http.infer(case["material"], [inp], parameters={"quality": case["quality"]},
                             outputs=[thttp.InferRequestedOutput("RGB", binary_data=True)],
                             headers=dict(auth))  # tritonclient adds its own headers to it
            assert_matches_reference(res.as_numpy("RGB"), want, "v2 HTTP " + what)
            ginp = tgrpc.InferInput("COORDS", list(COORDS.shape), "FP32")
            ginp.set_data_from_numpy(COORDS)
            res = grpc.infer(case["material"], [ginp], parameters={"quality": case["quality"]},
                             outputs=[tgrpc.InferRequestedOutput("RGB")], headers=auth)
            assert_matches_reference(res.as_numpy("RGB"), want, "gRPC " + what)
        loader.unload_model(Path(file).stem, headers=auth)
    grpc.close()
    http.close()


def test_bad_material_file_refused_while_the_others_are_served(run_container, tmp_path):
    folder = tmp_path / "materials"
    folder.mkdir()
    path, mset = write_material_set(folder, "good")
    (folder / "broken.mlvq").write_bytes(path.read_bytes()[:200])  # cut short
    c = run_container(volumes=(f"{shareable(folder)}:/materials:ro",),
                      env={"MLVQ_MATERIALS": "/materials"})  # the folder: each file in it
    c.wait_ready()
    served = {m["name"] for m in httpx.get(c.url + "/materials").json()["materials"]}
    assert served == set(mset.materials)
    assert "broken.mlvq" in c.logs(), "the log does not say which file was refused"
    x = random_coords(700, seed=3)
    ref = Reference(mset)
    for material in mset.materials:
        ref.check(rest_evaluate(c.url, material, x), material, x)
    r = httpx.post(c.url + "/v2/repository/models/broken/load", timeout=30)
    assert r.status_code == 400 and "broken.mlvq" in r.text, (r.status_code, r.text)
    ref.check(rest_evaluate(c.url, "first", x), "first", x)  # still serving


def cache_files(engine: str, name: str) -> set[str]:
    """Compiled kernels in the cache (PoCL's, pyopencl's), without PoCL's scratch files."""
    out = sh(engine, "exec", name, "find", "/cache", "-type", "f").stdout
    return {f for f in out.split() if not Path(f).name.startswith("tempfile")}


def test_pocl_cache_is_reused_on_a_restart(run_container, engine, volume):
    first = run_container(volumes=(f"{volume}:/cache",))
    cold = first.wait_ready()
    compiled = cache_files(engine, first.name)
    assert any(f.startswith("/cache/pocl/") for f in compiled), compiled
    sh(engine, "rm", "-f", first.name)
    second = run_container(volumes=(f"{volume}:/cache",))
    warm = second.wait_ready()
    print(f"\nstart to ready: cold {cold:.1f} s, warm (PoCL and pyopencl caches kept) {warm:.1f} s")
    # every kernel came from the cache: the restart compiled nothing new
    assert cache_files(engine, second.name) == compiled


@pytest.mark.parametrize("image", ["mlvq:pocl", "mlvq:nvidia"])
def test_images_are_unprivileged_with_a_health_check_and_a_cache_volume(engine, image):
    (info,) = json.loads(sh(engine, "image", "inspect", image).stdout)
    config = info["Config"]
    assert config["User"] == "10001"
    health = config.get("Healthcheck") or info["Healthcheck"]  # podman lists it beside Config
    assert "/v2/health/ready" in " ".join(health["Test"])
    assert "/cache" in config["Volumes"]
    env = dict(e.split("=", 1) for e in config["Env"])
    assert env["POCL_CACHE_DIR"].startswith("/cache/") and env["XDG_CACHE_HOME"] == "/cache"
    if image == "mlvq:nvidia":
        assert env["NVIDIA_DRIVER_CAPABILITIES"] == "compute,utility"
        icd = sh(engine, "run", "--rm", "--entrypoint", "cat", image,
                 "/etc/OpenCL/vendors/nvidia.icd").stdout
        assert icd.strip() == "libnvidia-opencl.so.1"


def test_nvidia_image_without_a_driver_fails_in_one_clear_line(engine):
    proc = sh(engine, "run", "--rm", "--read-only", "--tmpfs", "/tmp", "mlvq:nvidia",
              check=False, timeout=120)
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines()
             if ln.strip() and "level=" not in ln]  # podman's own notices (systemd timers)
    assert proc.returncode != 0
    assert len(lines) == 1 and "no NVIDIA OpenCL driver was found" in lines[0], lines


# -- replicas behind nginx ------------------------------------------------------------------------

@dataclass
class Stack:
    engine: str
    project: str
    http_port: int
    grpc_port: int
    env: dict[str, str]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def containers(self, service: str) -> list[str]:
        out = sh(self.engine, "ps", "-a", "--format", "{{.Names}}",
                 "--filter", f"label=com.docker.compose.project={self.project}",
                 "--filter", f"label=com.docker.compose.service={service}").stdout
        return sorted(out.split())

    def compose(self, *args: str, timeout: float = 300, check: bool = True):
        return sh("bash", SCRIPT, "compose", "-p", self.project, *args, env=self.env,
                  timeout=timeout, check=check)


def wait_healthy(engine: str, names: list[str], deadline: float) -> None:
    pending = list(names)
    while pending:
        pending = [n for n in pending if healthcheck(engine, n).returncode != 0]
        assert time.monotonic() < deadline, f"replicas not ready: {pending}"
        time.sleep(0.5)


def replica_requests(engine: str, name: str) -> Counter:
    """mlvq_requests_total by protocol, read inside the replica (its port is not published)."""
    text = sh(engine, "exec", name, "python3", "-c",
              "import urllib.request; print(urllib.request.urlopen("
              "'http://127.0.0.1:8000/metrics').read().decode())").stdout
    served: Counter = Counter()
    for labels, value in re.findall(r"^mlvq_requests_total\{(.*)\} (\S+)$", text, re.M):
        served[re.search(r'protocol="(\w+)"', labels).group(1)] += float(value)
    return served


@pytest.fixture
def stack(engine: str, tmp_path: Path) -> Iterator[tuple[Stack, Reference]]:
    folder = tmp_path / "materials"
    folder.mkdir()
    _, mset = write_material_set(folder, "load")
    s = Stack(engine, f"mlvqtest{uuid.uuid4().hex[:6]}", free_port(), free_port(), {})
    s.env = {**os.environ, "MATERIALS_DIR": str(shareable(folder)),
             "MLVQ_MATERIALS": "/materials",
             "LB_HTTP_PORT": str(s.http_port), "LB_GRPC_PORT": str(s.grpc_port)}
    try:
        s.compose("up", "-d")
        yield s, Reference(mset)
    finally:
        s.compose("down", "-v", check=False)
        sh(engine, "network", "rm", f"{s.project}_default", check=False)  # podman-compose leaves it


@dataclass
class LoadResult:
    ok: int = 0
    rows: int = 0
    wrong: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    by_protocol: Counter = field(default_factory=Counter)
    retried: Counter = field(default_factory=Counter)  # by the client, by protocol and reason
    lock: threading.Lock = field(default_factory=threading.Lock)

    def count_retry(self, protocol: str, reason: str) -> None:
        with self.lock:
            self.retried[f"{protocol}: {reason[:60]}"] += 1


# nginx moves an attempt to another replica only while nothing of its answer has reached the
# client. An answer cut after that (a replica killed between sending its header and its body,
# which nginx has already passed on) reaches the client broken; so does a gRPC call cut at any
# point, since nginx's gRPC proxy keeps no request body, and a gRPC "not ready" from a replica
# that has just restarted (its status is in trailers nginx does not read). Clients retry these
# (an evaluation is idempotent) with backoff, up to this many attempts: mlvq's own Client for
# REST, and the loop below for v2 HTTP and gRPC (a call cut by a killed replica can itself take
# a while to fail: the budget counts attempts, not time).
ATTEMPTS = 8


class _CountClientRetries(logging.Handler):
    """Counts the retries mlvq's Client logs, as REST retries of `result`."""

    def __init__(self, result: LoadResult):
        super().__init__(logging.INFO)
        self.result = result

    def emit(self, record: logging.LogRecord) -> None:
        if record.msg.startswith("retrying") and record.args:
            # the outcome reads "URL: Error: message" for a lost connection, "HTTP 502: ..." else
            self.result.count_retry("rest", str(record.args[-1]).split("/evaluate: ")[-1])


def with_retries(protocol: str, call: Callable[[], np.ndarray],
                 retriable: Callable[[Exception], str | None], result: LoadResult) -> np.ndarray:
    """`call()`, tried again with backoff while `retriable(exc)` names a reason."""
    delay = 0.05
    for _ in range(ATTEMPTS - 1):
        try:
            return call()
        except Exception as exc:
            reason = retriable(exc)
            if reason is None:
                raise
            result.count_retry(protocol, reason)
        time.sleep(delay)
        delay = min(2 * delay, 1.0)
    return call()  # the last attempt: its error is the caller's


def grpc_retriable(exc: Exception) -> str | None:
    if isinstance(exc, InferenceServerException) and exc.status() == "StatusCode.UNAVAILABLE":
        return exc.message()
    return None


def http_retriable(exc: Exception) -> str | None:
    return type(exc).__name__ if isinstance(exc, httpx.TransportError) else None


def v2_http_infer(client: httpx.Client, url: str, material: str, x: np.ndarray) -> np.ndarray:
    inp = thttp.InferInput("COORDS", list(x.shape), "FP32")
    inp.set_data_from_numpy(x, binary_data=True)
    out = thttp.InferRequestedOutput("RGB", binary_data=True)
    body, json_size = thttp.InferenceServerClient.generate_request_body([inp], outputs=[out])
    r = client.post(f"{url}/v2/models/{material}/infer", content=body,
                    headers={"Inference-Header-Content-Length": str(json_size)})
    assert r.status_code == 200, f"{r.status_code} {r.text[:200]}"
    return thttp.InferenceServerClient.parse_response_body(
        r.content, header_length=int(r.headers["Inference-Header-Content-Length"])
    ).as_numpy("RGB")


def grpc_infer(client: tgrpc.InferenceServerClient, material: str, x: np.ndarray) -> np.ndarray:
    inp = tgrpc.InferInput("COORDS", list(x.shape), "FP32")
    inp.set_data_from_numpy(x)
    return client.infer(material, [inp], client_timeout=120).as_numpy("RGB")


def drive(s: Stack, pool: list[tuple[str, np.ndarray, np.ndarray]], seconds: float,
          workers: int) -> LoadResult:
    """`workers` closed loops (one request in flight each: bounded load) for `seconds`, cycling
    REST /evaluate (through mlvq's Client), v2 HTTP infer (binary) and gRPC infer through nginx;
    every answer is compared with the reference. Each protocol's client retries a cut answer."""
    result = LoadResult()
    stop = time.monotonic() + seconds
    client_log = logging.getLogger("mlvq.clients.client")
    counter, level = _CountClientRetries(result), client_log.level
    client_log.addHandler(counter)
    client_log.setLevel(logging.INFO)

    def loop(k: int) -> None:
        rng = np.random.default_rng(k)
        rest = Client(s.url, timeout=120, retries=ATTEMPTS - 1, max_backoff_s=1.0)
        client = httpx.Client(timeout=120)
        grpc = tgrpc.InferenceServerClient(f"127.0.0.1:{s.grpc_port}")
        n = k
        while time.monotonic() < stop:
            material, x, want = pool[rng.integers(len(pool))]
            protocol = ("rest", "v2", "grpc")[n % 3]
            n += 1
            t0 = time.perf_counter()
            try:
                if protocol == "rest":
                    got = rest.evaluate(material, x)
                elif protocol == "v2":
                    got = with_retries("v2", lambda: v2_http_infer(client, s.url, material, x),
                                       http_retriable, result)
                else:
                    got = with_retries("grpc", lambda: grpc_infer(grpc, material, x),
                                       grpc_retriable, result)
            except Exception as exc:  # a lost answer: recorded, the test fails at the end
                with result.lock:
                    result.lost.append(f"{protocol}: {type(exc).__name__}: {str(exc)[:200]}")
                continue
            dt = time.perf_counter() - t0
            good = got.shape == want.shape and np.allclose(got, want, rtol=RTOL, atol=ATOL)
            with result.lock:
                if good:
                    result.ok += 1
                    result.rows += len(x)
                    result.latencies.append(dt)
                    result.by_protocol[protocol] += 1
                else:
                    result.wrong.append(f"{protocol} {material}: {got.shape}")
        grpc.close()
        client.close()
        rest.close()

    threads = [threading.Thread(target=loop, args=(k,), daemon=True) for k in range(workers)]
    for t in threads:
        t.start()
    try:
        for t in threads:
            t.join(seconds + 180)
    finally:
        client_log.removeHandler(counter)
        client_log.setLevel(level)
    return result


LOAD_S, KILL_AT_S, RESTART_AT_S = 60.0, 15.0, 25.0


def test_replicas_behind_nginx_lose_no_answer_when_one_is_killed(stack):
    s, ref = stack
    replicas = s.containers("mlvq")
    assert len(replicas) == 3, replicas
    wait_healthy(s.engine, replicas, time.monotonic() + READY_S)
    pool = []
    for k in range(12):
        material = ("first", "second")[k % 2]
        x = random_coords(2048, seed=100 + k)
        pool.append((material, x, ref(material, x).astype(np.float32)))
    victim = replicas[1]
    events: list[str] = []

    def fault() -> None:
        time.sleep(KILL_AT_S)
        sh(s.engine, "kill", victim)  # SIGKILL: requests in flight on it break
        events.append(f"{time.monotonic() - t0:.1f} s: killed {victim}")
        time.sleep(RESTART_AT_S - KILL_AT_S)
        sh(s.engine, "start", victim)
        events.append(f"{time.monotonic() - t0:.1f} s: started {victim}")
        wait_healthy(s.engine, [victim], time.monotonic() + READY_S)
        events.append(f"{time.monotonic() - t0:.1f} s: {victim} ready again")

    t0 = time.monotonic()
    faults = threading.Thread(target=fault, daemon=True)
    faults.start()
    result = drive(s, pool, LOAD_S, workers=6)
    elapsed = time.monotonic() - t0
    faults.join(READY_S)
    lb_log = sh(s.engine, "logs", *s.containers("lb"), check=False)
    moved = [ln for ln in (lb_log.stdout + lb_log.stderr).splitlines() if "upstream" in ln]
    lat = sorted(result.latencies)
    p = lambda q: 1000 * lat[min(len(lat) - 1, int(q * len(lat)))]  # noqa: E731
    print(f"\nload through nginx for {elapsed:.0f} s, 6 requests in flight, 2048 rows each, "
          f"3 replicas, one killed at {KILL_AT_S:.0f} s and restarted at {RESTART_AT_S:.0f} s:\n"
          f"  {result.ok} answers ({dict(result.by_protocol)}), {result.ok / elapsed:.1f} req/s, "
          f"{result.rows / elapsed:,.0f} rows/s, p50 {p(0.5):.1f} ms, p99 {p(0.99):.1f} ms, "
          f"mean {1000 * statistics.fmean(lat):.1f} ms\n"
          f"  lost {len(result.lost)}, wrong {len(result.wrong)}; nginx moved {len(moved)} "
          f"failed attempts to another replica; clients retried {sum(result.retried.values())} "
          f"{dict(result.retried)}\n  "
          + "\n  ".join(events))
    assert not result.lost, (result.lost[:5], moved[-5:])
    assert not result.wrong, result.wrong[:5]
    assert len(events) == 3, events
    # nginx spreads every protocol, gRPC per call, over all replicas, the restarted one included
    for name in replicas:
        served = replica_requests(s.engine, name)
        assert served["rest"] > 0 and served["v2"] > 0 and served["grpc"] > 0, (name, served)


# -- Kubernetes -----------------------------------------------------------------------------------

def test_kube_play_deployment_answers_the_contract_vectors(engine, tmp_path):
    """deploy/k8s/mlvq.yaml's Deployment as `podman kube play` runs it: one replica, a hostPort on
    loopback, the contract vectors as its materials volume, the token from a Secret."""
    if engine != "podman":
        pytest.skip("podman kube play is podman's own (the Deployment is validated offline)")
    deployment = next(d for d in yaml.safe_load_all((ROOT / "deploy/k8s/mlvq.yaml").read_text())
                      if d["kind"] == "Deployment")
    tag = uuid.uuid4().hex[:8]
    deployment["metadata"]["name"] = f"mlvq-test-{tag}"
    spec = deployment["spec"]
    spec["replicas"] = 1
    pod = spec["template"]["spec"]
    (c,) = pod["containers"]
    port = free_port()
    c["ports"][0].update(hostPort=port, hostIP="127.0.0.1")
    c["ports"] = c["ports"][:1]
    for v in pod["volumes"]:
        if v["name"] == "materials":
            v.pop("persistentVolumeClaim")
            v["hostPath"] = {"path": str(VECTORS), "type": "Directory"}
    token = uuid.uuid4().hex
    secret_name = f"mlvq-test-token-{tag}"
    for e in c["env"]:
        if e["name"] == "MLVQ_TOKEN":
            e["valueFrom"]["secretKeyRef"]["name"] = secret_name
        if e["name"] == "MLVQ_MATERIALS":
            e["value"] = "/materials/yuv-sine.mlvq"
    secret = tmp_path / "secret.yaml"
    # podman resolves a secretKeyRef in a podman secret that holds the Secret's data as JSON
    secret.write_text(json.dumps({"token": base64.b64encode(token.encode()).decode()}))
    manifest = tmp_path / "deployment.yaml"
    manifest.write_text(yaml.safe_dump(deployment))
    sh(engine, "secret", "create", secret_name, secret)
    try:
        played = time.monotonic()
        sh(engine, "kube", "play", manifest, timeout=180)
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + READY_S
        while True:
            try:
                if httpx.get(url + "/v2/health/ready", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                logs = sh(engine, "logs", f"{deployment['metadata']['name']}-pod-0-mlvq", check=False)
                pytest.fail(f"the played pod is not ready after {READY_S} s:\n"
                            f"{(logs.stdout + logs.stderr)[-3000:]}")
            time.sleep(0.5)
        print(f"\nkube play to ready: {time.monotonic() - played:.1f} s")
        auth = {"authorization": f"Bearer {token}"}
        assert httpx.post(url + "/evaluate?material=first", content=COORDS.tobytes()
                          ).status_code == 401
        for case in (case for case in CASES if case["file"] == "yuv-sine.mlvq"):
            got = rest_evaluate(url, case["material"], COORDS, case["quality"], headers=auth)
            assert_matches_reference(got, np.load(VECTORS / case["expected"]), str(case))
        # the scrape credential of deploy/k8s/monitoring.yaml: the same token
        assert httpx.get(url + "/metrics").status_code == 401
        assert "mlvq_queue_depth" in httpx.get(url + "/metrics", headers=auth).text
    finally:
        sh(engine, "kube", "down", manifest, check=False, timeout=120)
        sh(engine, "secret", "rm", secret_name, check=False)
        sh(engine, "network", "rm", "podman-default-kube-network", check=False)  # kube play's

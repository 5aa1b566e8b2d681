"""``zipmvs-reconstruct --ray``: same outputs as one process, a killed actor, --resume, a bad input.

The Ray cluster of these tests lives in a private network namespace (``unshare -n``) where only
``lo`` is up, so no Ray process can reach or listen on the machine's other addresses: one head
with 2 CPUs (``ray start --head --block``) is shared by the module, and each driver joins it with
``nsenter`` into that namespace. Creating a namespace needs root (CI runs as root): as another
user these tests skip with that reason; as root a missing ``unshare`` / ``nsenter`` / ``ip`` / ``ss``
fails.

The inputs are the shipped bags, 6 frames each, at 64x80 with 3 views and one torch thread per
process, so every reconstruction is quick and the single-process reference is deterministic.
"""
from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData

from zipmvs_ros.distributed.cluster import parse_spec
from zipmvs_ros.distributed.view_store import VIEW_DIR, ViewStore
from zipmvs_ros.errors import DistributedError, InputError
from zipmvs_ros.offline import ViewEstimate
from zipmvs_ros.tools import reconstruct

REPO = Path(__file__).resolve().parents[1]
BAGS = [REPO / "bags" / "space_flyaround", REPO / "bags" / "ground_robot"]
NAMES = [b.name for b in BAGS]
PORT = 6379  # free: the namespace has its own ports
ADDRESS = f"127.0.0.1:{PORT}"
FAST = ["--height", "64", "--width", "80", "--num-views", "3", "--max-frames", "6", "--min-consistent", "1",
        "--memory", "off", "--threads", "1", "--no-progress", "--no-result-bag"]
VIEWS_PER_BAG = 6


# --------------------------------------------------------------------------------------------
# without a cluster
# --------------------------------------------------------------------------------------------


def test_parse_ray_spec() -> None:
    assert parse_spec("local").local and parse_spec("local").num_cpus is None
    assert parse_spec("local:3").num_cpus == 3
    assert parse_spec("auto").address == "auto" and parse_spec("auto").loopback
    assert parse_spec("127.0.0.1:6379").loopback and not parse_spec("10.0.0.5:6379").loopback
    assert parse_spec("ray://head:10001").address == "ray://head:10001"
    for bad in ("local:0", "local:x", "head", "head:port"):
        with pytest.raises(DistributedError):
            parse_spec(bad)


def _view(name: str, index: int, sources: list[int]) -> ViewEstimate:
    rng = np.random.default_rng(index)
    depth = rng.uniform(1, 2, (6, 8)).astype(np.float32)
    depth[0, 0] = np.nan
    return ViewEstimate(index=index, name=name, sources=sources, depth=depth,
                        confidence=rng.uniform(0, 1, (6, 8)).astype(np.float32), K=np.eye(3), inference_hw=(6, 8),
                        runtime_s=0.5, peak_mb=None, peak_measured=False)


def test_view_store_resume_rules(tmp_path: Path) -> None:
    settings = {"num_views": 3, "frames": ["a", "b", "c"]}
    store = ViewStore(tmp_path, settings, resume=False, overwrite=False)
    view = _view("a", 0, [1, 2])
    store.save(view)
    with pytest.raises(InputError, match="already written"):
        store.save(view)  # a view is written once
    assert not [p for p in store.dir.iterdir() if p.suffix == ".tmp"]
    with pytest.raises(InputError, match="--resume"):
        ViewStore(tmp_path, settings, resume=False, overwrite=False)
    with pytest.raises(InputError, match="other settings"):
        ViewStore(tmp_path, {**settings, "num_views": 5}, resume=True, overwrite=False)
    again = ViewStore(tmp_path, settings, resume=True, overwrite=False)
    got = again.load({"a": [1, 2], "b": [0, 2]})
    assert list(got) == ["a"]
    np.testing.assert_array_equal(got["a"].depth, view.depth)
    np.testing.assert_array_equal(got["a"].confidence, view.confidence)
    assert got["a"].sources == [1, 2] and got["a"].inference_hw == (6, 8)
    assert again.load({"a": [2, 1]}) == {}  # other sources: dropped, computed again
    assert not again.path("a").exists()
    again.path("b").write_bytes(b"truncated")
    assert again.load({"b": [0, 2]}) == {} and not again.path("b").exists()
    assert ViewStore(tmp_path, {"other": 1}, resume=False, overwrite=True).load({"a": [1, 2]}) == {}


def test_output_dirs(tmp_path: Path) -> None:
    assert reconstruct.output_dirs([Path("x/bag")], tmp_path) == [tmp_path]
    assert reconstruct.output_dirs([Path("x/a"), Path("y/b.mcap"), Path("c/metadata.yaml")], tmp_path) == [
        tmp_path / "a", tmp_path / "b", tmp_path / "c"]
    with pytest.raises(InputError, match="distinct name"):
        reconstruct.output_dirs([Path("x/a"), Path("y/a")], tmp_path)


def test_ray_missing_exits_2_with_the_install_hint(tmp_path: Path) -> None:
    code = ("import sys; sys.modules['ray'] = None\n"  # as if Ray were not installed
            "from zipmvs_ros.tools.reconstruct import main\n"
            f"sys.exit(main([{str(BAGS[0])!r}, '--out', {str(tmp_path / 'o')!r}, '--ray']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env=_env(), cwd=REPO)
    assert proc.returncode == 2, proc.stderr
    assert "pip install '.[distributed]'" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_resume_needs_ray(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as err:
        reconstruct.main([str(BAGS[0]), "--out", str(tmp_path), "--resume"])
    assert err.value.code == 2 and "--resume needs --ray" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# the shared cluster
# --------------------------------------------------------------------------------------------


def _env(token: Path | None = None) -> dict[str, str]:
    """This checkout first on the path, no usage statistics; with ``token``, Ray's token
    authentication with that token file (the head and every driver of a cluster share one)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env["RAY_USAGE_STATS_ENABLED"] = "0"
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if token is not None:
        if not token.exists():
            token.write_text(secrets.token_hex(32))
        env.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(token))
    return env


def _require_namespaces() -> None:
    pytest.importorskip("ray", reason="Ray is not installed (pip install '.[distributed]'; make test does)")
    if os.geteuid() != 0:
        pytest.skip("the Ray tests isolate Ray in a private network namespace (unshare -n), which needs root "
                    f"(uid {os.geteuid()}); CI runs them as root")
    missing = [tool for tool in ("unshare", "nsenter", "ip", "ss") if shutil.which(tool) is None]
    if missing:
        pytest.fail(f"cannot isolate Ray in a network namespace: {', '.join(missing)} not found "
                    "(install util-linux and iproute2)")


@dataclass
class Cluster:
    """A Ray head in its own network namespace: ``pid`` owns the namespace."""

    pid: int
    proc: subprocess.Popen
    log: list[str]
    token: Path

    def run(self, argv: list[str], timeout: float = 420) -> subprocess.CompletedProcess:
        """Run ``python argv`` inside the namespace."""
        cmd = ["nsenter", f"--net=/proc/{self.pid}/ns/net", sys.executable, *argv]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=_env(self.token), cwd=REPO)


def _in_fresh_namespace(argv: list[str]) -> list[str]:
    """``argv`` run in a new network namespace whose ``lo`` is up (and nothing else exists)."""
    return ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', *argv]


@pytest.fixture(scope="module")
def cluster() -> Cluster:
    _require_namespaces()
    temp = Path(tempfile.mkdtemp(prefix="zr-", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    ray_bin = Path(sys.executable).with_name("ray")
    cmd = _in_fresh_namespace([str(ray_bin), "start", "--head", "--block", "--node-ip-address", "127.0.0.1",
                               "--port", str(PORT), "--num-cpus", "2", "--include-dashboard", "false",
                               "--disable-usage-stats", "--temp-dir", str(temp),
                               "--object-store-memory", str(128 * 2**20)])
    token = temp / "auth_token"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(token))
    log: list[str] = []
    started = threading.Event()

    def read() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            log.append(line)
            if "Ray runtime started" in line:
                started.set()

    threading.Thread(target=read, daemon=True).start()
    deadline = time.monotonic() + 180
    while not started.is_set() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    if not started.is_set():
        proc.kill()
        proc.wait(30)
        pytest.fail("the Ray head did not start in its network namespace:\n" + "".join(log[-40:]))
    try:
        yield Cluster(pid=proc.pid, proc=proc, log=log, token=token)
    finally:
        proc.send_signal(signal.SIGTERM)  # ray start --block stops the processes it started
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)
        shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The single-process run of both bags (several inputs: one folder each)."""
    out = tmp_path_factory.mktemp("single")
    t0 = time.perf_counter()
    assert reconstruct.main([*map(str, BAGS), "--out", str(out), *FAST]) == 0
    print(f"single-process reference: {time.perf_counter() - t0:.1f} s")
    return out


def _assert_same_result(ref: Path, got: Path) -> None:
    s_ref = json.loads((ref / "summary.json").read_text())
    s_got = json.loads((got / "summary.json").read_text())
    assert [v["id"] for v in s_got["views"]] == [v["id"] for v in s_ref["views"]]
    assert [v["sources"] for v in s_got["views"]] == [v["sources"] for v in s_ref["views"]]
    for v in s_ref["views"]:
        for kind in ("depth", "confidence"):
            a = np.load(ref / kind / f"{v['id']}.npy")
            b = np.load(got / kind / f"{v['id']}.npy")
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6, equal_nan=True, err_msg=f"{kind} {v['id']}")
    assert s_got["fused_points"] == s_ref["fused_points"] > 0
    assert [v["kept_points"] for v in s_got["views"]] == [v["kept_points"] for v in s_ref["views"]]
    assert PlyData.read(str(got / "fused.ply"))["vertex"].count == s_ref["total_points"]


def _no_leftovers(out: Path) -> None:
    odd = [p for p in out.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".zipmvs-")]
    assert not odd, odd


def test_cluster_sees_only_loopback(cluster: Cluster) -> None:
    def in_namespace(*cmd: str) -> str:
        proc = subprocess.run(["nsenter", f"--net=/proc/{cluster.pid}/ns/net", *cmd], capture_output=True,
                              text=True, timeout=30)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    lines = in_namespace("ip", "-o", "addr").splitlines()
    assert {line.split()[1] for line in lines} == {"lo"}, lines
    assert {line.split()[3] for line in lines} <= {"127.0.0.1/8", "::1/128"}, lines
    # Ray's own sockets are bound to the loopback address, not to every interface.
    listening = [line.split()[3] for line in in_namespace("ss", "-ltnH").splitlines()]
    assert any(addr.endswith(f":{PORT}") for addr in listening), listening
    assert all(addr.rsplit(":", 1)[0] in ("127.0.0.1", "[::ffff:127.0.0.1]", "[::1]") for addr in listening), listening


def test_two_workers_give_the_single_process_result(cluster: Cluster, reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "ray"
    proc = cluster.run(["-m", "zipmvs_ros.tools.reconstruct", *map(str, BAGS), "--out", str(out), *FAST,
                        "--ray", ADDRESS, "--ray-workers", "2"])
    assert proc.returncode == 0, proc.stderr[-4000:]
    for name in NAMES:
        _assert_same_result(reference / name, out / name)
        summary = json.loads((out / name / "summary.json").read_text())
        assert summary["distributed"]["workers"] == 2 and summary["torch_threads"] == 1
    _no_leftovers(out)
    run = json.loads((out / "run_summary.json").read_text())
    assert run["views"] == run["views_computed"] == 2 * VIEWS_PER_BAG
    assert run["failures"] == run["retries"] == run["lost_workers"] == 0
    assert [w["views"] > 0 for w in run["per_worker"]] == [True, True]  # both actors worked
    assert len({w["pid"] for w in run["per_worker"]}) == 2
    assert run["driver_overhead_s_per_view"] is not None and run["wall_time_s"] > 0


def test_killed_worker_loses_nothing(cluster: Cluster, reference: Path, tmp_path: Path) -> None:
    out, log = tmp_path / "ray", tmp_path / "log.json"
    proc = cluster.run([str(REPO / "test" / "ray_driver.py"), "kill", str(log), "--", *map(str, BAGS),
                        "--out", str(out), *FAST, "--ray", ADDRESS, "--ray-workers", "2"])
    assert proc.returncode == 0, proc.stderr[-4000:]
    events = json.loads(log.read_text())
    assert len(events["killed"]) == 1
    stored = [(job, name) for job, name, _ in events["stored"]]
    assert len(stored) == len(set(stored)) == 2 * VIEWS_PER_BAG  # each view stored exactly once
    killed = events["killed"][0]
    assert [slot for _, _, slot in events["stored"]].count(killed) == 1  # nothing more from the dead actor
    run = json.loads((out / "run_summary.json").read_text())
    assert run["lost_workers"] == 1 and run["retries"] >= 1 and run["failures"] == 0
    for name in NAMES:
        _assert_same_result(reference / name, out / name)
    _no_leftovers(out)


def test_interrupted_run_resumes_and_fuses_on_the_cluster(cluster: Cluster, reference: Path, tmp_path: Path) -> None:
    out, log = tmp_path / "ray", tmp_path / "log.json"
    args = [*map(str, BAGS), "--out", str(out), *FAST, "--ray", ADDRESS, "--ray-workers", "2"]
    proc = cluster.run([str(REPO / "test" / "ray_driver.py"), "interrupt:5", str(log), "--", *args])
    assert proc.returncode == 130, proc.stderr[-4000:]
    kept = sorted(p.relative_to(out) for p in out.glob(f"*/{VIEW_DIR}/*.npz"))
    stored = json.loads(log.read_text())["stored"]
    assert len(kept) == len(stored) == 5
    assert not list(out.glob("*/summary.json"))
    # Without --resume the kept views are not silently replaced.
    again = cluster.run(["-m", "zipmvs_ros.tools.reconstruct", *args])
    assert again.returncode == 1 and "--resume" in again.stderr
    assert sorted(p.relative_to(out) for p in out.glob(f"*/{VIEW_DIR}/*.npz")) == kept
    # The resumed run fuses on the cluster: a Ray task per input (the output folder is local here).
    resumed = cluster.run(["-m", "zipmvs_ros.tools.reconstruct", *args, "--resume", "--ray-fusion", "cluster"])
    assert resumed.returncode == 0, resumed.stderr[-4000:]
    run = json.loads((out / "run_summary.json").read_text())
    assert run["views_resumed"] == 5 and run["views_computed"] == 2 * VIEWS_PER_BAG - 5
    assert run["fusion"] == "cluster"
    for name in NAMES:
        _assert_same_result(reference / name, out / name)
        assert json.loads((out / name / "summary.json").read_text())["distributed"]["fusion"] == "cluster"
    _no_leftovers(out)


def test_bad_input_is_skipped_on_a_local_ray(reference: Path, tmp_path: Path) -> None:
    """``--ray local:1``: the tool starts its own loopback Ray (here in a fresh namespace)."""
    _require_namespaces()
    broken = tmp_path / "broken"
    shutil.copytree(BAGS[0], broken)
    mcap = broken / f"{BAGS[0].name}.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 3])  # truncated recording
    out = tmp_path / "ray"
    cmd = _in_fresh_namespace([sys.executable, "-m", "zipmvs_ros.tools.reconstruct", str(BAGS[0]), str(broken),
                               "--out", str(out), *FAST, "--ray", "local:1"])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=420, env=_env(tmp_path / "auth_token"),
                          cwd=REPO)
    assert proc.returncode == 1, proc.stderr[-4000:]
    assert f"input {broken} failed" in proc.stderr and "1 of 2 inputs failed" in proc.stderr
    _assert_same_result(reference / NAMES[0], out / NAMES[0])
    run = json.loads((out / "run_summary.json").read_text())
    status = {Path(i["path"]).name: i for i in run["inputs"]}
    assert status[NAMES[0]]["status"] == "done"
    assert status["broken"]["status"] == "failed" and status["broken"]["error"]
    assert run["failed_inputs"] == 1 and run["workers"] == 1
    assert not (out / "broken" / "summary.json").exists()

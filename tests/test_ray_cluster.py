"""Sweeps on a real two-node Ray cluster on this machine: a head and a worker node, each a `ray start --block`
process of its own with one CPU, started here and stopped here (every process they started goes with them).

The evaluation on the cluster, its full-simulator jobs split into one-episode tasks, gives the records and the
results of the local process pool's run of the same plan, job for job and value for value.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from kurl_msgs.paths import REPO_ROOT
from kurl_msgs.provenance import KERNEL_SETTINGS
from policy_export.evaluation.records import EpisodeRecords
from policy_export.sweep import SweepPool, Task, run_tasks
from sim_bridge.hil import free_port
from tests import sweep_helpers as helpers
from tests.test_evaluate import cfg, policies  # noqa: F401 - fixtures

# not imported here: Ray reads its token settings once, at import, and this process gets them from the fixture
pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None, reason="Ray is in the dev install (just setup-dev)"
)

RAY = str(Path(sys.executable).with_name("ray"))
# Ray replaces 127.0.0.1 with the machine's network address for a cluster's nodes; another loopback address it keeps,
# so that nothing here leaves the machine
NODE_IP = "127.0.0.2"
READY_S = 120.0  # two cold nodes on a loaded two-core machine take seconds; this bounds a node that never comes up


class TwoNodeCluster:
    """`ray start --head` and `ray start --address` on this machine, one CPU each, in a temporary folder of their own
    (its path marks every process of the cluster) with a token of their own."""

    def __init__(self) -> None:
        # short: Ray's socket paths inside it must stay under the 107 bytes of a Unix socket name
        self.folder = Path(tempfile.mkdtemp(prefix="kray-"))
        self.address = f"{NODE_IP}:{free_port()}"
        self.env = {
            **os.environ,
            "RAY_USAGE_STATS_ENABLED": "0",
            "RAY_AUTH_MODE": "token",
            "RAY_AUTH_TOKEN": secrets.token_hex(32),
            "PYTHONPATH": str(REPO_ROOT),  # the test's own task functions (tests.sweep_helpers)
        }
        self.nodes: list[subprocess.Popen] = []

    def start(self) -> None:
        common = ["--block", "--node-ip-address", NODE_IP, "--num-cpus", "1", "--disable-usage-stats"]
        port = self.address.rsplit(":", 1)[1]
        self._start("head", ["--head", "--port", port, "--include-dashboard", "false",
                             "--temp-dir", str(self.folder / "ray"), *common])  # fmt: skip
        self._start("worker", ["--address", self.address, *common])
        self.wait_for_nodes(2)

    def _start(self, name: str, args: list[str]) -> None:
        log = (self.folder / f"{name}.log").open("w")
        # the nodes without the kernel settings `just` gives this process: the drivers' reach the tasks through Ray
        node_env = {key: value for key, value in self.env.items() if key not in KERNEL_SETTINGS}
        self.nodes.append(subprocess.Popen([RAY, "start", *args], cwd=REPO_ROOT, env=node_env, stdout=log,
                                           stderr=subprocess.STDOUT, start_new_session=True))  # fmt: skip

    def wait_for_nodes(self, count: int) -> None:
        """Until `ray.nodes()` shows `count` alive (a driver of its own, in a child process, so this one stays free
        to start its own)."""
        probe = f"import ray; ray.init(address='{self.address}'); print(sum(n['Alive'] for n in ray.nodes()))"
        deadline = time.monotonic() + READY_S
        while time.monotonic() < deadline:
            for node in self.nodes:
                if node.poll() is not None:
                    raise RuntimeError(f"a Ray node exited with {node.returncode}: {self.logs()}")
            try:  # a driver can hang connecting to a head that is not up yet
                out = subprocess.run(
                    [sys.executable, "-c", probe],
                    env=self.env,
                    capture_output=True,
                    text=True,
                    timeout=max(1.0, deadline - time.monotonic()),
                )
            except subprocess.TimeoutExpired:
                continue
            if out.returncode == 0 and out.stdout.strip() == str(count):
                return
            time.sleep(0.5)
        raise RuntimeError(f"{count} Ray nodes were not alive after {READY_S:.0f} s: {self.logs()}")

    def logs(self) -> str:
        return "\n".join(p.read_text()[-2000:] for p in sorted(self.folder.glob("*.log")))

    def stop(self) -> None:
        """SIGTERM to each node's `ray start --block`, which stops the processes of its node; then whatever is
        still alive and runs from this cluster's folder is killed by its id."""
        for node in reversed(self.nodes):
            if node.poll() is None:
                node.terminate()
        for node in self.nodes:
            try:
                node.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(node.pid, signal.SIGKILL)
                node.wait(10)
        for pid in self._leftover_pids():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        shutil.rmtree(self.folder, ignore_errors=True)

    def _leftover_pids(self) -> list[int]:
        marker = str(self.folder).encode()
        pids = []
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit():
                try:
                    if marker in (entry / "cmdline").read_bytes():
                        pids.append(int(entry.name))
                except OSError:
                    pass
        return pids


@pytest.fixture(scope="module")
def cluster() -> Iterator[TwoNodeCluster]:
    """The cluster, and this process as a possible driver of it (its token in the environment)."""
    c = TwoNodeCluster()
    with pytest.MonkeyPatch.context() as env:
        for key in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_USAGE_STATS_ENABLED"):
            env.setenv(key, c.env[key])
        try:
            c.start()
            yield c
        finally:
            c.stop()
            assert not c._leftover_pids()


def test_a_sweep_spreads_over_both_nodes_and_reports_progress(cluster, tmp_path):
    # two one-CPU tasks that wait for each other can only meet on two one-CPU nodes
    meeting = [Task(f"meet {i}", helpers.node_at_meeting, (str(tmp_path), f"t{i}", 2)) for i in range(2)]
    counts = [Task("count", helpers.count_up, (4,), cpus=0.5)]
    progress = []
    nodes = run_tasks(meeting + counts, SweepPool.ray(cluster.address), on_progress=lambda t, n: progress.append(n))
    assert len(set(nodes[:2])) == 2 and nodes[2] == 4
    assert progress == [1, 1, 1, 1]


def run_eval(argv: list[str], env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "policy_export.evaluation", *argv], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=280)  # fmt: skip


def test_the_tasks_get_the_drivers_kernel_settings_on_nodes_started_without_them(cluster, tmp_path, monkeypatch):
    settings = {"NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR", "ATEN_CPU_CAPABILITY": "default"}
    for key, value in settings.items():
        monkeypatch.setenv(key, value)
    meeting = [Task(f"meet {i}", helpers.kernel_settings_at_meeting, (str(tmp_path), f"t{i}", 2)) for i in range(2)]
    answers = run_tasks(meeting, SweepPool.ray(cluster.address))
    assert len({node for node, _ in answers}) == 2  # both nodes
    assert all(found == settings for _, found in answers)


def test_an_evaluation_on_the_cluster_gives_the_local_pools_records(cluster, tmp_path, policies):  # noqa: F811
    plan = ["--quick", "--episodes", "2", "--protocols", "loss/paper", "--methods", "kurl,pid,kalman",
            "--train-budget", "0", "--no-report", "--no-seeds", "--no-ablations", "--model",
            f"kurl={policies['kurl']}"]  # fmt: skip
    local = run_eval([*plan, "--cache", str(tmp_path / "local"), "--out", str(tmp_path / "local-out")])
    assert local.returncode == 0, local.stdout + local.stderr
    assert "tasks on the local process pool" in local.stdout
    on_ray = run_eval(
        [*plan, "--ray-address", cluster.address, "--episodes-per-task", "1", "--cache", str(tmp_path / "ray"),
         "--out", str(tmp_path / "ray-out")],
        env=cluster.env,
    )  # fmt: skip
    assert on_ray.returncode == 0, on_ray.stdout + on_ray.stderr
    # 4 world-model jobs (3 methods and the limit), 4 × 2 one-episode full-simulator tasks
    assert f"12 tasks on the Ray cluster at {cluster.address}" in on_ray.stdout

    records = sorted(p.relative_to(tmp_path / "local") for p in (tmp_path / "local").rglob("*.npz"))
    records = [p for p in records if p.parts[0] != "models"]
    assert len(records) == 8  # 2 backends × (3 methods and the limit)
    for path in records:
        a, b = EpisodeRecords.load(tmp_path / "local" / path), EpisodeRecords.load(tmp_path / "ray" / path)
        for name in EpisodeRecords.ARRAYS:
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), (path, name)
    # the one-episode tasks' run folders, one per episode, as the simulator wrote them
    assert sorted(p.name for p in (tmp_path / "ray" / "full_sim" / "loss-paper" / "pid").iterdir()) == [
        "episodes-0-0", "episodes-1-1"]  # fmt: skip

    def runs(out: str) -> dict:
        results = json.loads((tmp_path / out / "results.json").read_text())
        for backend in results["runs"].values():
            for methods in backend.values():
                for run in methods.values():
                    run.pop("wall_s")
        return results

    local_results, ray_results = runs("local-out"), runs("ray-out")
    for results in (local_results, ray_results):
        for backend in results["limit"].values():
            for run in backend.values():
                run.pop("wall_s")
    assert local_results["runs"] == ray_results["runs"] and local_results["limit"] == ray_results["limit"]
    assert local_results["wilcoxon"] == ray_results["wilcoxon"] and local_results["checks"] == ray_results["checks"]


def test_training_seeds_on_the_cluster_give_the_weights_trained_here(cluster, tmp_path):
    """`just train --seeds 2` with its PPO runs as tasks on the cluster, against the same chain run in this process
    (the tiny preset runs them one after another): every policy's weights and every checkpoint's tensors equal."""
    import onnx
    import torch

    def train(out: str, *extra: str) -> None:
        argv = [sys.executable, "-m", "policy_export.train", "--preset", "tiny", "--seeds", "2", "--quiet",
                "--out", str(tmp_path / out), *extra]  # fmt: skip
        done = subprocess.run(argv, cwd=REPO_ROOT, env=cluster.env, capture_output=True, text=True, timeout=280)
        assert done.returncode == 0, done.stdout + done.stderr

    train("here")
    train("cluster", "--ray-address", cluster.address)
    onnx_files = sorted(p.relative_to(tmp_path / "here") for p in (tmp_path / "here").rglob("*.onnx"))
    assert len(onnx_files) == 7  # kurl, kurl_plus (selected, and per seed), kurl_nosrm
    for path in onnx_files:
        here, there = (
            {p.key: p.value for p in onnx.load(str(tmp_path / side / path)).metadata_props}
            for side in ("here", "cluster")
        )
        assert here["weights_sha256"] == there["weights_sha256"], path
    checkpoints = sorted(p.relative_to(tmp_path / "here") for p in (tmp_path / "here").rglob("*.pt"))
    assert len(checkpoints) == 10
    for path in checkpoints:
        here, there = (torch.load(tmp_path / side / path, weights_only=False) for side in ("here", "cluster"))
        for key in ("model", "opt_actor", "opt_critic", "iteration", "global_step"):  # not the history's wall times
            assert key not in here or _tensors_equal(here[key], there[key]), (path, key)
    selection = [json.loads((tmp_path / side / "seeds" / "selection.json").read_text()) for side in ("here", "cluster")]
    assert selection[0] == selection[1]


def _tensors_equal(a: object, b: object) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_tensors_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_tensors_equal, a, b))
    import torch

    return torch.equal(a, b) if torch.is_tensor(a) else a == b

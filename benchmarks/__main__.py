"""`just bench`: one table of every speed, memory and tracking figure of the project, each with its target, written to
reports/bench.json.

    python -m benchmarks [--quick] [--soak SIM_SECONDS] [--no-faults] [--out reports/bench.json]

Speed and memory are measured in this run, on this machine, side by side (the machines are shared and noisy: medians
of repeats and ratios of things measured together): lockstep over Zenoh, the controller's decision time, start-up
and memory, the world model against the full simulator, PPO training, ONNX Runtime against torch eager, tlog writes.
Figures that take longer than a benchmark should are read from the artefacts that measured them, and the row says
so: `just train`'s wall time (models/train_report.json) and the tracking targets of `just eval`
(reports/results.json). Rows whose artefact does not exist yet say so instead of printing a number.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable
POLICY = REPO / "models" / "kurl_policy.onnx"
# policy_export.train writes these (not in git): the PPO checkpoint, the exported (best) actor, the chain's report
CHECKPOINT = REPO / "models" / "checkpoints" / "kurl" / "checkpoint.pt"
BEST_ACTOR = REPO / "models" / "checkpoints" / "kurl" / "best.pt"
TRAIN_REPORT = REPO / "models" / "checkpoints" / "train_report.json"
EVAL_RESULTS = REPO / "reports" / "results.json"


@dataclass
class Row:
    section: str
    name: str
    value: float | None
    unit: str
    target: str = ""
    note: str = ""
    passed: bool | None = None  # for targets that are not a bound on the value (set by the row's maker)

    def met(self) -> str:
        """'yes'/'no' against a target of the form '>= X' or '<= X' (or `passed`); '' when there is none."""
        if self.passed is not None:
            return "yes" if self.passed else "no"
        m = re.match(r"^(>=|<=)\s*([0-9.e+-]+)", self.target)
        if not m or self.value is None:
            return ""
        bound = float(m.group(2))
        return "yes" if (self.value >= bound if m.group(1) == ">=" else self.value <= bound) else "no"


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs))


# -- lockstep over Zenoh --------------------------------------------------------------------------------------------
def bench_lockstep(episodes: int, repeats: int) -> list[Row]:
    rows = []
    controllers = ["kalman", "pid"] + (["kurl"] if POLICY.exists() else [])
    for controller in controllers:
        rtfs, per_episode = [], []
        for _ in range(repeats):
            with tempfile.TemporaryDirectory() as tmp:
                subprocess.run(
                    [
                        PY,
                        "-m",
                        "sim_bridge.hil",
                        "--controller",
                        controller,
                        "--episodes",
                        str(episodes),
                        "--out",
                        tmp,
                        "--no-tlog",
                        "--quiet",
                        "--mavlink-out",
                        "none",
                    ],
                    check=True,
                    capture_output=True,
                    text=True,
                    timeout=600,
                )
                s = json.loads((Path(tmp) / "summary.json").read_text())
            rtfs.append(s["sim_seconds"] / s["loop_wall_seconds"])
            per_episode.append(s["loop_wall_seconds"] / s["episodes"])
        rows.append(
            Row(
                "lockstep over Zenoh",
                f"real-time factor ({controller})",
                _median(rtfs),
                "x",
                ">= 100",
                f"{episodes} x 400 steps, median of {repeats}",
            )
        )
        rows.append(
            Row(
                "lockstep over Zenoh",
                f"wall time per 400-step episode ({controller})",
                _median(per_episode),
                "s",
                "<= 0.4",
            )
        )
    return rows


# -- the controller, in-process ---------------------------------------------------------------------------------------
def bench_decision_time(steps: int) -> list[Row]:
    from firmware_sim.controllers import make_controller
    from firmware_sim.settings import resolve_controller
    from kurl_msgs.config import load_config
    from sim_bridge.simulator import Simulator

    cfg = load_config()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        sim = Simulator(cfg, output_dir=tmp)
        sim_step = []
        names = ["pid", "kalman"] + (["kurl"] if POLICY.exists() else [])
        for name in names:
            kind, model = resolve_controller(name, None)
            controller = make_controller(kind, cfg, model)
            sim.reset(seed=3)
            camera, uav = sim.camera_state(), sim.uav_state()
            controller.reset(camera, uav)
            times = []
            for _ in range(steps):
                t0 = time.perf_counter()
                decision = controller.step(camera, uav)
                times.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                sim.step(decision.setpoint)
                sim_step.append(time.perf_counter() - t0)
                camera, uav = sim.camera_state(), sim.uav_state()
            us = np.array(times) * 1e6
            rows.append(Row("controller", f"decision time p50 ({name})", float(np.percentile(us, 50)), "us"))
            rows.append(Row("controller", f"decision time p99 ({name})", float(np.percentile(us, 99)), "us"))
        rows.append(
            Row(
                "simulator",
                "full-simulator step p50 (JSBSim 12 substeps, plant, camera, recognizer)",
                float(np.percentile(np.array(sim_step) * 1e6, 50)),
                "us",
            )
        )
    return rows


def bench_startup(repeats: int) -> list[Row]:
    from sim_bridge.hil import free_port

    import_s, up_s, rss_mb = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([PY, "-c", "import firmware_sim.__main__, firmware_sim.controllers"], check=True)
        import_s.append(time.perf_counter() - t0)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [
                PY,
                "-m",
                "firmware_sim",
                "--controller",
                "kurl" if POLICY.exists() else "kalman",
                "--endpoint",
                endpoint,
                "--mavlink-out",
                "none",
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            line = proc.stdout.readline()
            up_s.append(time.perf_counter() - t0)
            if "up on" not in line:
                raise RuntimeError(f"controller did not start: {line!r}")
            time.sleep(0.3)
            status = Path(f"/proc/{proc.pid}/status").read_text()
            rss_mb.append(int(re.search(r"VmRSS:\s+(\d+) kB", status).group(1)) / 1024)
        finally:
            proc.terminate()
            proc.wait(10)
    return [
        Row("controller", "interpreter start + import of the onboard process", _median(import_s), "s", "<= 1.0"),
        Row("controller", "process start to ready on the bus", _median(up_s), "s", "<= 1.0"),
        Row("controller", "resident memory when ready", _median(rss_mb), "MiB", "<= 200"),
    ]


# -- world model against the full simulator ---------------------------------------------------------------------------
def bench_world_model(seconds: float) -> list[Row]:
    try:
        from policy_export.world_model import WorldModel
    except ImportError as exc:
        return [Row("world model", "world model", None, "", note=f"not available: {exc}")]
    from kurl_msgs.config import load_config
    from sim_bridge.env import TrackingEnv

    cfg = load_config()
    rows = []
    rng = np.random.default_rng(0)

    def rate(step: Callable[[], None], n_envs: int) -> float:
        step()
        count, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            step()
            count += 1
        return count * n_envs / (time.perf_counter() - t0)

    with tempfile.TemporaryDirectory() as tmp:
        env = TrackingEnv(cfg, output_dir=tmp)
        env.reset(seed=0)

        def full_step() -> None:
            _, _, term, trunc, _ = env.step(rng.integers(0, 5, 4))
            if term or trunc:
                env.reset()

        full = rate(full_step, 1)
    rows.append(Row("world model", "full simulator (gymnasium env, N = 1)", full, "steps/s"))
    for n in (1, 256, 4096):
        wm = WorldModel(n, cfg, seed=0)
        wm.reset(seed=0)
        actions = rng.integers(0, 5, (n, 4))
        wm_rate = rate(lambda wm=wm, actions=actions: wm.step(actions), n)
        target = ">= 2000000" if n == 4096 else ""
        rows.append(Row("world model", f"world model steps/s (N = {n})", wm_rate, "steps/s", target))
        if n == 4096:
            rows.append(
                Row(
                    "world model",
                    "world model / full simulator, per env step",
                    wm_rate / full,
                    "x",
                    ">= 1000",
                    "the paper's world model: ~10x its simulator",
                )
            )
    rows += bench_srm(repeats=50 if seconds < 1.0 else 500)
    return rows


def bench_srm(repeats: int) -> list[Row]:
    """The SRM's numpy forward pass at the world model's batch (it runs once per world-model step), and the wall time
    of the recognizer-labelled SRM dataset from the last `just train`."""
    from policy_export.srm import SrmNumpy, StateRecognitionModel, srm_features

    rng = np.random.default_rng(0)
    n = 4096
    features = srm_features(
        rng.uniform(-1500, 1500, (n, 3)) * [1, 1, 0] + [0, 0, -300], rng.uniform(-50, 50, (n, 3)) * [1, 1, 0],
        rng.uniform(-30, -5, n), rng.uniform(10, 400, n), rng.random(n) < 0.9,
    )  # fmt: skip
    srm = SrmNumpy.from_torch(StateRecognitionModel().eval())
    srm(features)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        srm(features)
        times.append(time.perf_counter() - t0)
    rows = [Row("world model", "SRM forward, numpy (N = 4096)", _median(times) * 1e6, "us", "<= 150",
                f"median of {repeats}")]  # fmt: skip
    if TRAIN_REPORT.exists():
        stages = {s["name"]: s for s in json.loads(TRAIN_REPORT.read_text())["stages"]}
        if "srm dataset" in stages:
            rows.append(Row("training", "SRM dataset (24,000 rendered, recognizer-labelled frames)",
                            stages["srm dataset"]["wall_s"], "s", "<= 60", "from models/checkpoints/train_report.json"))
    return rows


# -- policy inference --------------------------------------------------------------------------------------------------
def bench_inference(steps: int) -> list[Row]:
    """One policy step at batch 1: ONNX Runtime as the controller runs it, against the same actor in torch eager."""
    if not POLICY.exists():
        return [Row("policy", "ONNX Runtime vs torch eager", None, "", note="no models/kurl_policy.onnx yet")]
    from firmware_sim.controllers.onnx_policy import open_session
    from kurl_msgs.layout import ONNX_INPUT_HIDDEN, ONNX_INPUT_OBS, ONNX_INPUT_PREV_ACTION

    sess = open_session(POLICY)
    h_shape = [d if isinstance(d, int) else 1 for d in sess.get_inputs()[2].shape]
    feeds = {
        ONNX_INPUT_OBS: np.zeros((1, 5), np.float32),
        ONNX_INPUT_PREV_ACTION: np.zeros((1, 4), np.float32),
        ONNX_INPUT_HIDDEN: np.zeros(h_shape, np.float32),
    }
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        _, h = sess.run(None, feeds)
        times.append(time.perf_counter() - t0)
        feeds[ONNX_INPUT_HIDDEN] = h
    ort_us = float(np.median(times) * 1e6)
    rows = [Row("policy", "ONNX Runtime per policy step (batch 1)", ort_us, "us")]
    if not CHECKPOINT.exists():
        return [
            *rows,
            Row(
                "policy",
                "torch eager per policy step",
                None,
                "",
                note=f"no {CHECKPOINT.relative_to(REPO)} (run `just train`)",
            ),
        ]
    import torch

    from policy_export.export import OnnxActor
    from policy_export.ppo import load_model

    torch.set_num_threads(1)
    model, _, _ = load_model(CHECKPOINT)
    if BEST_ACTOR.exists():  # the iterate that was exported (policy_export.train.BestPolicy)
        model.load_state_dict(torch.load(BEST_ACTOR, weights_only=False)["model"])
    actor = OnnxActor(model).eval()  # the module that was exported: same inputs, same outputs
    obs, prev, h = (torch.from_numpy(feeds[k]) for k in (ONNX_INPUT_OBS, ONNX_INPUT_PREV_ACTION, ONNX_INPUT_HIDDEN))
    h = torch.zeros_like(h)
    times = []
    with torch.inference_mode():
        for _ in range(steps):
            t0 = time.perf_counter()
            _, h = actor(obs, prev, h)
            times.append(time.perf_counter() - t0)
    torch_us = float(np.median(times) * 1e6)
    source = BEST_ACTOR if BEST_ACTOR.exists() else CHECKPOINT
    note = f"actor from {source.relative_to(REPO)}" + (
        ", newer than the ONNX file" if source.stat().st_mtime > POLICY.stat().st_mtime + 60 else ""
    )
    return [
        *rows,
        Row("policy", "torch eager per policy step (batch 1)", torch_us, "us", note=note),
        Row("policy", "torch eager / ONNX Runtime", torch_us / ort_us, "x", ">= 2"),
    ]


# -- training ----------------------------------------------------------------------------------------------------------
def bench_training(iterations: int) -> list[Row]:
    """PPO training steps/s in the world model, measured here with `just train`'s configuration, and `just train`'s
    wall time from its report."""
    import dataclasses

    from kurl_msgs.config import load_config
    from policy_export.ppo import PPO
    from policy_export.train import PRESETS
    from policy_export.world_model import WorldModel, training_scenario

    cfg = load_config()
    srm = correction = None
    if (REPO / "models" / "srm.npz").exists():
        from policy_export.srm import SrmNumpy

        srm = SrmNumpy.load(REPO / "models" / "srm.npz")
    if (REPO / "models" / "correction.npz").exists():
        from policy_export.correction import CorrectionNumpy

        correction = CorrectionNumpy.load(REPO / "models" / "correction.npz")
    ppo_cfg = dataclasses.replace(PRESETS["default"].ppo, total_steps=10**12)
    ppo = PPO(WorldModel(ppo_cfg.num_envs, cfg, training_scenario(), srm=srm, correction=correction, seed=0), ppo_cfg)
    ppo.update(ppo.collect()[0])  # warm-up: allocations, first-call overheads
    t0 = time.perf_counter()
    for _ in range(iterations):
        ppo.update(ppo.collect()[0])
    rate = iterations * ppo_cfg.num_envs * ppo_cfg.rollout_steps / (time.perf_counter() - t0)
    rows = [
        Row(
            "training",
            "PPO training steps/s (world model, collect + update)",
            rate,
            "steps/s",
            "",
            f"{ppo_cfg.num_envs} envs x {ppo_cfg.rollout_steps} steps, {ppo_cfg.torch_threads} torch threads, "
            f"{iterations} iterations",
        )
    ]
    if not TRAIN_REPORT.exists():
        return [*rows, Row("training", "`just train` wall time", None, "", note=f"no {TRAIN_REPORT.relative_to(REPO)}")]
    report = json.loads(TRAIN_REPORT.read_text())
    stages = {s["name"]: s["wall_s"] for s in report.get("stages", [])}
    rows.append(
        Row(
            "training",
            "`just train` wall time (whole chain, two policies)",
            report.get("wall_s"),
            "s",
            "<= 600",
            f"from {TRAIN_REPORT.relative_to(REPO)}",
        )
    )
    to_kurl = sum(t for name, t in stages.items() if not name.endswith("nosrm") and name != "evaluation")
    if to_kurl:
        rows.append(
            Row(
                "training",
                "`just train` wall time to the KURL policy (SRM, correction, PPO, export)",
                to_kurl,
                "s",
                "<= 600",
                "the quality bar is checked in the tracking section",
            )
        )
    return rows


# -- tracking targets, from `just eval` --------------------------------------------------------------------------------
def _eval_summary(results: dict, backend: str, protocol: str, method: str) -> dict | None:
    run = results["runs"].get(backend, {}).get(protocol, {}).get(method)
    return None if run is None else run["summary"]


def bench_tracking() -> list[Row]:
    """The tracking targets of issues 2, 3 and 5, as measured by the last full `just eval` (reports/results.json)."""
    if not EVAL_RESULTS.exists():
        return [Row("tracking (just eval)", "tracking targets", None, "", note="no reports/results.json: `just eval`")]
    results = json.loads(EVAL_RESULTS.read_text())
    section, fs = "tracking (just eval, full simulator)", "full_sim"
    note = f"reports/results.json of {results['meta']['created'][:10]}{' (quick)' if results['plan']['quick'] else ''}"
    rows = []
    kurl, kalman, pid = (_eval_summary(results, fs, "loss/paper", m) for m in ("kurl", "kalman", "pid"))
    if kalman and pid:
        rows.append(
            Row(
                section,
                "loss/paper Ro: kalman (issue 2: below pid's)",
                kalman["ro_percent"],
                "%",
                f"< pid {pid['ro_percent']:.2f}",
                note,
                passed=kalman["ro_percent"] < pid["ro_percent"],
            )
        )
    kalman60, pid60 = (_eval_summary(results, fs, "loss/long60", m) for m in ("kalman", "pid"))
    if kalman60 and pid60:
        rows.append(
            Row(
                section,
                "loss/long60 Ro (extension): kalman, below pid's",
                kalman60["ro_percent"],
                "%",
                f"< pid {pid60['ro_percent']:.2f}",
                note,
                passed=kalman60["ro_percent"] < pid60["ro_percent"],
            )
        )
    if kurl:
        rows.append(
            Row(
                section,
                "loss/paper Ro: KURL (issue 3 quality bar)",
                kurl["ro_percent"],
                "%",
                "<= 2.5",
                "the paper's KURL: 2.51 %",
            )
        )
        if kalman:
            rows.append(
                Row(
                    section,
                    "loss/paper Ro: KURL below kalman (issue 3 quality bar)",
                    kurl["ro_percent"],
                    "%",
                    f"< kalman {kalman['ro_percent']:.2f}",
                    passed=kurl["ro_percent"] < kalman["ro_percent"],
                )
            )
        rows.append(Row(section, "loss/paper Ro: KURL (issue 5)", kurl["ro_percent"], "%", "<= 1.0"))
        outfov = kurl["ro_outfov_percent"]
        rows.append(
            Row(
                section,
                "loss/paper outFoV Ro: KURL (issue 5)",
                outfov,
                "%",
                "<= 1.5",
                f"{kurl['outfov']} outFoV episodes; the paper's KURL: 2.84 %",
            )
        )
    normal = results["runs"].get(fs, {}).get("stability/random/none", {}).get("kurl")
    if normal:
        hits = np.flatnonzero(np.asarray(normal["p_by_step"], dtype=float) >= 0.9)
        first = int(hits[0]) if hits.size else None
        rows.append(
            Row(
                section,
                "normal scenario: first step mean p >= 0.9, KURL (issue 3)",
                first,
                "step",
                "<= 60",
                "the paper: ~40" if first is not None else "never reached",
            )
        )
    for kind in ("KURL beats kalman on ro_percent", "KURL beats kalman on recognition_p_mean"):
        checks = [c for c in results["checks"] if c["kind"] == kind]
        for backend in ("full_sim", "world_model"):
            mine = [c for c in checks if c["backend"] == backend]
            if mine:
                met = sum(bool(c["met"]) for c in mine)
                rows.append(
                    Row(
                        f"tracking (just eval, {backend.replace('_', ' ')})",
                        f"{kind} (Wilcoxon p < 0.05)",
                        met,
                        "protocols",
                        f"all {len(mine)}",
                        note,
                        passed=met == len(mine),
                    )
                )
    gaps = [c for c in results["checks"] if c["kind"].startswith("sim-to-sim gap")]
    if gaps:
        met = sum(bool(c["met"]) for c in gaps)
        rows.append(
            Row(
                "tracking (just eval)",
                "sim-to-sim gap of KURL's Ro and mean p <= 10 %",
                met,
                "checks",
                f"all {len(gaps)}",
                note,
                passed=met == len(gaps),
            )
        )
    return rows


def bench_faults(trials: int) -> list[Row]:
    from benchmarks.faults import failsafe_detection_latency

    latency = failsafe_detection_latency(trials)
    watchdog_ms = latency["watchdog_s"] * 1e3
    return [
        Row(
            "faults",
            "failsafe detection latency, median (rtf 1)",
            latency["median_s"] * 1e3,
            "ms",
            f"<= {watchdog_ms + 100:.0f}",
            f"watchdog {watchdog_ms:.0f} ms + one period; {trials} trips",
        ),
        Row(
            "faults",
            "failsafe detection latency, max (rtf 1)",
            latency["max_s"] * 1e3,
            "ms",
            f"<= {watchdog_ms + 100:.0f}",
        ),
    ]


def bench_soak(sim_seconds: float) -> list[Row]:
    """Resident memory and per-step latency over a lockstep run (the hour-long version is a slow test)."""
    from benchmarks.soak import LATENCY_GROWTH_LIMIT, LATENCY_NOISE_MS, latency_holds, soak

    s = soak(sim_seconds)
    span = f"{s['sim_seconds']:.0f} s simulated, {s['steps']} steps"
    rows = [
        Row("soak", f"{name} resident memory growth", s["memory"][name]["growth_percent"], "%", "<= 5",
            f"{s['memory'][name]['baseline_mib']:.0f} -> {s['memory'][name]['final_mib']:.0f} MiB; {span}")
        for name in ("simulator", "controller")
    ]  # fmt: skip
    latency = s["step_latency"]
    rows.append(Row("soak", "per-step latency, last / first 10 % (median)", latency["ratio"], "x",
                    f"<= {LATENCY_GROWTH_LIMIT:g}x + {LATENCY_NOISE_MS:g} ms",
                    f"{latency['first_10pct_median_ms']:.2f} -> {latency['last_10pct_median_ms']:.2f} ms",
                    passed=latency_holds(latency)))  # fmt: skip
    rows.append(Row("soak", "commands missed", float(s["commands_missed"]), "", "<= 0", f"rtf {s['real_time_factor']}"))
    return rows


# -- tlog --------------------------------------------------------------------------------------------------------------
def bench_tlog(records: int) -> list[Row]:
    from ground_station.tlog import TlogWriter

    packet = bytes(range(40))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.tlog"
        stamp = int(time.time() * 1e6)
        t0 = time.perf_counter()
        with TlogWriter(path) as writer:
            for i in range(records):
                writer.write([(stamp + i, packet)])  # one flush per message, as the recorder does
        per_message = (time.perf_counter() - t0) / records
    return [
        Row(
            "ground station",
            "tlog write, flushed per message",
            1.0 / per_message,
            "msg/s",
            ">= 10000",
            "a vehicle sends ~60 msg/s",
        )
    ]


def print_table(rows: list[Row]) -> None:
    width = max(len(r.name) for r in rows)
    section = None
    for r in rows:
        if r.section != section:
            section = r.section
            print(f"\n{section}")
        value = "-" if r.value is None else (f"{r.value:,.0f}" if abs(r.value) >= 100 else f"{r.value:.3g}")
        met = r.met()
        print(f"  {r.name:<{width}}  {value:>12} {r.unit:<8} {r.target:<12} {met:<4} {r.note}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="just bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="short measurements (a smoke test)")
    p.add_argument("--soak", type=float, default=None,
                   help="simulated seconds of the lockstep soak (default 600, --quick 0: none); the hour-long one is "
                        "`just test-slow`'s")  # fmt: skip
    p.add_argument("--no-faults", dest="faults", action="store_false",
                   help="skip timing the watchdog's failsafe detection (camera states stopped 5 times)")
    p.add_argument("--out", type=Path, default=REPO / "reports" / "bench.json")
    args = p.parse_args(argv)
    quick = args.quick
    if args.soak is None:
        args.soak = 0.0 if quick else 600.0
    rows: list[Row] = []
    rows += bench_lockstep(episodes=1 if quick else 3, repeats=1 if quick else 3)
    rows += bench_decision_time(steps=100 if quick else 400)
    rows += bench_startup(repeats=1 if quick else 5)
    rows += bench_world_model(seconds=0.3 if quick else 2.0)
    rows += bench_inference(steps=200 if quick else 2000)
    rows += bench_training(iterations=1 if quick else 3)
    rows += bench_tlog(records=2000 if quick else 20000)
    rows += bench_tracking()
    if args.faults:
        rows += bench_faults(trials=3 if quick else 5)
    if args.soak:
        rows += bench_soak(args.soak)
    print_table(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "machine": {
                    "platform": platform.platform(),
                    "cpus": os.cpu_count(),
                    "python": platform.python_version(),
                },
                "quick": quick,
                "rows": [asdict(r) | {"met": r.met()} for r in rows],
            },
            indent=2,
        )
        + "\n"
    )
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

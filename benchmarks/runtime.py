"""The runtime system's figures: lockstep over Zenoh, the controller's decision time, start-up and memory, the
watchdog's failsafe latency, the soak, tlog writes. Each is measured in this run, on this machine."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.table import Row, median
from kurl_msgs.paths import DEFAULT_POLICIES

PY = sys.executable
POLICY = DEFAULT_POLICIES["kurl"]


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
                median(rtfs),
                "x",
                ">= 100",
                f"{episodes} x 400 steps, median of {repeats}",
            )
        )
        rows.append(
            Row(
                "lockstep over Zenoh",
                f"wall time per 400-step episode ({controller})",
                median(per_episode),
                "s",
                "<= 0.4",
            )
        )
    return rows


def bench_decision_time(steps: int) -> list[Row]:
    from firmware_sim.controllers import make_controller
    from kurl_msgs.config import load_config
    from sim_bridge.simulator import Simulator

    cfg = load_config()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        sim = Simulator(cfg, output_dir=tmp)
        sim_step = []
        names = ["pid", "kalman"] + (["kurl"] if POLICY.exists() else [])
        for name in names:
            # kurl is the onnx controller flying the committed policy
            controller = make_controller("onnx", cfg, POLICY) if name == "kurl" else make_controller(name, cfg)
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
        Row("controller", "interpreter start + import of the onboard process", median(import_s), "s", "<= 1.0"),
        Row("controller", "process start to ready on the bus", median(up_s), "s", "<= 1.0"),
        Row("controller", "resident memory when ready", median(rss_mb), "MiB", "<= 200"),
    ]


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

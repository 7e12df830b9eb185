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
from kurl_msgs.paths import DEFAULT_POLICIES, REPO_ROOT

PY = sys.executable
POLICY = DEFAULT_POLICIES["kurl"]


def lockstep_summary(
    controller: str, episodes: int, extra: tuple[str, ...] = (), tree: Path = REPO_ROOT, steps: int | None = None
) -> dict:
    """summary.json of one lockstep `python -m sim_bridge.hil` run (no tlog, no MAVLink) from `tree` (a checkout
    whose packages `python -m` imports first: another revision's worktree runs its own code with this .venv)."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [PY, "-m", "sim_bridge.hil", "--controller", controller, "--episodes", str(episodes), "--out", tmp,
               "--no-tlog", "--quiet", "--mavlink-out", "none", *extra]  # fmt: skip
        if steps is not None:
            cmd += ["--steps", str(steps)]
        subprocess.run(cmd, cwd=tree, check=True, capture_output=True, text=True, timeout=600)
        return json.loads((Path(tmp) / "summary.json").read_text())


def real_time_factor(summary: dict) -> float:
    return summary["sim_seconds"] / summary["loop_wall_seconds"]


def bench_lockstep(episodes: int, repeats: int) -> list[Row]:
    """`just hil` per controller (the aircraft in its flight process, sim_bridge.flight_process), and kalman with the
    aircraft in the simulator's process (--flight-in-process) beside it: the repeats alternate between the two, so
    the machine's load falls on both alike."""
    rows = []
    controllers = ["kalman", "pid"] + [name for name in ("kurl", "kurl_plus") if DEFAULT_POLICIES[name].exists()]
    runs = [(name, ()) for name in controllers]
    runs.insert(1, ("kalman", ("--flight-in-process",)))
    figures = {run: ([], [], [], []) for run in runs}
    for _ in range(repeats):
        for controller, extra in runs:
            s = lockstep_summary(controller, episodes, extra)
            rtfs, per_episode, waits, busy = figures[(controller, extra)]
            rtfs.append(real_time_factor(s))
            per_episode.append(s["loop_wall_seconds"] / s["episodes"])
            waits.append(s["command_wait_seconds"] / s["steps"])
            busy.append((s["loop_wall_seconds"] - s["command_wait_seconds"]) / s["steps"])
    for (controller, extra), (rtfs, per_episode, waits, busy) in figures.items():
        if extra:
            rows.append(Row("lockstep over Zenoh", f"real-time factor ({controller}, flight in process)", median(rtfs),
                            "x", "", f"--flight-in-process: JSBSim in the simulator's process; median of {repeats}, "
                            "alternating with the runs above"))  # fmt: skip
            continue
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
        rows.append(Row("lockstep over Zenoh", f"per step: simulator working / waiting for the command ({controller})",
                        median(busy) * 1e3, "ms", "",
                        f"waiting {median(waits) * 1e3:.3f} ms: the bus round trip and the decision, less the "
                        "recognizer that overlaps them (summary.json's command_wait_seconds)"))  # fmt: skip
    return rows


def bench_bus_round_trip(messages: int) -> list[Row]:
    """A camera state's payload to another process and back over Zenoh on 127.0.0.1 (benchmarks.bus_echo answers
    it as the onboard process answers with a command, without deciding), received as the simulator receives
    commands (kurl_msgs.bus.Inbox)."""
    import zenoh

    from kurl_msgs.bus import Inbox, zenoh_config
    from kurl_msgs.wire import CameraState
    from sim_bridge.hil import free_port

    endpoint, prefix = f"tcp/127.0.0.1:{free_port()}", "kurl/bench/bus"
    payload = CameraState(7, 700_000, episode=0, zoom=50.0).encode()
    inbox = Inbox()
    with zenoh.open(zenoh_config(endpoint, listen=True)) as session:
        ping = session.declare_publisher(f"{prefix}/ping")
        session.declare_subscriber(f"{prefix}/pong", inbox)
        echo = subprocess.Popen([PY, "-m", "benchmarks.bus_echo", endpoint, prefix], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)  # fmt: skip
        try:
            if echo.stdout.readline().strip() != "ready":
                raise RuntimeError("benchmarks.bus_echo did not start")
            deadline = time.monotonic() + 20.0
            while inbox.get(0.05) is None:  # its subscriber is declared; the routes between us may still be forming
                if time.monotonic() > deadline:
                    raise RuntimeError("no echo over Zenoh within 20 s")
                ping.put(payload)
            inbox.drain()
            times = []
            for _ in range(messages):
                t0 = time.perf_counter()
                ping.put(payload)
                if inbox.get(5.0) is None:
                    raise RuntimeError("an echo was lost")
                times.append(time.perf_counter() - t0)
        finally:
            echo.stdin.close()
            echo.wait(10)
    us = np.array(times) * 1e6
    note = f"{messages} round trips, {len(payload)}-byte payload, tcp on 127.0.0.1, two processes"
    return [Row("full-simulator step", "bus round trip p50 (Zenoh, state out, answer back)", float(np.median(us)), "us",
                "", note),
            Row("full-simulator step", "bus round trip p99", float(np.percentile(us, 99)), "us", "", "")]  # fmt: skip


def bench_fleet(episodes: int, vehicle_counts: tuple[int, ...] = (1, 2, 4)) -> list[Row]:
    """`just hil --vehicles N` through one Zenoh router: the steps every vehicle simulated together per wall-clock
    second, from the first vehicle's step 0 to the last one's last step (fleet.json); and one vehicle on the direct
    peer link, measured the same way, for what the router costs."""
    controller = "kurl" if POLICY.exists() else "kalman"
    rows = []
    for n in (None, *vehicle_counts):
        with tempfile.TemporaryDirectory() as tmp:
            fleet = [] if n is None else ["--vehicles", str(n)]
            subprocess.run([PY, "-m", "sim_bridge.hil", *fleet, "--controller", controller, "--episodes", str(episodes),
                            "--out", tmp, "--no-tlog", "--quiet"],
                           check=True, capture_output=True, text=True, timeout=900)  # fmt: skip
            if n is None:
                s = json.loads((Path(tmp) / "summary.json").read_text())
                wall = s["loop_end_unix_s"] - s["loop_start_unix_s"]
                rate, name = s["steps"] / wall, "aggregate simulated steps/s, 1 vehicle, direct link (no router)"
            else:
                facts = json.loads((Path(tmp) / "fleet.json").read_text())
                wall, rate = facts["wall_seconds"], facts["aggregate_steps_per_s"]
                name = f"aggregate simulated steps/s, {n} vehicle{'s' * (n > 1)}"
        rows.append(
            Row(
                "fleet on one Zenoh router",
                name,
                rate,
                "steps/s",
                "",
                f"{controller}, {episodes} x 400 steps per vehicle, lockstep, {wall:.1f} s",
            )
        )
    return rows


def recorded_payloads(steps: int, seeds: tuple[int, ...] = (3, 5)) -> tuple[list[tuple[bytes, bytes]], list[float]]:
    """Camera and UAV state payloads of full-simulator episodes flown by the kalman controller (a 2 s signal loss at
    step 100 in each), and the simulator's step times."""
    from firmware_sim.controllers import make_controller
    from kurl_msgs.config import load_config
    from sim_bridge.simulator import Simulator

    cfg = load_config().with_overrides(loss={"start_step": 100, "steps": 20})
    payloads, sim_step = [], []
    with tempfile.TemporaryDirectory() as tmp:
        sim = Simulator(cfg, output_dir=tmp)
        for episode, seed in enumerate(seeds):
            sim.reset(seed=seed, episode=episode)
            controller = make_controller("kalman", cfg)
            for k in range(steps):
                camera, uav = sim.camera_state(), sim.uav_state()
                if k == 0:
                    controller.reset(camera, uav)
                payloads.append((camera.encode(), uav.encode()))
                setpoint = controller.step(camera, uav).setpoint
                t0 = time.perf_counter()
                sim.step(setpoint)
                sim_step.append(time.perf_counter() - t0)
    return payloads, sim_step


def replay_decisions(name: str, payloads: list[tuple[bytes, bytes]], repeats: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:  # fmt: skip
    """(decision µs, whole on_camera_state µs, after_command µs, note) of the onboard loop answering the recorded
    payloads, replayed
    `repeats` times, for controller `name` (the policies: the onnx controller with that policy, its Kalman fallback
    observing every frame as it does in flight; kurl_plus's prior is that same filter's command)."""
    from firmware_sim.controllers import make_controller
    from firmware_sim.onboard import OnboardController
    from firmware_sim.settings import resolve_controller
    from kurl_msgs.config import load_config

    cfg = load_config()
    kind, policy = resolve_controller(name, None)  # the policies: the onnx controller with their committed file
    controller = make_controller(kind, cfg, policy)
    note = f"Kalman fallback warm; ONNX Runtime {controller.session_description}" if policy else ""
    onboard = OnboardController(cfg, controller)
    decision, whole, after = [], [], []
    now = 0.0
    for _ in range(repeats):
        for camera, uav in payloads:  # every episode starts with EPISODE_START: the replay resets as a flight does
            now += cfg.time.control_period_s
            onboard.on_uav_state(uav)
            t0 = time.perf_counter()
            command = onboard.on_camera_state(camera, now=now)
            whole.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            onboard.after_command()  # as the onboard loop does once the command is out
            after.append(time.perf_counter() - t0)
            if command is None or onboard.counters.controller_faults:
                raise RuntimeError(f"{name}: the replay was refused or faulted ({onboard.last_rejection})")
            decision.append(onboard.last_decision_us)
    return np.array(decision), np.array(whole) * 1e6, np.array(after) * 1e6, note


def bench_decision_time(steps: int, repeats: int = 3) -> list[Row]:
    """The onboard decision (OnboardController.last_decision_us) and the loop's whole cost per camera state, on
    recorded full-simulator states replayed through OnboardController.on_camera_state."""
    payloads, sim_step = recorded_payloads(steps)
    rows = []
    names = ["pid", "kalman"] + [n for n in ("kurl", "kurl_nosrm", "kurl_plus") if DEFAULT_POLICIES[n].exists()]
    for name in names:
        decision, whole, after, note = replay_decisions(name, payloads, repeats)
        gated = name != "pid"
        span = f"{len(decision)} states"
        rows += [
            Row("controller", f"decision time p50 ({name})", float(np.percentile(decision, 50)), "us",
                "<= 100" if gated else "", f"{span}; {note}" if note else span),
            Row("controller", f"decision time p99 ({name})", float(np.percentile(decision, 99)), "us",
                "<= 250" if gated else ""),
            Row("controller", f"camera state to command p50 ({name})", float(np.percentile(whole, 50)), "us", "",
                "decode, step gate, decision, clamp, command"),
        ]  # fmt: skip
        if DEFAULT_POLICIES.get(name):
            rows.append(
                Row(
                    "controller",
                    f"after the command p50 ({name})",
                    float(np.percentile(after, 50)),
                    "us",
                    "",
                    "the Kalman fallback fusing the frame once the command is out, where the policy does not "
                    "read it (not kurl_plus: its prior is the filter's command)",
                )
            )
    rows.append(Row("simulator", "full-simulator step p50 (JSBSim 12 substeps, plant, camera, recognizer)",
                    float(np.percentile(np.array(sim_step) * 1e6, 50)), "us"))  # fmt: skip
    return rows


def orbit_frames(n: int, steps: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """BatchKalman.step's inputs for n UAVs on the standoff orbit around vehicles driving straight, the gimbal on
    the line of sight (0.02° noise) at zooms from 50x to 400x, the target lost in 5 % of frames."""
    from kurl_msgs import geometry as geo
    from kurl_msgs.config import load_config

    cfg = load_config()
    cam, period = cfg.camera, cfg.time.control_period_s
    rng = np.random.default_rng(seed)
    heading, speed = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 20, n)
    velocity = np.stack([speed * np.cos(heading), speed * np.sin(heading), np.zeros(n)], 1)
    phase, radius = rng.uniform(0, 2 * np.pi, n), cfg.uav.standoff_radius_m
    rate, airspeed = cfg.uav.airspeed_mps / radius, cfg.uav.airspeed_mps
    zoom = rng.uniform(50.0, cam.zoom_max, n)
    frames = []
    for k in range(steps):
        t = k * period
        target = velocity * t
        angle = phase + rate * t
        uav = target + np.stack(
            [radius * np.cos(angle), radius * np.sin(angle), np.full(n, -cfg.uav.altitude_agl_m)], 1
        )
        uav_vel = velocity + airspeed * np.stack([-np.sin(angle), np.cos(angle), np.zeros(n)], 1)
        att = np.stack([np.full(n, np.arctan2(airspeed * rate, 9.81)), np.zeros(n),
                        np.arctan2(uav_vel[:, 1], uav_vel[:, 0])], 1)  # fmt: skip
        camera_pos = geo.camera_position(uav, geo.euler_to_matrix(att[:, 0], att[:, 1], att[:, 2]), cam)
        pitch, yaw = geo.look_angles(target - camera_pos)
        gimbal = np.stack([pitch + rng.normal(0, 0.02, n), yaw + rng.normal(0, 0.02, n), np.zeros(n), zoom], 1)
        rotation = geo.camera_to_world(gimbal[:, 0], gimbal[:, 1], gimbal[:, 2])
        offset, _, visible = geo.target_in_image(target, heading, camera_pos, rotation, zoom, cam)
        frames.append(
            {
                "gimbal": gimbal,
                "target_valid": visible & (rng.random(n) > 0.05),
                "offset_px": offset,
                "sim_time_us": round(t * 1e6),
                "uav_pos": uav,
                "uav_vel": uav_vel,
                "uav_att": att,
                "uav_agl": np.full(n, cfg.uav.altitude_agl_m),
                "uav_present": np.ones(n, dtype=bool),
            }
        )
    return frames


def batch_kalman_step_s(n: int, steps: int) -> float:
    """Median wall time of one BatchKalman.step over n environments (orbit_frames; the first 5 steps not counted)."""
    from kurl_msgs.config import load_config
    from policy_export.kalman_batch import BatchKalman

    frames = orbit_frames(n, steps + 5)
    kalman = BatchKalman(load_config(), n)
    kalman.reset(np.ones(n, dtype=bool), frames[0]["gimbal"])
    times = []
    for frame in frames:
        t0 = time.perf_counter()
        kalman.step(**frame)
        times.append(time.perf_counter() - t0)
    return median(times[5:])


def bench_batch_kalman(steps: int) -> list[Row]:
    rows = []
    for n, target in ((512, ""), (4096, "<= 2")):
        rows.append(
            Row(
                "controller",
                f"batched Kalman-PID step, N = {n}",
                batch_kalman_step_s(n, steps) * 1e3,
                "ms",
                target,
                f"policy_export.kalman_batch, median of {steps} steps; the world model's step is ~2 ms",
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

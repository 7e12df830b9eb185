"""The camera payload's cost: its tracker per frame while tracking and while searching, and where one full-simulator
step goes (flight, gimbal plant, tracker with its render, recognizer), measured in-process on the same machine."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable

import numpy as np

from benchmarks.table import Row, median
from kurl_msgs import geometry as geo
from kurl_msgs.config import load_config
from sim_bridge.camera import Camera
from sim_bridge.render import standoff_view
from sim_bridge.simulator import Simulator
from sim_bridge.tracker import CameraTracker

SECTION = "camera tracker"


def _timed(fn: Callable[[], object], repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def bench_tracker(frames: int) -> list[Row]:
    """The tracker's time per frame (its render of the gate included) on a still scene, once tracking, and on the
    first frames of a search after a 20-frame loss."""
    cfg = load_config()
    cam = cfg.camera
    camera = Camera(cam)
    rows = []
    rng = np.random.default_rng(0)
    for zoom in (50.0, 150.0, 400.0):
        view = standoff_view(cfg, zoom)
        pitch, yaw = geo.look_angles((view.target_pos - view.camera_pos)[None])
        gimbal = np.array([pitch[0], yaw[0], 0.0, zoom])
        tracker = CameraTracker(cam)
        tracker.designate(gimbal)

        def frame(view=view, tracker=tracker, gimbal=gimbal) -> None:
            camera.expose(view, tuple(int(v) for v in rng.integers(0, 1024, 2)))
            tracker.process(camera.capture, gimbal)

        for _ in range(20):  # settle the gate on the target
            frame()
        tracking = _timed(frame, frames)
        state = tracker.state
        searching = []
        for _ in range(3):
            for _ in range(20):
                tracker.process(None, gimbal)  # the signal is lost: no frames
            searching += _timed(frame, 1)
        rows.append(Row(SECTION, f"per frame, tracking at {zoom:.0f}x", median(tracking) * 1e3, "ms", "",
                        f"state {state.name.lower()}, median of {frames}"))  # fmt: skip
        rows.append(Row(SECTION, f"per frame, first search frame at {zoom:.0f}x", median(searching) * 1e3, "ms", "",
                        "after 20 frames without video: the gate grown, read at a coarser binning"))  # fmt: skip
    return rows


def bench_step_breakdown(steps: int) -> list[Row]:
    """One full-simulator step, in-process with the Kalman controller deciding, split into its parts."""
    from firmware_sim.controllers import KalmanController

    cfg = load_config()
    with tempfile.TemporaryDirectory() as tmp:
        sim = Simulator(cfg, output_dir=tmp)
        parts: dict[str, list[float]] = {"flight (JSBSim, 12 physics steps)": [], "gimbal plant": [],
                                         "tracker and its render": [], "recognizer": []}  # fmt: skip

        def timed(name: str, fn: Callable) -> Callable:
            def call(*args, **kwargs):
                t0 = time.perf_counter()
                out = fn(*args, **kwargs)
                parts[name].append(time.perf_counter() - t0)
                return out

            return call

        sim.uav.step = timed("flight (JSBSim, 12 physics steps)", sim.uav.step)
        sim.plant.step = timed("gimbal plant", sim.plant.step)
        sim.tracker.process = timed("tracker and its render", sim.tracker.process)
        sim.tracker.recognize = timed("recognizer", sim.tracker.recognize)
        controller = KalmanController(cfg)
        step_s: list[float] = []
        sim.reset(seed=1)
        for _ in range(2):  # the first episode pays the textures' construction
            for v in parts.values():
                v.clear()
            step_s.clear()
            sim.reset(seed=1)
            controller.reset(sim.camera_state(), sim.uav_state())
            for _ in range(steps):
                decision = controller.step(sim.camera_state(), sim.uav_state())
                t0 = time.perf_counter()
                sim.prefetch()
                sim.step(decision.setpoint)
                step_s.append(time.perf_counter() - t0)
    rows = [Row("full-simulator step", "simulator step (all of it)", median(step_s) * 1e3, "ms", "",
                f"median of {steps} steps with the kalman controller, in-process")]  # fmt: skip
    rows += [
        Row("full-simulator step", name, median(v) * 1e3, "ms", "", "median per step") for name, v in parts.items()
    ]
    return rows

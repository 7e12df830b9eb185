"""The Kalman controller on Python floats (firmware_sim.controllers.kalman) does what the numpy one did.

The oracle is the previous implementation, kept verbatim in tests/kalman_reference.py. Both fly side by side over
long randomised sequences: a closed loop (tests.test_controllers.OrbitWorld, the gimbal following the oracle's
commands) with signal losses short and long (past the 10 s coast limit), outliers the gate must reject (and runs
of them that restart the track), UAV states missing for stretches, resets, the policy-fallback pattern (observe
only, then reset_pointing and command), repeated and late frame times, a camera looking above the horizon and
zooms at the ends of the range; and frames drawn uniformly over the whole wire range. At every step the
setpoints, the tracking state, the CLE and the filters' states must agree to TOLERANCE.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Iterator

import numpy as np
import pytest

from firmware_sim.controllers.kalman import KalmanController, KalmanTuning
from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.geometry import wrap_deg
from kurl_msgs.wire import CameraFlags, CameraState, UavState
from tests import kalman_reference as reference
from tests.test_controllers import OrbitWorld

TOLERANCE = 1e-6  # deg, zoom units, px and m


@pytest.fixture(scope="module")
def cfg() -> KurlConfig:
    return load_config()


class Divergence:
    """The largest differences seen between the two controllers, by quantity."""

    def __init__(self) -> None:
        self.worst: dict[str, float] = {}
        self.steps = 0
        self.commanded = 0
        self.events: Counter[str] = Counter()  # what the sequence exercised, from the reference's point of view

    def note(self, name: str, value: float) -> None:
        self.worst[name] = max(self.worst.get(name, 0.0), float(value))

    def compare(self, k: int, new: KalmanController, old: reference.KalmanController) -> None:
        for name in ("ground", "los"):
            f_new, f_old = getattr(new, name), getattr(old, name)
            assert f_new.initialised == f_old.initialised, f"step {k}: {name} filter initialised differs"
            assert f_new.rejections == f_old.rejections, f"step {k}: {name} rejections differ"
            if f_new.initialised:
                delta = f_new.x - f_old.x
                if name == "los":
                    delta[1] = wrap_deg(delta[1])
                self.note(f"{name}.x", np.max(np.abs(delta)))
                self.note(f"{name}.P (relative)", np.max(np.abs(f_new.covariance - f_old.P)) / np.max(np.abs(f_old.P)))
        assert new.rejected == old.rejected, f"step {k}: rejected counts differ"
        self.note("coast_s", abs(new.coast_s - old.coast_s))

    def compare_decisions(self, k: int, new, old, new_mode: str, old_mode: str) -> None:
        self.commanded += 1
        self.events[f"mode {old_mode}"] += 1
        assert new_mode == old_mode, f"step {k}: mode {new_mode} != {old_mode}"
        assert new.tracking == old.tracking, f"step {k}: tracking differs"
        assert (new.cle_px is None) == (old.cle_px is None), f"step {k}: CLE presence differs"
        if new.cle_px is not None:
            self.note("cle_px", abs(new.cle_px - old.cle_px))
        delta = np.asarray(new.setpoint, dtype=np.float64) - old.setpoint
        delta[1] = wrap_deg(delta[1])
        for axis, d in zip(("pitch", "yaw", "roll", "zoom"), np.abs(delta)):
            self.note(f"setpoint.{axis}", d)

    def check(self, label: str) -> None:
        print(f"\n{label}: {self.steps} steps, {self.commanded} commanded; worst differences:")
        for name, value in sorted(self.worst.items()):
            print(f"  {name:22s} {value:.3e}")
        bad = {n: v for n, v in self.worst.items() if v > TOLERANCE}
        assert not bad, f"{label}: differences beyond {TOLERANCE}: {bad}"


@dataclasses.dataclass
class Windows:
    """Random runs of an event: `start_p` per step, lengths from (low, high, weight) ranges."""

    start_p: float
    lengths: tuple[tuple[int, int, float], ...]
    left: int = 0

    def active(self, rng: np.random.Generator) -> bool:
        if self.left <= 0 and rng.random() < self.start_p:
            weights = np.array([w for _, _, w in self.lengths])
            low, high, _ = self.lengths[rng.choice(len(self.lengths), p=weights / weights.sum())]
            self.left = int(rng.integers(low, high + 1))
        self.left -= 1
        return self.left >= 0


def random_world(cfg: KurlConfig, rng: np.random.Generator) -> OrbitWorld:
    return OrbitWorld(
        cfg, seed=int(rng.integers(1 << 30)), target_speed_mps=rng.uniform(0.0, 20.0),
        target_heading_deg=rng.uniform(0.0, 360.0), turn_rate_deg_s=rng.uniform(-8.0, 8.0),
        radius_m=rng.uniform(1200.0, 1600.0), altitude_m=rng.uniform(200.0, 400.0),
        uav_speed_mps=rng.uniform(35.0, 55.0), pixel_noise_px=rng.uniform(0.3, 3.0),
        gimbal_offset_deg=(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)),
    )  # fmt: skip


def closed_loop_frames(cfg: KurlConfig, seed: int, steps: int) -> Iterator[tuple]:
    """(camera_state, uav_state | None, event) per step; send the setpoint the world's gimbal follows.

    event: "reset" (both controllers restart), "observe" (the policy commands: observe only), "command"."""
    rng = np.random.default_rng(seed)
    world = random_world(cfg, rng)
    loss = Windows(0.02, ((1, 5, 0.6), (10, 40, 0.3), (105, 140, 0.1)))
    no_uav = Windows(0.015, ((1, 60, 1.0),))
    outliers = Windows(0.03, ((1, 1, 0.6), (3, 5, 0.4)))
    policy = Windows(0.01, ((1, 30, 1.0),))
    clock_us = 0
    for k in range(steps):
        state = world.camera_state(lost=loss.active(rng))
        changes: dict = {"sim_time_us": clock_us}
        if state.target_valid and outliers.active(rng):
            jump = rng.uniform(80.0, 400.0) * np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)])
            changes.update(target_x_px=state.target_x_px + jump[0], target_y_px=state.target_y_px + jump[1])
        u = rng.random()
        if u < 0.01:
            changes["pitch_deg"] = rng.uniform(1.0, 25.0)  # looking above the horizon: no ground fix
        elif u < 0.02:
            changes["zoom"] = float(rng.choice([cfg.camera.zoom_min, cfg.camera.search_zoom, cfg.camera.zoom_max]))
        state = dataclasses.replace(state, **changes)
        uav = None if no_uav.active(rng) else dataclasses.replace(world.uav_state(), sim_time_us=clock_us)
        event = "reset" if k == 0 or rng.random() < 0.01 else "observe" if policy.active(rng) else "command"
        setpoint = yield state, uav, event
        if setpoint is None:  # the policy's move: a small random step from where the gimbal is
            setpoint = world.gimbal + rng.normal(0.0, 0.05, 4) * np.array([1.0, 1.0, 0.0, 20.0])
        world.advance(setpoint)
        u = rng.random()
        clock_us += 0 if u < 0.02 else 250_000 if u < 0.04 else 100_000  # repeated and late frames


def uniform_frames(cfg: KurlConfig, seed: int, steps: int) -> Iterator[tuple]:
    """Frames drawn over the whole range the wire admits for a gimbal within its limits, and UAV states anywhere."""
    rng = np.random.default_rng(seed)
    g, c = cfg.gimbal, cfg.camera
    for k in range(steps):
        t_us = k * 100_000
        state = CameraState(
            step_id=k, sim_time_us=t_us, flags=int(CameraFlags.TARGET_VALID) if rng.random() < 0.7 else 0,
            pitch_deg=float(rng.uniform(*g.pitch_limits_deg)), yaw_deg=float(rng.uniform(-180, 180)),
            roll_deg=float(rng.uniform(*g.roll_limits_deg)), zoom=float(rng.uniform(c.zoom_min, c.zoom_max)),
            target_x_px=float(rng.uniform(-1, 1) * c.image_width_px / 2),
            target_y_px=float(rng.uniform(-1, 1) * c.image_height_px / 2), target_area_px=float(rng.uniform(0, 500)),
        )  # fmt: skip
        uav = None if rng.random() < 0.2 else UavState(
            step_id=k, sim_time_us=t_us, north_m=float(rng.uniform(-3000, 3000)),
            east_m=float(rng.uniform(-3000, 3000)), down_m=float(rng.uniform(-600, -100)),
            vn_mps=float(rng.normal(0, 30)), ve_mps=float(rng.normal(0, 30)), vd_mps=float(rng.normal(0, 2)),
            roll_rad=float(rng.uniform(-0.6, 0.6)), pitch_rad=float(rng.uniform(-0.3, 0.3)),
            yaw_rad=float(rng.uniform(-math.pi, math.pi)), airspeed_mps=45.0, alt_agl_m=float(rng.uniform(50, 600)),
        )  # fmt: skip
        yield state, uav, "reset" if k == 0 or rng.random() < 0.02 else "command"


def fly_side_by_side(cfg: KurlConfig, frames: Iterator[tuple]) -> Divergence:
    # without the allowance for a manoeuvre over the ground filter's blind stretches, which the reference lacks
    new, old = KalmanController(cfg, KalmanTuning(ground_gap_allowance=False)), reference.KalmanController(cfg)
    seen = Divergence()
    was_observing = False
    setpoint = None
    k = 0
    try:
        state, uav, event = next(frames)
        while True:
            if event == "reset":
                new.reset(state, uav)
                old.reset(state, uav)
            had_track, rejected = old.los.initialised, old.rejected
            new.observe(state, uav)
            old.observe(state, uav)
            seen.compare(k, new, old)
            seen.events["gated out"] += old.rejected - rejected
            seen.events["track dropped after the coast limit"] += had_track and not old.los.initialised
            seen.events["track restarted by rejections"] += (
                state.target_valid and old.rejected == rejected and old.los.P[2, 2] == 3.0**2 and had_track
            )
            seen.events["no ground fix (looking up)"] += state.target_valid and uav is not None and state.pitch_deg > 0
            seen.events["zoom at a limit"] += state.zoom in (cfg.camera.zoom_min, cfg.camera.zoom_max)
            seen.events["no uav state"] += uav is None
            if event == "observe":
                setpoint, was_observing = None, True
            else:
                if was_observing:  # the fallback takes over from the policy: its loop restarts from the gimbal
                    seen.events["fallback takes over"] += 1
                    new.reset_pointing(state)
                    old.reset_pointing(state)
                    was_observing = False
                d_new, d_old = new.command(state, uav), old.command(state, uav)
                seen.compare_decisions(k, d_new, d_old, new.mode, old.mode)
                assert np.allclose(new.los_rate_deg_s, old.los_rate_deg_s, rtol=0, atol=TOLERANCE)
                setpoint = d_old.setpoint
            seen.steps += 1
            k += 1
            state, uav, event = frames.send(setpoint)
    except StopIteration:
        pass
    return seen


def test_closed_loop_sequences_agree_with_the_reference(cfg: KurlConfig) -> None:
    exercised: Counter[str] = Counter()
    for seed in range(8):
        seen = fly_side_by_side(cfg, closed_loop_frames(cfg, seed, steps=500))
        seen.check(f"closed loop, seed {seed}")
        exercised += seen.events
    print(dict(exercised))
    # the sequences did exercise what they are meant to
    assert exercised["mode ground"] > 1000 and exercised["mode image"] > 100 and exercised["mode none"] > 20
    assert exercised["gated out"] > 30 and exercised["track restarted by rejections"] > 3
    assert exercised["track dropped after the coast limit"] > 0 and exercised["fallback takes over"] > 10
    assert exercised["no ground fix (looking up)"] > 5 and exercised["zoom at a limit"] > 20


def test_uniformly_random_frames_agree_with_the_reference(cfg: KurlConfig) -> None:
    seen = fly_side_by_side(cfg, uniform_frames(cfg, seed=21, steps=1500))
    seen.check("uniform frames")

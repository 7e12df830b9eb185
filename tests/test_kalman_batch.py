"""The batched Kalman-PID (policy_export.kalman_batch) is N onboard KalmanControllers, step by step.

64 environments fly independent randomised sequences (tests.test_kalman_equivalence: closed loops with losses,
outliers, missing UAV states, a camera looking up, zoom limits, repeated and late frames; and frames drawn over the
whole wire range), some of them reset mid-run; each has its own KalmanController, and one BatchKalman steps all.
At every step setpoints, tracking states, modes, the filters and the predicted aim must agree to TOLERANCE.
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.controllers.kalman import KalmanController
from kurl_msgs.config import KurlConfig, load_config
from kurl_msgs.geometry import wrap_deg
from kurl_msgs.wire import CameraState, UavState
from policy_export.kalman_batch import MODE_NAMES, MODE_NONE, BatchKalman
from tests.test_kalman_equivalence import closed_loop_frames, uniform_frames

TOLERANCE = 1e-6  # deg, zoom units, m
N = 64
STEPS = 200


@pytest.fixture(scope="module")
def cfg() -> KurlConfig:
    return load_config()


def batch_inputs(frames: list[tuple[CameraState, UavState | None]]) -> dict[str, np.ndarray]:
    """The arrays BatchKalman.step reads, from what each environment's onboard controller reads."""
    n = len(frames)
    out = {"gimbal": np.zeros((n, 4)), "target_valid": np.zeros(n, dtype=bool), "offset_px": np.zeros((n, 2)),
           "sim_time_us": np.zeros(n, dtype=np.int64), "uav_pos": np.zeros((n, 3)), "uav_vel": np.zeros((n, 3)),
           "uav_att": np.zeros((n, 3)), "uav_agl": np.zeros(n), "uav_present": np.zeros(n, dtype=bool)}  # fmt: skip
    for i, (c, u) in enumerate(frames):
        out["gimbal"][i] = c.pitch_deg, c.yaw_deg, c.roll_deg, c.zoom
        out["target_valid"][i] = c.target_valid
        out["offset_px"][i] = c.target_x_px, c.target_y_px
        out["sim_time_us"][i] = c.sim_time_us
        if u is not None:
            out["uav_pos"][i] = u.north_m, u.east_m, u.down_m
            out["uav_vel"][i] = u.vn_mps, u.ve_mps, u.vd_mps
            out["uav_att"][i] = u.roll_rad, u.pitch_rad, u.yaw_rad
            out["uav_agl"][i] = u.alt_agl_m
            out["uav_present"][i] = True
    return out


def wrapped_gap(a: np.ndarray, b: np.ndarray, yaw_column: int | None) -> float:
    gap = np.asarray(a, dtype=np.float64) - b
    if yaw_column is not None:
        gap[..., yaw_column] = wrap_deg(gap[..., yaw_column])
    return float(np.max(np.abs(gap), initial=0.0))


def test_batch_is_n_onboard_controllers(cfg: KurlConfig) -> None:
    streams = [closed_loop_frames(cfg, seed=100 + i, steps=STEPS) if i < 48 else uniform_frames(cfg, 200 + i, STEPS)
               for i in range(N)]  # fmt: skip
    scalar = [KalmanController(cfg) for _ in range(N)]
    batch = BatchKalman(cfg, N)
    worst: dict[str, float] = {}
    resets, modes, returns = 0, set(), 0
    blind = np.zeros(N, dtype=bool)  # the target was reported without a UAV state since the last one
    current = [next(s) for s in streams]
    for k in range(STEPS):
        frames = [(c, u) for c, u, _ in current]
        inputs = batch_inputs(frames)
        reset = np.array([event == "reset" for _, _, event in current])
        for i in np.flatnonzero(reset):
            scalar[i].reset(*frames[i])
        batch.reset(reset, inputs["gimbal"])
        out = batch.step(**inputs)
        decisions = [ctrl.step(c, u) for ctrl, (c, u) in zip(scalar, frames)]
        resets += int(reset[1:].sum()) if k else 0
        seen_with_uav = inputs["target_valid"] & inputs["uav_present"] & ~reset
        returns += int(np.sum(blind & seen_with_uav))  # the ground filter's allowance for a blind stretch applies
        blind = np.where(reset | seen_with_uav, False, blind | (inputs["target_valid"] & ~inputs["uav_present"]))
        modes |= set(out.mode.tolist())

        assert [MODE_NAMES[m] for m in out.mode] == [ctrl.mode for ctrl in scalar], f"step {k}: modes differ"
        assert out.tracking.tolist() == [int(d.tracking) for d in decisions], f"step {k}: tracking differs"
        gaps = {
            "setpoint": wrapped_gap(out.setpoint, np.array([d.setpoint for d in decisions]), 1),
            "los_rate_deg_s": wrapped_gap(batch.los_rate_deg_s.T, np.array([c.los_rate_deg_s for c in scalar]), None),
            "coast_s": wrapped_gap(batch.coast_s, np.array([c.coast_s for c in scalar]), None),
        }
        assert batch.rejected.tolist() == [c.rejected for c in scalar], f"step {k}: rejection counts differ"
        for name in ("ground", "los"):
            filters = [getattr(c, name) for c in scalar]
            f = getattr(batch, name)
            assert f.initialised.tolist() == [s.initialised for s in filters], f"step {k}: {name} tracks differ"
            assert f.rejections.tolist() == [s.rejections for s in filters]
            live = f.initialised
            if live.any():
                want = np.array([s.x for s in filters])[live]
                gaps[f"{name}.x"] = wrapped_gap(f.x.T[live], want, 1 if name == "los" else None)
        aiming = out.mode != MODE_NONE
        want_aim = np.array([c._aim(u).lead_deg if a else d.setpoint[:2]
                             for c, (_, u), a, d in zip(scalar, frames, aiming, decisions)])  # fmt: skip
        gaps["aim_deg"] = wrapped_gap(out.aim_deg, want_aim, 1)
        assert np.all(out.sigma_tan[aiming] >= batch.k.pointing_sigma_rad) and np.all(out.sigma_tan[~aiming] == 0)
        for name, gap in gaps.items():
            worst[name] = max(worst.get(name, 0.0), gap)
        bad = {n: g for n, g in gaps.items() if g > TOLERANCE}
        assert not bad, f"step {k}: batch and onboard controllers differ beyond {TOLERANCE}: {bad}"
        current = [s.send(d.setpoint) for s, d in zip(streams, decisions)] if k + 1 < STEPS else []
    print(f"\n{N} environments x {STEPS} steps, {resets} resets mid-run, {returns} UAV states back after a gap; "
          "worst differences:",
          {n: f"{g:.1e}" for n, g in worst.items()})  # fmt: skip
    # environments were reset mid-run, every mode was flown, and UAV states came back after stretches without them
    assert resets > 10 and modes == {0, 1, 2} and returns > 20, (resets, modes, returns)

"""The physical limit of the tracking figures, for the tables: the camera pointed at the true target and zoomed at
the plant's full rate to the zoom that maximises p̄ (the longest focal length: the recognizer's p̄ rises with pixels on
target, and pointing at the truth keeps the blur of the line of sight's motion away).

It is a bound, not a method: it reads the truth (where the target's centre will be at the next frame, the vibration
the encoders miss) and the plant's own dynamics (it commands the setpoint that brings a first-order axis onto that
line of sight within the period), runs on the simulator's side without any controller (the full simulator's process,
and the world model's evaluation), and the evaluation labels its rows as the limit. The camera's tracker still reports
as usual, so every tracking figure is scored the same way as a method's.
"""

from __future__ import annotations

import math

import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig
from sim_bridge.simulator import Simulator


def bound_setpoint(gimbal: np.ndarray, pitch_deg: np.ndarray, yaw_deg: np.ndarray, cfg: KurlConfig) -> np.ndarray:
    """Setpoints [N, 4] that bring gimbals at `gimbal` [N, 4] onto the line of sight (pitch, yaw [N]) within one
    period: a first-order axis closes 1 − e^(−T/τ) of the gap, so the command overshoots by what it will not close;
    the zoom at its maximum."""
    gimbal = np.asarray(gimbal, dtype=np.float64)
    period, tau = cfg.time.control_period_s, cfg.gimbal.time_constant_s
    gain = [1.0 - math.exp(-period / t) if t > 0 else 1.0 for t in tau[:2]]
    out = np.zeros_like(gimbal)
    out[:, 0] = gimbal[:, 0] + (np.asarray(pitch_deg) - gimbal[:, 0]) / gain[0]
    out[:, 1] = gimbal[:, 1] + geo.wrap_deg(np.asarray(yaw_deg) - gimbal[:, 1]) / gain[1]
    out[:, 3] = cfg.camera.zoom_max
    return out


def truth_pointing(sim: Simulator, knows_vibration: bool = True) -> np.ndarray:
    """The setpoint [4] of the bound for the full simulator's next period; without `knows_vibration`, the line of sight
    as the encoders see it (the vibration left in: the bound of a controller that knew only the target exactly)."""
    pitch, yaw = sim.next_line_of_sight(knows_vibration)
    return bound_setpoint(sim.truth.gimbal_state[None], np.array([pitch]), np.array([yaw]), sim.cfg)[0]

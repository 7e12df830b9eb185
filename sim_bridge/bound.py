"""The physical limit of the tracking figures, for the tables: the simulator itself points the camera at the true
target and zooms at the plant's full rate to the zoom that maximises p̄ (the longest focal length: the recognizer's p̄
rises with pixels on target, and pointing at the truth keeps the blur of the line of sight's motion away).

It is a bound, not a method: it reads the truth (where the target's centre will be at the next frame, the vibration
the encoders miss) and the plant's own dynamics (it commands the setpoint that brings a first-order axis onto that
line of sight within the period), runs inside the simulator process without any controller, and the evaluation labels
its rows as the limit. The camera's tracker still reports as usual, so every tracking figure is scored the same way as
a method's.
"""

from __future__ import annotations

import math

import numpy as np

from kurl_msgs import geometry as geo
from sim_bridge.simulator import Simulator


def truth_pointing(sim: Simulator) -> np.ndarray:
    """The setpoint [4] of the bound for the simulator's next period."""
    pitch, yaw = sim.next_line_of_sight()
    gimbal = sim.truth.gimbal_state
    period, tau = sim.cfg.time.control_period_s, sim.cfg.gimbal.time_constant_s
    # a first-order axis closes 1 − e^(−T/τ) of the gap in a period: command past the goal by what it will not close
    gain = [1.0 - math.exp(-period / t) if t > 0 else 1.0 for t in tau[:2]]
    pitch_cmd = gimbal[0] + (pitch - gimbal[0]) / gain[0]
    yaw_cmd = gimbal[1] + float(geo.wrap_deg(yaw - gimbal[1])) / gain[1]
    return np.array([pitch_cmd, yaw_cmd, 0.0, sim.cfg.camera.zoom_max])

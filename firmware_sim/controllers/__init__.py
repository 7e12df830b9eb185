"""The onboard controllers: the paper's PID baseline, the Kalman-predictive baseline and the ONNX policy.

Each is driven once per control period through `Controller.reset` / `Controller.step` and returns a
`Decision` with the setpoint it wants; the onboard loop (firmware_sim.onboard) holds it to the gimbal's limits.
Imports numpy, onnxruntime and kurl_msgs only.
"""

from __future__ import annotations

from pathlib import Path

from firmware_sim.controllers.base import Controller, Decision, TargetEstimator
from firmware_sim.controllers.kalman import KalmanController, KalmanTuning
from firmware_sim.controllers.onnx_policy import ModelError, OnnxPolicyController
from firmware_sim.controllers.pid import PidController, PidGains
from kurl_msgs.config import KurlConfig

CONTROLLER_NAMES = ("pid", "kalman", "onnx")

__all__ = [
    "CONTROLLER_NAMES",
    "Controller",
    "Decision",
    "KalmanController",
    "KalmanTuning",
    "ModelError",
    "OnnxPolicyController",
    "PidController",
    "PidGains",
    "TargetEstimator",
    "make_controller",
]


def make_controller(name: str, cfg: KurlConfig, model_path: str | Path | None = None) -> Controller:
    """The controller called `name` ("pid" | "kalman" | "onnx"); "onnx" needs the policy file's path."""
    if name == "pid":
        return PidController(cfg)
    if name == "kalman":
        return KalmanController(cfg)
    if name == "onnx":
        if model_path is None:
            raise ModelError("the onnx controller needs a policy file (model_path)")
        return OnnxPolicyController(cfg, model_path)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}")

"""Detection models for the world model's tests: one of known output (to check the tracker logic by hand) and one
fitted on frames the real camera tracker labelled (built once per test session: rendering takes a while)."""

from __future__ import annotations

import functools

import numpy as np

from kurl_msgs.config import load_config
from policy_export.detection import FEATURE_NAMES, OUTCOMES, DetectionNumpy, DetectionTrainConfig

EXACT_REPORT = {"area_coef": [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "area_sigma": [0.0, 0.0], "centroid_offset_m": [0.0, 0.0],
                "centroid_sigma_m": [0.0, 0.0], "hold_coef": [-50.0, 0.0]}  # fmt: skip
FITTED_SAMPLES = 3000


def known_outcomes(p_vehicle: float, p_other: float = 0.0, holds: bool = False) -> DetectionNumpy:
    """Every frame whose gate holds the vehicle: P(vehicle) = p_vehicle, P(something else) = p_other; the report is
    the geometric centroid and four-point area; a track on something else finds it again in its gate (`holds`) or
    never."""
    p = np.array([p_vehicle, p_other, 1.0 - p_vehicle - p_other])
    first = np.zeros((1, len(FEATURE_NAMES) + 1))
    first[0, -1] = 1.0  # one unit that is always 1: the network's output is its last layer's bias
    report = EXACT_REPORT | {"hold_coef": [50.0 if holds else -50.0, 0.0]}
    return DetectionNumpy([first, np.ones((1, 1)), np.log(np.maximum(p, 1e-12))[:OUTCOMES, None]], report)


@functools.cache
def detection_data() -> dict[str, np.ndarray]:
    """FITTED_SAMPLES frames the real tracker labelled (policy_export.detection_dataset)."""
    from policy_export.detection_dataset import make_detection_dataset

    return make_detection_dataset(FITTED_SAMPLES, load_config(), np.random.default_rng(2024))


@functools.cache
def fitted_detection() -> tuple[DetectionNumpy, dict]:
    """A detection model fitted on detection_data(), and its metrics."""
    from policy_export.detection import train_detection_model

    return train_detection_model(detection_data(), load_config(), DetectionTrainConfig(), seed=0)

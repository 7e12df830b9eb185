"""The constant-velocity Kalman filter of the Kalman controller: its algebra, and the filter of one target.

x = [p0, p1, v0, v1] (a 2-D position and its velocity), white-noise acceleration, position measurements. The
covariance is kept as its 10 distinct entries (p00 p01 p02 p03 p11 p12 p13 p22 p23 p33): the 4×4 and 2×2 algebra is
written out in closed form. The functions are plain arithmetic, so they take floats (the onboard filter below, where
numpy's cost per call would be many times the arithmetic) or equally shaped arrays, element-wise (the batch of
policy_export.kalman_batch): one implementation for both.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from kurl_msgs.geometry import wrap_180

Num = Any  # a float, or an array of a batch
Cov2 = tuple[Num, Num, Num]  # a symmetric 2×2 covariance as (c00, c01, c11)
State = tuple[Num, Num, Num, Num]
Cov4 = tuple[Num, Num, Num, Num, Num, Num, Num, Num, Num, Num]
Gain = tuple[tuple[Num, Num], tuple[Num, Num], tuple[Num, Num], tuple[Num, Num]]


def predict_moments(state: State, cov: Cov4, dt: Num, q: float) -> tuple[State, Cov4]:
    """(F·x, F·P·Fᵀ + Q) for F = [[I, dt·I], [0, I]] and piecewise-constant white acceleration of variance q:
    per axis Q = q·[[dt⁴/4, dt³/2], [dt³/2, dt²]]. Positions are not wrapped."""
    x0, x1, x2, x3 = state
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = cov
    q00, q02, q22 = q * dt**4 / 4.0, q * dt**3 / 2.0, q * dt**2
    a02, a03, a12, a13 = p02 + dt * p22, p03 + dt * p23, p12 + dt * p23, p13 + dt * p33  # rows 0, 1 of F·P
    new_cov = (
        (p00 + dt * p02) + dt * a02 + q00, (p01 + dt * p12) + dt * a03, a02 + q02, a03,
        (p11 + dt * p13) + dt * a13 + q00, a12, a13 + q02,
        p22 + q22, p23, p33 + q22,
    )  # fmt: skip
    return (x0 + dt * x2, x1 + dt * x3, x2, x3), new_cov


def manoeuvre_allowance(cov: Cov4, duration: Num, accel: float) -> Cov4:
    """P plus what a sustained acceleration of `accel` on each axis over `duration` does to position and velocity
    (a²·[[T⁴/4, T³/2], [T³/2, T²]] per axis): for a prediction that ran blind while the target may have turned."""
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = cov
    q = accel**2
    q00, q02, q22 = q * duration**4 / 4.0, q * duration**3 / 2.0, q * duration**2
    return p00 + q00, p01, p02 + q02, p03, p11 + q00, p12, p13 + q02, p22 + q22, p23, p33 + q22


def predicted_position(state: State, cov: Cov4, dt: Num, q: float) -> tuple[tuple[Num, Num], Cov2]:
    """The position block of predict_moments: the position dt ahead (not wrapped) and its covariance."""
    x0, x1, x2, x3 = state
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = cov
    q00 = q * dt**4 / 4.0
    c00 = (p00 + dt * p02) + dt * (p02 + dt * p22) + q00
    c01 = (p01 + dt * p12) + dt * (p03 + dt * p23)
    c11 = (p11 + dt * p13) + dt * (p13 + dt * p33) + q00
    return (x0 + dt * x2, x1 + dt * x3), (c00, c01, c11)


def innovation_inverse(cov: Cov4, R: Cov2) -> tuple[Num, Cov2]:
    """(det S, S⁻¹) of the innovation covariance S = P[:2, :2] + R."""
    r00, r01, r11 = R
    s00, s01, s11 = cov[0] + r00, cov[1] + r01, cov[4] + r11
    det = s00 * s11 - s01 * s01
    return det, (s11 / det, -s01 / det, s00 / det)


def normalised_innovation(i0: Num, i1: Num, inverse: Cov2) -> Num:
    """νᵀ·S⁻¹·ν, the innovation's squared Mahalanobis length (χ² with 2 degrees of freedom)."""
    v00, v01, v11 = inverse
    return i0 * (v00 * i0 + v01 * i1) + i1 * (v01 * i0 + v11 * i1)


def kalman_gain(cov: Cov4, inverse: Cov2) -> Gain:
    """K = P[:, :2]·S⁻¹ [4, 2]."""
    p00, p01, p02, p03, p11, p12, p13 = cov[:7]
    v00, v01, v11 = inverse
    return (
        (p00 * v00 + p01 * v01, p00 * v01 + p01 * v11), (p01 * v00 + p11 * v01, p01 * v01 + p11 * v11),
        (p02 * v00 + p12 * v01, p02 * v01 + p12 * v11), (p03 * v00 + p13 * v01, p03 * v01 + p13 * v11),
    )  # fmt: skip


def corrected_state(state: State, gain: Gain, i0: Num, i1: Num) -> State:
    """x + K·ν (positions not wrapped)."""
    (k00, k01), (k10, k11), (k20, k21), (k30, k31) = gain
    x0, x1, x2, x3 = state
    return (
        x0 + (k00 * i0 + k01 * i1),
        x1 + (k10 * i0 + k11 * i1),
        x2 + (k20 * i0 + k21 * i1),
        x3 + (k30 * i0 + k31 * i1),
    )


def joseph_update(cov: Cov4, gain: Gain, R: Cov2) -> Cov4:
    """(I − K·H)·P·(I − K·H)ᵀ + K·R·Kᵀ for a position measurement (H = [I 0]).

    The Joseph form stays symmetric and positive definite in float64 over long tracks.
    """
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = cov
    (k00, k01), (k10, k11), (k20, k21), (k30, k31) = gain
    r00, r01, r11 = R
    # M = I − K·H differs from I in its first two columns only: m00 = 1 − k00, m11 = 1 − k11 and −k elsewhere,
    # written as subtractions (the same roundings as adding the negated products)
    m00, m11 = 1.0 - k00, 1.0 - k11
    # A = M·P (the entries the upper triangle of A·Mᵀ needs)
    a00, a01, a02, a03 = m00 * p00 - k01 * p01, m00 * p01 - k01 * p11, m00 * p02 - k01 * p12, m00 * p03 - k01 * p13
    a10, a11, a12, a13 = m11 * p01 - k10 * p00, m11 * p11 - k10 * p01, m11 * p12 - k10 * p02, m11 * p13 - k10 * p03
    a20, a21 = p02 - (k20 * p00 + k21 * p01), p12 - (k20 * p01 + k21 * p11)
    a22, a23 = p22 - (k20 * p02 + k21 * p12), p23 - (k20 * p03 + k21 * p13)
    a30, a31, a33 = p03 - (k30 * p00 + k31 * p01), p13 - (k30 * p01 + k31 * p11), p33 - (k30 * p03 + k31 * p13)
    # K·R, then the upper triangle of K·R·Kᵀ
    if isinstance(r01, float) and r01 == 0.0:  # a diagonal R (the line of sight's): its zero terms add exactly 0
        b00, b01, b10, b11 = k00 * r00, k01 * r11, k10 * r00, k11 * r11
        b20, b21, b30, b31 = k20 * r00, k21 * r11, k30 * r00, k31 * r11
    else:
        b00, b01, b10, b11 = k00 * r00 + k01 * r01, k00 * r01 + k01 * r11, k10 * r00 + k11 * r01, k10 * r01 + k11 * r11
        b20, b21, b30, b31 = k20 * r00 + k21 * r01, k20 * r01 + k21 * r11, k30 * r00 + k31 * r01, k30 * r01 + k31 * r11
    return (
        a00 * m00 - a01 * k01 + (b00 * k00 + b01 * k01),
        a01 * m11 - a00 * k10 + (b00 * k10 + b01 * k11),
        a02 - (a00 * k20 + a01 * k21) + (b00 * k20 + b01 * k21),
        a03 - (a00 * k30 + a01 * k31) + (b00 * k30 + b01 * k31),
        a11 * m11 - a10 * k10 + (b10 * k10 + b11 * k11),
        a12 - (a10 * k20 + a11 * k21) + (b10 * k20 + b11 * k21),
        a13 - (a10 * k30 + a11 * k31) + (b10 * k30 + b11 * k31),
        a22 - (a20 * k20 + a21 * k21) + (b20 * k20 + b21 * k21),
        a23 - (a20 * k30 + a21 * k31) + (b20 * k30 + b21 * k31),
        a33 - (a30 * k30 + a31 * k31) + (b30 * k30 + b31 * k31),
    )


def initial_moments(position: tuple[Num, Num], position_cov: Cov2, velocity_sigma: float) -> tuple[State, Cov4]:
    """A new track: at the measured position, at rest, with the velocity's σ on both axes."""
    c00, c01, c11 = position_cov
    v = velocity_sigma**2
    return (position[0], position[1], 0.0, 0.0), (c00, c01, 0.0, 0.0, c11, 0.0, 0.0, v, 0.0, v)


def wrapped(position: tuple[Num, Num], wrap_axis: int | None, wrap: Callable[[Num], Num] = wrap_180) -> tuple[Num, Num]:
    """The position with its angle coordinate (if any) wrapped to [-180, 180) by `wrap` (wrap_deg for arrays)."""
    p0, p1 = position
    if wrap_axis == 0:
        return wrap(p0), p1
    if wrap_axis == 1:
        return p0, wrap(p1)
    return p0, p1


class ConstantVelocityFilter:
    """The filter of one target, on floats.

    `wrap_axis` names a position coordinate that is an angle in degrees (yaw): its innovations and its state
    wrap to [-180, 180). `x` and `covariance` give the state and covariance as arrays.

    `update(..., defer=True)` gates the report at once but leaves its correction (gain, state, covariance) to `settle`:
    for a filter that this frame's command does not read, the work can wait until the command is out. Every method
    settles first; code that reads `state` or `cov` directly calls `settle` before.
    """

    def __init__(self, accel_sigma: float, wrap_axis: int | None = None) -> None:
        if wrap_axis not in (None, 0, 1):
            raise ValueError(f"wrap_axis must be None, 0 or 1 (a position coordinate), not {wrap_axis!r}")
        self.accel_sigma = accel_sigma
        self.wrap_axis = wrap_axis
        self.state: State = (0.0, 0.0, 0.0, 0.0)
        self.cov: Cov4 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0)
        self.initialised = False
        self.rejections = 0  # consecutive gated-out reports
        self._deferred: tuple[Cov2, tuple[float, float], Cov2] | None = None  # (S⁻¹, innovation, R) left to settle

    @property
    def x(self) -> np.ndarray:
        """The state [4] as an array (a copy)."""
        self.settle()
        return np.array(self.state)

    @property
    def covariance(self) -> np.ndarray:
        """The covariance [4, 4] as an array (a copy)."""
        self.settle()
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self.cov
        return np.array([[p00, p01, p02, p03], [p01, p11, p12, p13], [p02, p12, p22, p23], [p03, p13, p23, p33]])

    def initialise(self, position: tuple[float, float], position_cov: Cov2, velocity_sigma: float) -> None:
        self._deferred = None  # a new track replaces the state it would have corrected
        self.state, self.cov = initial_moments((float(position[0]), float(position[1])), position_cov, velocity_sigma)
        self.initialised = True
        self.rejections = 0

    def clear(self) -> None:
        self.settle()
        self.initialised = False
        self.rejections = 0

    def settle(self) -> None:
        """Apply the correction of a deferred update, if one waits."""
        if self._deferred is not None:
            (inverse, innovation, R), self._deferred = self._deferred, None
            self._correct(inverse, innovation, R)

    def predicted_position(self, dt: float) -> tuple[tuple[float, float], Cov2]:
        """The position dt seconds ahead and its covariance, without changing the filter."""
        self.settle()
        position, cov = predicted_position(self.state, self.cov, dt, self.accel_sigma**2)
        return wrapped(position, self.wrap_axis), cov

    def predict(self, dt: float) -> None:
        self.settle()
        if not (self.initialised and dt > 0):
            return
        (x0, x1, x2, x3), self.cov = predict_moments(self.state, self.cov, dt, self.accel_sigma**2)
        self.state = (*wrapped((x0, x1), self.wrap_axis), x2, x3)

    def update(
        self,
        z: tuple[float, float],
        R: Cov2,
        velocity_sigma: float,
        gate_chi2: float,
        max_rejections: int,
        defer: bool = False,
    ) -> bool:
        """Fuse a position measurement z with covariance R; start the track if there is none.

        Returns False when the report was gated out as an outlier. `defer`: an accepted report's correction waits for
        `settle` (see the class).
        """
        self.settle()
        if not self.initialised:
            self.initialise(z, R, velocity_sigma)
            return True
        x = self.state
        innovation = wrapped((z[0] - x[0], z[1] - x[1]), self.wrap_axis)
        try:
            _, inverse = innovation_inverse(self.cov, R)
        except ZeroDivisionError:
            raise np.linalg.LinAlgError("singular innovation covariance") from None
        if normalised_innovation(*innovation, inverse) > gate_chi2:
            self.rejections += 1
            if self.rejections >= max_rejections:
                self.initialise(z, R, velocity_sigma)
                return True
            return False
        self.rejections = 0
        if defer:
            self._deferred = (inverse, innovation, R)
        else:
            self._correct(inverse, innovation, R)
        return True

    def _correct(self, inverse: Cov2, innovation: tuple[float, float], R: Cov2) -> None:
        """The accepted report's correction of the state and covariance."""
        gain = kalman_gain(self.cov, inverse)
        x0, x1, x2, x3 = corrected_state(self.state, gain, *innovation)
        self.state = (*wrapped((x0, x1), self.wrap_axis), x2, x3)
        self.cov = joseph_update(self.cov, gain, R)

"""The payload battery: the pack that powers the gimbal camera and the onboard computer, simulated for telemetry.

The simulated aircraft (a JSBSim piston single) has fuel but no battery model, and a ground station shows
SYS_STATUS/BATTERY_STATUS as a battery whatever the vehicle is: an avionics pack of its own, drained at the payload's
steady load, is what those messages honestly describe here. A 4S lithium-polymer pack; its open-circuit cell voltage
follows a typical LiPo discharge curve against the state of charge, minus the internal resistance's drop under load.
"""

from __future__ import annotations

import numpy as np

CELLS = 4
CAPACITY_MAH = 10_000.0
LOAD_A = 3.2  # gimbal motors, camera and onboard computer together
INTERNAL_RESISTANCE_OHM = 0.024  # the pack's
_STATE_OF_CHARGE = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
_CELL_OPEN_CIRCUIT_V = (3.27, 3.61, 3.69, 3.73, 3.77, 3.80, 3.84, 3.87, 3.93, 4.00, 4.09, 4.20)
LOW_FRACTION, CRITICAL_FRACTION = 0.2, 0.1


class PayloadBattery:
    """Charge consumed over simulation time; every episode's time counts once (a restart of the clock adds nothing)."""

    def __init__(self, capacity_mah: float = CAPACITY_MAH, load_a: float = LOAD_A) -> None:
        self.capacity_mah = capacity_mah
        self.load_a = load_a
        self.consumed_mah = 0.0
        self._last_us: int | None = None

    def update(self, sim_time_us: int) -> None:
        if self._last_us is not None and sim_time_us > self._last_us:
            self.consumed_mah += self.current_a * (sim_time_us - self._last_us) / 3.6e6  # A·µs -> mAh
        self._last_us = sim_time_us

    @property
    def current_a(self) -> float:
        return self.load_a if self.remaining > 0.0 else 0.0

    @property
    def remaining(self) -> float:
        """State of charge, 0..1."""
        return max(0.0, 1.0 - self.consumed_mah / self.capacity_mah)

    @property
    def cell_voltage_v(self) -> float:
        open_circuit = float(np.interp(self.remaining, _STATE_OF_CHARGE, _CELL_OPEN_CIRCUIT_V))
        return open_circuit - self.current_a * INTERNAL_RESISTANCE_OHM / CELLS

    @property
    def voltage_v(self) -> float:
        return CELLS * self.cell_voltage_v

    @property
    def time_remaining_s(self) -> float:
        return self.remaining * self.capacity_mah / 1000.0 / self.load_a * 3600.0

    @property
    def charge_state(self) -> str:
        """ "ok", "low" or "critical", as MAV_BATTERY_CHARGE_STATE names them."""
        return "critical" if self.remaining <= CRITICAL_FRACTION else "low" if self.remaining <= LOW_FRACTION else "ok"

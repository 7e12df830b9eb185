"""The autopilot's parameters: the guidance and flight targets a ground station tunes, and how they reach the flight.

Each parameter is one target of `sim_bridge.flight.JsbsimUav` (the standoff orbit's radius, the height above ground,
the airspeed, the bank limit): setting it through the parameter protocol retargets the aircraft from its next physics
step, and an episode that starts afterwards is trimmed for it. The limits keep the trim of the shipped fixed-wing
models within reach. All are REAL32, so every ground station reads them the same way whatever it does with integers.
"""

from __future__ import annotations

from typing import Protocol

from kurl_msgs.config import UavConfig
from kurl_msgs.mavlink import mavlink
from kurl_msgs.mavlink_services import ParameterSpec

ORBIT_RADIUS = "ORBIT_RADIUS_M"
ORBIT_ALTITUDE = "ORBIT_ALT_AGL_M"
AIRSPEED = "AIRSPEED_MPS"
BANK_LIMIT = "BANK_LIMIT_DEG"
# parameter -> the aircraft's target it sets, its limits, what it is
_TARGETS = {
    ORBIT_RADIUS: ("radius_m", 200.0, 5000.0, "standoff orbit radius around the target, m"),
    ORBIT_ALTITUDE: ("altitude_agl_m", 50.0, 1500.0, "orbit height above ground, m"),
    AIRSPEED: ("airspeed_mps", 30.0, 60.0, "true airspeed held by the throttle, m/s"),
    BANK_LIMIT: ("max_bank_deg", 5.0, 45.0, "bank angle limit of the course loop, deg"),
}


class FlightTargets(Protocol):
    """What the autopilot flies to (`JsbsimUav` is one)."""

    radius_m: float
    altitude_agl_m: float
    airspeed_mps: float
    max_bank_deg: float

    def retarget(self, **targets: float) -> None: ...


def parameter_specs(aircraft: FlightTargets | None = None) -> list[ParameterSpec]:
    """The parameters with the aircraft's current targets as defaults (without one: the configuration's defaults)."""
    defaults = UavConfig()
    fallback = {"radius_m": defaults.standoff_radius_m, "altitude_agl_m": defaults.altitude_agl_m,
                "airspeed_mps": defaults.airspeed_mps, "max_bank_deg": defaults.max_bank_deg}  # fmt: skip
    specs = []
    for name, (field, low, high, what) in _TARGETS.items():
        value = float(getattr(aircraft, field) if aircraft is not None else fallback[field])
        # a configuration outside the usual limits widens them: the vehicle can always be set back to where it began
        low, high = min(low, value), max(high, value)
        specs.append(ParameterSpec(name, mavlink.MAV_PARAM_TYPE_REAL32, value, low, high, what))
    return specs


def apply(aircraft: FlightTargets, name: str, value: float) -> None:
    """Fly parameter `name` = `value` (already checked against its limits)."""
    aircraft.retarget(**{_TARGETS[name][0]: value})

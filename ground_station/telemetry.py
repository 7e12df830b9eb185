"""What the ground station knows about the vehicle: the latest values, per-component link health, alerts.

`TelemetryState.apply(msg, now_s)` folds one received message in; `now_s` is the arrival time (wall clock live,
the tlog's stamp in a replay), so heartbeat ages and link-loss alerts come out the same both ways. Nothing
here draws: the dashboard is a pure function of this state.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field

from kurl_msgs.mavlink import (
    AUTOPILOT_COMPONENT_ID,
    CAMERA_COMPONENT_ID,
    CONTROLLER_PARAM,
    GCS_SYSTEM_ID,
    STATUSTEXT_LEN,
    VEHICLE_SYSTEM_ID,
    char_field,
    controller_label,
    decode_param_value,
    mavlink,
    quaternion_to_euler_deg,
    tracking_state,
)

LINK_TIMEOUT_S = 5.0  # a component is lost after ~5 missed 1 Hz heartbeats
STATUSTEXTS_KEPT = 6

COMPONENT_NAMES = {
    AUTOPILOT_COMPONENT_ID: "autopilot",
    CAMERA_COMPONENT_ID: "camera",
    mavlink.MAV_COMP_ID_GIMBAL: "gimbal",
    mavlink.MAV_COMP_ID_ONBOARD_COMPUTER: "onboard computer",
}
SEVERITY_NAMES = ("EMERG", "ALERT", "CRIT", "ERROR", "WARN", "NOTICE", "INFO", "DEBUG")


def tracking_label(flags: int | None) -> str:
    """IDLE / TRACKING / COASTING / FAILSAFE from CAMERA_TRACKING_STATUS_FLAGS (None: nothing heard yet)."""
    return "—" if flags is None else tracking_state(flags).upper()


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


@dataclass
class ComponentLink:
    """Link health of one MAVLink component, from its heartbeats and packet sequence numbers."""

    system_id: int
    component_id: int
    mav_type: int | None = None
    last_heartbeat_s: float | None = None
    last_message_s: float | None = None
    received: int = 0
    lost: int = 0  # gaps in the sequence numbers
    last_seq: int | None = None
    link_losses: int = 0  # heartbeat gaps longer than LINK_TIMEOUT_S

    @property
    def name(self) -> str:
        return COMPONENT_NAMES.get(self.component_id, f"component {self.component_id}")

    @property
    def loss_fraction(self) -> float:
        total = self.received + self.lost
        return self.lost / total if total else 0.0

    def heartbeat_age_s(self, now_s: float) -> float | None:
        return None if self.last_heartbeat_s is None else max(0.0, now_s - self.last_heartbeat_s)

    def count(self, seq: int, now_s: float) -> None:
        if self.last_seq is not None:
            # MAVLink's 8-bit sequence: a gap of k means k packets lost (a repeat or reorder shows as 255)
            self.lost += (seq - self.last_seq - 1) % 256
        self.last_seq = seq
        self.received += 1
        self.last_message_s = now_s


@dataclass
class TelemetryState:
    """The latest telemetry of one vehicle (system 1 by default) and the health of its links."""

    system_id: int = VEHICLE_SYSTEM_ID
    components: dict[tuple[int, int], ComponentLink] = field(default_factory=dict)
    message_counts: Counter[str] = field(default_factory=Counter)
    first_s: float | None = None
    last_s: float | None = None
    sim_time_s: float | None = None  # the vehicle's time_boot_ms: simulation time
    # autopilot
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_msl_m: float | None = None
    alt_agl_m: float | None = None  # GLOBAL_POSITION_INT.relative_alt over flat ground
    airspeed_mps: float | None = None
    groundspeed_mps: float | None = None
    heading_deg: float | None = None
    climb_mps: float | None = None
    throttle_pct: float | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None
    yaw_deg: float | None = None
    # camera / gimbal
    gimbal_pitch_deg: float | None = None
    gimbal_yaw_deg: float | None = None
    gimbal_roll_deg: float | None = None
    zoom_percent: float | None = None
    tracking_flags: int | None = None
    target_x: float | None = None
    target_y: float | None = None
    recognition_prob: float | None = None
    cle_px: float | None = None
    loop_us: float | None = None
    controller: str | None = None
    last_ack: tuple[int, int] | None = None  # (command, result)
    statustexts: deque[tuple[float, int, str]] = field(default_factory=lambda: deque(maxlen=STATUSTEXTS_KEPT))
    _chunks: dict[tuple[int, int], list[str]] = field(default_factory=dict, repr=False)

    @property
    def tracking(self) -> str:
        return tracking_label(self.tracking_flags)

    def apply(self, msg: mavlink.MAVLink_message, now_s: float) -> None:
        """Fold one message received at `now_s` (seconds, the clock the heartbeat ages are measured on)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        self.first_s = now_s if self.first_s is None else self.first_s
        self.last_s = now_s
        self.message_counts[kind] += 1
        if key[0] != self.system_id:
            return  # another ground station, or another vehicle
        link = self.components.get(key) or self.components.setdefault(key, ComponentLink(*key))
        link.count(msg.get_seq(), now_s)
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is not None:
            handler(msg, link, now_s)

    # ---- one handler per message type --------------------------------------------------------------------------
    def _on_heartbeat(self, msg: mavlink.MAVLink_message, link: ComponentLink, now_s: float) -> None:
        age = link.heartbeat_age_s(now_s)
        if age is not None and age > LINK_TIMEOUT_S:
            link.link_losses += 1
        link.mav_type = msg.type
        link.last_heartbeat_s = now_s

    def _on_global_position_int(self, msg: mavlink.MAVLink_message, _link: ComponentLink, _now_s: float) -> None:
        self.sim_time_s = msg.time_boot_ms / 1000.0
        self.lat_deg, self.lon_deg = msg.lat / 1e7, msg.lon / 1e7
        self.alt_msl_m, self.alt_agl_m = msg.alt / 1000.0, msg.relative_alt / 1000.0
        if msg.hdg != 0xFFFF:
            self.heading_deg = msg.hdg / 100.0

    def _on_attitude(self, msg: mavlink.MAVLink_message, _link: ComponentLink, _now_s: float) -> None:
        self.roll_deg, self.pitch_deg = math.degrees(msg.roll), math.degrees(msg.pitch)
        self.yaw_deg = math.degrees(msg.yaw)

    def _on_vfr_hud(self, msg: mavlink.MAVLink_message, _link: ComponentLink, _now_s: float) -> None:
        self.airspeed_mps, self.groundspeed_mps = msg.airspeed, msg.groundspeed
        self.climb_mps, self.throttle_pct = msg.climb, float(msg.throttle)

    def _on_gimbal_device_attitude_status(
        self, msg: mavlink.MAVLink_message, _link: ComponentLink, _now: float
    ) -> None:
        roll, pitch, yaw = quaternion_to_euler_deg(msg.q)
        if not math.isfinite(pitch):  # not a rotation (a gimbal that has no attitude yet): unknown, not garbage
            self.gimbal_roll_deg = self.gimbal_pitch_deg = self.gimbal_yaw_deg = None
            return
        if not msg.flags & mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME and self.yaw_deg is not None:
            yaw += self.yaw_deg  # vehicle-frame yaw: make it a bearing like everything else on the screen
        self.gimbal_roll_deg, self.gimbal_pitch_deg, self.gimbal_yaw_deg = roll, pitch, (yaw + 180.0) % 360.0 - 180.0

    def _on_camera_settings(self, msg: mavlink.MAVLink_message, _link: ComponentLink, _now_s: float) -> None:
        self.zoom_percent = _finite_or_none(msg.zoomLevel)

    def _on_camera_tracking_image_status(self, msg: mavlink.MAVLink_message, _link: ComponentLink, _now: float) -> None:
        self.tracking_flags = msg.tracking_status
        self.target_x, self.target_y = _finite_or_none(msg.point_x), _finite_or_none(msg.point_y)

    def _on_named_value_float(self, msg: mavlink.MAVLink_message, _link: ComponentLink, _now_s: float) -> None:
        value = _finite_or_none(msg.value)
        name = char_field(msg.name)
        if name == "p":
            self.recognition_prob = value
        elif name == "cle_px":
            self.cle_px = value
        elif name == "loop_us":
            self.loop_us = value

    def _on_param_value(self, msg: mavlink.MAVLink_message, _link: ComponentLink, _now_s: float) -> None:
        if char_field(msg.param_id) == CONTROLLER_PARAM:
            self.controller = controller_label(decode_param_value(msg.param_value, msg.param_type))

    def _on_command_ack(self, msg: mavlink.MAVLink_message, _link: ComponentLink, _now_s: float) -> None:
        self.last_ack = (msg.command, msg.result)

    def _on_statustext(self, msg: mavlink.MAVLink_message, _link: ComponentLink, now_s: float) -> None:
        text = char_field(msg.text)
        if msg.id == 0:
            self.statustexts.append((now_s, msg.severity, text))
            return
        # chunked text: collect until a chunk shorter than the 50-byte field ends it
        key = (msg.get_srcComponent(), msg.id)
        parts = self._chunks.setdefault(key, [])
        parts.append(text)
        if len(text.encode("utf-8")) < STATUSTEXT_LEN:
            self.statustexts.append((now_s, msg.severity, "".join(self._chunks.pop(key))))


@dataclass
class FleetState:
    """Every vehicle heard, by MAVLink system id (one TelemetryState each); ground stations are not vehicles."""

    vehicles: dict[int, TelemetryState] = field(default_factory=dict)
    message_counts: Counter[str] = field(default_factory=Counter)

    def apply(self, msg: mavlink.MAVLink_message, now_s: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        self.message_counts[kind] += 1
        system = msg.get_srcSystem()
        if system in (0, GCS_SYSTEM_ID):
            return
        vehicle = self.vehicles.get(system) or self.vehicles.setdefault(system, TelemetryState(system_id=system))
        vehicle.apply(msg, now_s)

    @property
    def messages(self) -> int:
        return sum(self.message_counts.values())


def alerts(state: TelemetryState, now_s: float, link_timeout_s: float = LINK_TIMEOUT_S) -> list[str]:
    """Operator alerts at `now_s`: link loss per component, target loss, failsafe, a silent link."""
    found: list[str] = []
    if not state.components:
        found.append("NO VEHICLE: nothing received yet")
    for (system, component), link in sorted(state.components.items()):
        age = link.heartbeat_age_s(now_s)
        if age is None:
            age = None if link.last_message_s is None else now_s - link.last_message_s
            if age is not None and age > link_timeout_s:
                found.append(f"LINK LOST {system}:{component} {link.name}: silent for {age:.1f} s")
        elif age > link_timeout_s:
            found.append(f"LINK LOST {system}:{component} {link.name}: no heartbeat for {age:.1f} s")
    label = state.tracking
    if label == "COASTING":
        found.append("TARGET LOST: coasting on the predicted position")
    elif label == "FAILSAFE":
        found.append("FAILSAFE: controller has no camera data, pointing at the prediction")
    return found

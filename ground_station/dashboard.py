"""The operator's dashboard: a pure function of a TelemetryState (or a FleetState) and the time, drawn with rich.

`render_dashboard` gives a rich renderable for `rich.live.Live`; `dashboard_text` renders the same to plain text,
which is how the tests read it (no terminal needed). One vehicle gets the full screen (vehicle, camera, links); a
fleet gets one row per vehicle, every link, and the alerts and events of all of them, each marked with its system.
"""

from __future__ import annotations

import io
import math

from rich.console import Console, Group, RenderableType
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from ground_station.telemetry import LINK_TIMEOUT_S, SEVERITY_NAMES, FleetState, TelemetryState, alerts
from kurl_msgs.mavlink import enum_name

DASH = "—"
TRACKING_STYLES = {"TRACKING": "bold green", "COASTING": "bold yellow", "FAILSAFE": "bold red", "IDLE": "cyan"}


def _fmt(value: float | None, spec: str, unit: str = "") -> str:
    if value is None or not math.isfinite(value):
        return DASH
    return f"{value:{spec}}{unit}"


def _kv_table(title: str, rows: list[tuple[str, str]]) -> Table:
    table = Table(title=title, show_header=False, box=None, padding=(0, 1), title_justify="left", min_width=40)
    table.add_column(style="dim", no_wrap=True)
    table.add_column(justify="right", no_wrap=True)
    for name, value in rows:
        table.add_row(name, value)
    return table


def _vehicle(state: TelemetryState) -> Table:
    return _kv_table(
        f"Vehicle {state.system_id}:1",
        [
            ("position", f"{_fmt(state.lat_deg, '.6f')}, {_fmt(state.lon_deg, '.6f')}"),
            ("alt MSL", _fmt(state.alt_msl_m, ".1f", " m")),
            ("alt AGL", _fmt(state.alt_agl_m, ".1f", " m")),
            ("airspeed", _fmt(state.airspeed_mps, ".1f", " m/s")),
            ("groundspeed", _fmt(state.groundspeed_mps, ".1f", " m/s")),
            ("heading", _fmt(state.heading_deg, ".0f", "°")),
            ("climb", _fmt(state.climb_mps, "+.1f", " m/s")),
            ("roll / pitch", f"{_fmt(state.roll_deg, '+.1f', '°')} / {_fmt(state.pitch_deg, '+.1f', '°')}"),
            ("throttle", _fmt(state.throttle_pct, ".0f", " %")),
        ],
    )


def _camera(state: TelemetryState) -> Table:
    point = DASH
    if state.target_x is not None and state.target_y is not None:
        point = f"{state.target_x:.3f}, {state.target_y:.3f}"
    ack = DASH
    if state.last_ack is not None:
        command, result = state.last_ack
        ack = f"{command}: {enum_name('MAV_RESULT', result)}"
    table = _kv_table(
        f"Gimbal / camera {state.system_id}:100",
        [
            ("gimbal pitch", _fmt(state.gimbal_pitch_deg, "+.2f", "°")),
            ("gimbal yaw", _fmt(state.gimbal_yaw_deg, "+.2f", "°")),
            ("gimbal roll", _fmt(state.gimbal_roll_deg, "+.2f", "°")),
            ("zoom", _fmt(state.zoom_percent, ".1f", " % of range")),
            ("target (x, y)", point),
            ("p (recognition)", _fmt(state.recognition_prob, ".3f")),
            ("CLE", _fmt(state.cle_px, ".1f", " px")),
            ("loop time", _fmt(state.loop_us, ".0f", " µs")),
            ("controller", state.controller or DASH),
            ("last ACK", ack),
        ],
    )
    label = state.tracking
    table.add_row("tracking", Text(label, style=TRACKING_STYLES.get(label, "")))
    return table


def _links(states: list[TelemetryState], now_s: float, link_timeout_s: float) -> Table:
    table = Table(title="Links", title_justify="left", box=None, padding=(0, 1))
    for header in ("component", "type", "heartbeat age", "received", "lost", "loss", "link losses"):
        table.add_column(header, justify="right" if header != "component" else "left", no_wrap=True)
    for (system, component), link in sorted((key, link) for state in states for key, link in state.components.items()):
        age = link.heartbeat_age_s(now_s)
        stale = age is None or age > link_timeout_s
        table.add_row(
            f"{system}:{component} {link.name}",
            DASH if link.mav_type is None else enum_name("MAV_TYPE", link.mav_type),
            Text(_fmt(age, ".1f", " s"), style="bold red" if stale else "green"),
            str(link.received),
            str(link.lost),
            f"{100.0 * link.loss_fraction:.1f} %",
            str(link.link_losses),
        )
    return table


def _severity(severity: int) -> str:
    return SEVERITY_NAMES[severity] if 0 <= severity < len(SEVERITY_NAMES) else str(severity)


def _panels(found: list[str], events: list[str]) -> list[Panel]:
    alert_text = Text("\n".join(found) if found else "none", style="bold red" if found else "green")
    return [Panel(alert_text, title="Alerts", title_align="left"),
            Panel(Text("\n".join(events) or DASH), title="Events (STATUSTEXT)", title_align="left")]  # fmt: skip


def _header(title: str, sim_time_s: float | None, messages: int, vehicles: int | None = None) -> Text:
    return Text.assemble(
        (title, "bold"),
        f"   {vehicles} vehicles" if vehicles is not None else "",
        f"   sim time {_fmt(sim_time_s, '.1f', ' s')}",
        f"   messages {messages}",
    )


def render_dashboard(
    state: TelemetryState | FleetState, now_s: float, *, title: str = "KURL ground station",
    link_timeout_s: float = LINK_TIMEOUT_S,
) -> RenderableType:  # fmt: skip
    """The whole screen for `state` as it stands at `now_s` (same clock as the arrival times applied)."""
    if isinstance(state, FleetState):
        if len(state.vehicles) > 1:
            return _fleet_screen(state, now_s, title, link_timeout_s)
        only = next(iter(state.vehicles.values()), None) or TelemetryState()
        return _vehicle_screen(only, now_s, title, link_timeout_s, state.messages)
    return _vehicle_screen(state, now_s, title, link_timeout_s, sum(state.message_counts.values()))


def _vehicle_screen(state: TelemetryState, now_s: float, title: str, link_timeout_s: float,
                    messages: int) -> RenderableType:  # fmt: skip
    side_by_side = Table.grid(padding=(0, 4))
    side_by_side.add_row(_vehicle(state), _camera(state))
    events = [f"[{_severity(severity)}] {text}" for _, severity, text in state.statustexts]
    return Group(
        _header(title, state.sim_time_s, messages),
        side_by_side,
        _links([state], now_s, link_timeout_s),
        *_panels(alerts(state, now_s, link_timeout_s), events),
    )


def _fleet_screen(fleet: FleetState, now_s: float, title: str, link_timeout_s: float) -> RenderableType:
    """One row per vehicle, then every component's link, then the alerts and events of all, marked "sys K"."""
    states = [fleet.vehicles[k] for k in sorted(fleet.vehicles)]
    table = Table(title="Vehicles", title_justify="left", box=None, padding=(0, 1))
    for header in ("sys", "sim time", "position", "alt AGL", "airspeed", "hdg", "gimbal pitch/yaw", "zoom",
                   "tracking", "p", "CLE", "controller", "last ACK"):  # fmt: skip
        table.add_column(header, justify="left" if header in ("position", "tracking", "controller") else "right",
                         no_wrap=True)  # fmt: skip
    for v in states:
        ack = DASH if v.last_ack is None else f"{v.last_ack[0]}: {enum_name('MAV_RESULT', v.last_ack[1])}"
        table.add_row(
            str(v.system_id), _fmt(v.sim_time_s, ".1f", " s"),
            f"{_fmt(v.lat_deg, '.5f')}, {_fmt(v.lon_deg, '.5f')}", _fmt(v.alt_agl_m, ".0f", " m"),
            _fmt(v.airspeed_mps, ".1f", " m/s"), _fmt(v.heading_deg, ".0f", "°"),
            f"{_fmt(v.gimbal_pitch_deg, '+.1f', '°')} / {_fmt(v.gimbal_yaw_deg, '+.1f', '°')}",
            _fmt(v.zoom_percent, ".0f", " %"), Text(v.tracking, style=TRACKING_STYLES.get(v.tracking, "")),
            _fmt(v.recognition_prob, ".3f"), _fmt(v.cle_px, ".1f", " px"), v.controller or DASH, ack,
        )  # fmt: skip
    found = [f"sys {v.system_id}: {a}" for v in states for a in alerts(v, now_s, link_timeout_s)]
    events = sorted((t, f"sys {v.system_id} [{_severity(severity)}] {text}") for v in states
                    for t, severity, text in v.statustexts)  # fmt: skip
    newest = max((v.sim_time_s for v in states if v.sim_time_s is not None), default=None)
    return Group(
        _header(title, newest, fleet.messages, len(states)),
        table,
        _links(states, now_s, link_timeout_s),
        *_panels(found, [text for _, text in events[-2 * len(states) :]]),
    )


def dashboard_text(
    state: TelemetryState | FleetState, now_s: float, width: int = 110, *, link_timeout_s: float = LINK_TIMEOUT_S
) -> str:
    """The dashboard as plain text (no colours, no terminal)."""
    buffer = io.StringIO()
    console = Console(file=buffer, width=width, color_system=None, force_terminal=False)
    console.print(render_dashboard(state, now_s, link_timeout_s=link_timeout_s))
    return buffer.getvalue()

"""A tlog -> metrics (table and JSON) and PNG plots: ground track, CLE over time, zoom and p over time.

Time axes are simulation time from the messages' time_boot_ms, so a run recorded at 100x real time plots the
same as one at 1x. Each `just hil` episode restarts simulation time; the episodes are laid end to end. The
target's ground track is what the telemetry allows: the camera ray through the tracked image point, from the
UAV's position and the gimbal's attitude, onto flat ground (zoom -> field of view from config/kurl.toml).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ground_station.telemetry import TelemetryState, tracking_label
from ground_station.tlog import TlogContents, TlogError, read_tlog
from kurl_msgs import geometry
from kurl_msgs.config import CameraConfig, load_config
from kurl_msgs.mavlink import quaternion_to_euler_deg

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from rich.table import Table

EARTH_RADIUS_M = 6_378_137.0
EPISODE_RESET_S = 1.0  # simulation time going back by more than this starts a new episode
HOLD_MAX_S = 1.0  # a tracking status counts until the next one, at most this long (gaps are not "coasting")
SETTINGS_HOLD_MAX_S = 1.5  # CAMERA_SETTINGS comes at least once a second: a longer silence breaks the zoom's line


class MissionClock:
    """Maps one component's time_boot_ms onto a monotonic mission time, laying episodes end to end."""

    def __init__(self) -> None:
        self.offset_s = 0.0
        self.last_s: float | None = None
        self.resets = 0

    def __call__(self, time_boot_ms: int) -> float:
        t = time_boot_ms / 1000.0
        if self.last_s is not None and t + EPISODE_RESET_S < self.last_s - self.offset_s:
            self.offset_s = self.last_s + 0.1  # one control step after the last sample of the previous episode
            self.resets += 1
        self.last_s = t + self.offset_s
        return self.last_s


@dataclass
class Series:
    """Time series extracted from a tlog; t in mission seconds."""

    uav: list[tuple[float, float, float, float]] = field(default_factory=list)  # t, lat, lon, alt_agl
    gimbal: list[tuple[float, float, float, float]] = field(default_factory=list)  # t, pitch, yaw, roll (deg)
    zoom: list[tuple[float, float]] = field(default_factory=list)  # t, percent
    cle: list[tuple[float, float]] = field(default_factory=list)
    prob: list[tuple[float, float]] = field(default_factory=list)
    loop_us: list[tuple[float, float]] = field(default_factory=list)
    tracking: list[tuple[float, int, float, float]] = field(default_factory=list)  # t, flags, x, y
    statustexts: list[tuple[float, int, str]] = field(default_factory=list)
    episodes: int = 0


def extract_series(contents: TlogContents, system_id: int = 1) -> Series:
    series = Series()
    clocks: dict[int, MissionClock] = {}
    now: dict[int, float] = {}  # latest mission time per component, for messages without a time field
    for record in contents.records:
        msg = record.msg
        if msg.get_srcSystem() != system_id:
            continue
        component = msg.get_srcComponent()
        clock = clocks.setdefault(component, MissionClock())
        if hasattr(msg, "time_boot_ms"):
            now[component] = clock(msg.time_boot_ms)
        t = now.get(component)
        if t is None:
            continue
        kind = msg.get_type()
        if kind == "GLOBAL_POSITION_INT":
            series.uav.append((t, msg.lat / 1e7, msg.lon / 1e7, msg.relative_alt / 1000.0))
        elif kind == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            roll, pitch, yaw = quaternion_to_euler_deg(msg.q)
            if math.isfinite(pitch):  # a quaternion that is not a rotation says nothing about the gimbal
                series.gimbal.append((t, pitch, yaw, roll))
        elif kind == "CAMERA_SETTINGS" and math.isfinite(msg.zoomLevel):
            series.zoom.append((t, msg.zoomLevel))
        elif kind == "CAMERA_TRACKING_IMAGE_STATUS":
            series.tracking.append((t, msg.tracking_status, msg.point_x, msg.point_y))
        elif kind == "NAMED_VALUE_FLOAT":
            target = {"cle_px": series.cle, "p": series.prob, "loop_us": series.loop_us}.get(msg.name.rstrip("\x00"))
            if target is not None and math.isfinite(msg.value):
                target.append((t, msg.value))
        elif kind == "STATUSTEXT":
            series.statustexts.append((t, msg.severity, msg.text))
    series.episodes = 1 + max((c.resets for c in clocks.values()), default=0) if clocks else 0
    return series


def local_en(lat_deg: np.ndarray, lon_deg: np.ndarray, lat0: float, lon0: float) -> tuple[np.ndarray, np.ndarray]:
    """(east, north) metres from (lat0, lon0): flat earth, fine over the few km of an orbit."""
    north = np.radians(lat_deg - lat0) * EARTH_RADIUS_M
    east = np.radians(lon_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return east, north


def estimate_target_track(series: Series, cam: CameraConfig, zoom_range: tuple[float, float]) -> np.ndarray:
    """[N, 3] (t, east, north) of the ray through the tracked point meeting flat ground, while tracking."""
    if not series.uav or not series.gimbal or not series.zoom:
        return np.zeros((0, 3))
    uav = np.array(series.uav)
    gimbal = np.array(series.gimbal)
    zoom = np.array(series.zoom)
    rows = [
        (t, x, y)
        for t, flags, x, y in series.tracking
        if tracking_label(flags) == "TRACKING" and math.isfinite(x) and math.isfinite(y)
    ]
    if not rows:
        return np.zeros((0, 3))
    t, x, y = (np.array(c) for c in zip(*rows))
    east, north = local_en(uav[:, 1], uav[:, 2], uav[0, 1], uav[0, 2])
    origin = np.stack(
        [np.interp(t, uav[:, 0], north), np.interp(t, uav[:, 0], east), -np.interp(t, uav[:, 0], uav[:, 3])], axis=-1
    )
    # the latest gimbal sample and zoom at or before each status: they are sent in the same control step
    gi = np.clip(np.searchsorted(gimbal[:, 0], t, side="right") - 1, 0, len(gimbal) - 1)
    zi = np.clip(np.searchsorted(zoom[:, 0], t, side="right") - 1, 0, len(zoom) - 1)
    zoom_abs = zoom_range[0] + (zoom_range[1] - zoom_range[0]) * zoom[zi, 1] / 100.0
    offset_px = np.stack([(x - 0.5) * cam.image_width_px, (y - 0.5) * cam.image_height_px], axis=-1)
    rotation = geometry.camera_to_world(gimbal[gi, 1], gimbal[gi, 2], gimbal[gi, 3])
    ray = geometry.pixel_ray(offset_px, zoom_abs, rotation, cam)
    ground, valid = geometry.ground_intersection(origin, ray)
    return np.stack([t, ground[:, 1], ground[:, 0]], axis=-1)[valid]


def _time_in(series: Series, label: str) -> float:
    total = 0.0
    for (t0, flags, _, _), (t1, _, _, _) in zip(series.tracking, series.tracking[1:]):
        if tracking_label(flags) == label:
            total += min(max(0.0, t1 - t0), HOLD_MAX_S)
    return total


def compute_metrics(contents: TlogContents, series: Series, system_id: int = 1) -> dict[str, Any]:
    """The summary's numbers, JSON-ready (`series` and the state of vehicle `system_id`)."""
    state = TelemetryState(system_id=system_id)
    for record in contents.records:
        state.apply(record.msg, record.stamp_us / 1e6)
    stamps = [r.stamp_us for r in contents.records]
    sim_times = [t for t, *_ in series.uav] or [t for t, *_ in series.tracking]
    cle = np.array([v for _, v in series.cle])
    prob = np.array([v for _, v in series.prob])
    loop = np.array([v for _, v in series.loop_us])

    def stat(values: np.ndarray, fn: str, q: float | None = None) -> float | None:
        if values.size == 0:
            return None
        return float(np.percentile(values, q) if fn == "percentile" else getattr(np, fn)(values))

    return {
        "records": len(contents.records),
        "bad_records": contents.bad_records,
        "truncated_bytes": contents.truncated_bytes,
        "duration_wall_s": (max(stamps) - min(stamps)) / 1e6 if stamps else 0.0,
        "duration_sim_s": (max(sim_times) - min(sim_times)) if sim_times else 0.0,
        "episodes": series.episodes,
        "messages": dict(Counter(r.msg.get_type() for r in contents.records).most_common()),
        "cle_px_median": stat(cle, "median"),
        "cle_px_p90": stat(cle, "percentile", 90.0),
        "cle_samples": int(cle.size),
        "p_mean": stat(prob, "mean"),
        "loop_us_median": stat(loop, "median"),
        "loop_us_p99": stat(loop, "percentile", 99.0),
        "time_tracking_s": _time_in(series, "TRACKING"),
        "time_coasting_s": _time_in(series, "COASTING"),
        "time_failsafe_s": _time_in(series, "FAILSAFE"),
        "components": {
            f"{s}:{c}": {
                "name": link.name,
                "received": link.received,
                "lost": link.lost,
                "loss_percent": 100.0 * link.loss_fraction,
                "link_losses": link.link_losses,
            }
            for (s, c), link in sorted(state.components.items())
        },
        "link_losses": sum(link.link_losses for link in state.components.values()),
        "statustexts": [f"{t:.1f} s [{severity}] {text}" for t, severity, text in series.statustexts],
    }


def write_plots(series: Series, out_dir: Path, cam: CameraConfig, zoom_range: tuple[float, float]) -> list[Path]:
    """ground_track.png, cle.png, zoom_p.png (only those the telemetry has data for)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig: plt.Figure, name: str) -> None:
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    if series.uav:
        uav = np.array(series.uav)
        east, north = local_en(uav[:, 1], uav[:, 2], uav[0, 1], uav[0, 2])
        fig, ax = plt.subplots(figsize=(7, 6.5))
        ax.plot(east, north, lw=1.2, label="UAV (GLOBAL_POSITION_INT)")
        ax.plot(east[0], north[0], "o", color="C0", label="UAV start")
        target = estimate_target_track(series, cam, zoom_range)
        if len(target):
            ax.plot(
                target[:, 1], target[:, 2], ".", ms=2, color="C3", label="target (camera ray through tracked point)"
            )
        ax.set(xlabel="east [m]", ylabel="north [m]", title="Ground track")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        save(fig, "ground_track.png")

    if series.cle or series.tracking:
        fig, ax = plt.subplots(figsize=(9, 3.8))
        if series.cle:
            t, v = with_gaps(series.cle)
            ax.plot(t, v, lw=1.0, label="CLE")
        _shade_states(ax, series)
        ax.set(xlabel="simulation time [s]", ylabel="CLE [px]", title="Centre location error")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        save(fig, "cle.png")

    if series.zoom or series.prob:
        fig, (ax_zoom, ax_p) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
        if series.zoom:
            # CAMERA_SETTINGS goes out when the zoom moves and once a second while it holds: a sample holds until the
            # next one, and only a silence longer than that cadence is a gap
            t, v = with_gaps(series.zoom, longest_s=SETTINGS_HOLD_MAX_S)
            ax_zoom.plot(t, v, lw=1.0, color="C2", drawstyle="steps-post")
        ax_zoom.set(ylabel="zoom [% of range]", title="Zoom and recognition probability")
        if series.prob:
            t, v = with_gaps(series.prob)
            ax_p.plot(t, v, lw=1.0, color="C1")
        ax_p.set(xlabel="simulation time [s]", ylabel="p", ylim=(0.0, 1.0))
        for ax in (ax_zoom, ax_p):
            _shade_states(ax, series)
            ax.grid(alpha=0.3)
        save(fig, "zoom_p.png")
    return written


def with_gaps(samples: list[tuple[float, float]], longest_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(t, value) with NaN inserted where samples are missing, so a plot breaks the line instead of bridging a gap: a
    gap is longer than 1.5 median intervals (a periodic stream), or than `longest_s` for a stream sent when its value
    changes and at least that often."""
    t, v = (np.array(c, dtype=float) for c in zip(*samples))
    if len(t) < 3:
        return t, v
    gap = np.diff(t) > (1.5 * np.median(np.diff(t)) if longest_s is None else longest_s)
    return np.insert(t, np.flatnonzero(gap) + 1, np.nan), np.insert(v, np.flatnonzero(gap) + 1, np.nan)


def _shade_states(ax: Axes, series: Series) -> None:
    """Background bands where the target was lost (coasting) or the controller in failsafe."""
    colours = {"COASTING": ("gold", "coasting"), "FAILSAFE": ("tomato", "failsafe")}
    labelled: set[str] = set()
    for (t0, flags, _, _), (t1, _, _, _) in zip(series.tracking, series.tracking[1:]):
        label = tracking_label(flags)
        if label in colours and t1 - t0 <= HOLD_MAX_S:
            colour, name = colours[label]
            ax.axvspan(t0, t1, color=colour, alpha=0.3, lw=0, label=None if label in labelled else name)
            labelled.add(label)


def summarize(
    tlog: str | Path, out_dir: str | Path | None = None, system_id: int = 1
) -> tuple[dict[str, Any], list[Path]]:
    """Metrics and plots of vehicle `system_id` in a tlog (a fleet's holds several); writes gs_summary.json and the
    PNGs into out_dir (default: <tlog>_summary/, <tlog>_sys<K>_summary/ for a system other than 1)."""
    tlog = Path(tlog)
    default = f"{tlog.stem}_summary" if system_id == 1 else f"{tlog.stem}_sys{system_id}_summary"
    out = Path(out_dir) if out_dir is not None else tlog.with_name(default)
    contents = read_tlog(tlog)
    systems = sorted({record.msg.get_srcSystem() for record in contents.records})
    if not systems:  # nothing is written for a file that is not a tlog (or holds no readable record)
        raise TlogError(f"{tlog}: no MAVLink records ({contents.bad_records} unreadable): is it a tlog?")
    if system_id not in systems:
        raise TlogError(f"{tlog}: no messages from system {system_id} (it holds system {', '.join(map(str, systems))})")
    series = extract_series(contents, system_id)
    cfg = load_config()
    zoom_range = (cfg.camera.zoom_min, cfg.camera.zoom_max)
    metrics = compute_metrics(contents, series, system_id)
    metrics["system_id"] = system_id
    plots = write_plots(series, out, cfg.camera, zoom_range)
    metrics["plots"] = [str(p) for p in plots]
    metrics["json"] = str(out / "gs_summary.json")
    Path(metrics["json"]).write_text(json.dumps(metrics, indent=2))
    return metrics, plots


def metrics_table(metrics: dict[str, Any]) -> Table:
    """A rich Table of the headline metrics."""
    from rich.table import Table

    def fmt(value: object, spec: str = ".2f") -> str:
        return "—" if value is None else format(value, spec) if isinstance(value, float) else str(value)

    table = Table(title="Telemetry summary", title_justify="left")
    table.add_column("metric")
    table.add_column("value", justify="right")
    rows = [
        ("duration (simulation)", f"{fmt(metrics['duration_sim_s'], '.1f')} s"),
        ("duration (recording)", f"{fmt(metrics['duration_wall_s'], '.1f')} s"),
        ("episodes", fmt(metrics["episodes"])),
        ("records (bad, truncated bytes)", f"{metrics['records']} ({metrics['bad_records']}, {metrics['truncated_bytes']})"),
        ("CLE median / p90", f"{fmt(metrics['cle_px_median'], '.1f')} / {fmt(metrics['cle_px_p90'], '.1f')} px"),
        ("p mean", fmt(metrics["p_mean"], ".3f")),
        ("loop time median / p99", f"{fmt(metrics['loop_us_median'], '.0f')} / {fmt(metrics['loop_us_p99'], '.0f')} µs"),
        ("time tracking / coasting / failsafe", "{:.1f} / {:.1f} / {:.1f} s".format(
            metrics["time_tracking_s"], metrics["time_coasting_s"], metrics["time_failsafe_s"])),
        ("link losses", fmt(metrics["link_losses"])),
    ]  # fmt: skip
    for comp, info in metrics["components"].items():
        rows.append(
            (
                f"packets {comp} {info['name']}",
                f"{info['received']} rx, {info['lost']} lost ({info['loss_percent']:.2f} %)",
            )
        )
    for kind, count in metrics["messages"].items():
        rows.append((f"  {kind}", str(count)))
    for name, value in rows:
        table.add_row(name, value)
    return table

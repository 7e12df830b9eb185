"""The one configuration file (config/kurl.toml) as frozen dataclasses.

Every process loads the same file so that the simulator, the controller and the world model agree on
the camera, the action scale and the time step. Overrides come from command-line flags through
`with_overrides`.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kurl_msgs.paths import CONFIG_PATH

DEFAULT_CONFIG_PATH = CONFIG_PATH

MOTIONS = ("rectilinear", "s_curve", "random")
DISTURBANCES = ("none", "vehicle", "uav", "both")


class ConfigError(ValueError):
    """A configuration file or value that cannot be used."""


@dataclass(frozen=True)
class TimeConfig:
    control_period_s: float = 0.1
    physics_rate_hz: int = 120
    episode_steps: int = 400

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return round(self.control_period_s * self.physics_rate_hz)

    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.physics_rate_hz


@dataclass(frozen=True)
class CameraConfig:
    image_width_px: int = 1024
    image_height_px: int = 768
    zoom_min: float = 10.0
    zoom_max: float = 400.0
    zoom_start: float = 50.0
    half_fov_ref_deg: float = 10.0
    zoom_ref: float = 50.0
    mount_offset_body_m: tuple[float, float, float] = (0.0, 0.0, 0.5)


@dataclass(frozen=True)
class GimbalConfig:
    pitch_limits_deg: tuple[float, float] = (-110.0, 30.0)
    roll_limits_deg: tuple[float, float] = (-40.0, 40.0)
    yaw_limits_deg: tuple[float, float] = (-180.0, 180.0)
    rate_limit_deg_s: tuple[float, float, float] = (60.0, 90.0, 60.0)
    zoom_rate_limit_per_s: float = 150.0
    time_constant_s: tuple[float, float, float, float] = (0.06, 0.06, 0.06, 0.12)
    vibration_deg: float = 0.25
    vibration_bandwidth_hz: float = 2.0


@dataclass(frozen=True)
class ActionConfig:
    alpha: float = 50.0
    beta: float = 5.0


@dataclass(frozen=True)
class RewardConfig:
    m: float = 0.1
    n: float = 0.1
    terminate_below: float = -3.0
    terminate_window: int = 50


@dataclass(frozen=True)
class UavConfig:
    aircraft: str = "c172x"
    altitude_agl_m: float = 300.0
    slant_range_m: float = 1500.0
    airspeed_mps: float = 45.0
    max_bank_deg: float = 25.0

    @property
    def standoff_radius_m(self) -> float:
        """Horizontal orbit radius that gives the configured slant range at the configured altitude."""
        return math.sqrt(max(self.slant_range_m**2 - self.altitude_agl_m**2, 1.0))


@dataclass(frozen=True)
class TargetConfig:
    length_m: float = 4.5
    width_m: float = 1.8
    speed_mps: float = 12.0
    motion: str = "random"
    disturbance: str = "none"
    disturbed_speed_range_mps: tuple[float, float] = (0.0, 20.0)
    s_curve_period_s: float = 20.0
    s_curve_amplitude_deg: float = 35.0
    random_turn_rate_deg_s: float = 6.0

    @property
    def vehicle_disturbed(self) -> bool:
        return self.disturbance in ("vehicle", "both")

    @property
    def uav_disturbed(self) -> bool:
        return self.disturbance in ("uav", "both")


@dataclass(frozen=True)
class LossConfig:
    start_step: int = -1
    steps: int = 20

    @property
    def enabled(self) -> bool:
        return self.start_step >= 0 and self.steps > 0

    def lost(self, step: int) -> bool:
        """True while the controller receives no target (steps start .. start+steps-1)."""
        return self.enabled and self.start_step <= step < self.start_step + self.steps


# the paper's signal-loss protocol: the target is withheld from step 100 for 20 steps
PAPER_SIGNAL_LOSS = LossConfig(start_step=100, steps=20)


@dataclass(frozen=True)
class NetworkConfig:
    uav_id: str = "uav1"
    zenoh_endpoint: str = "tcp/127.0.0.1:7447"
    lockstep_timeout_s: float = 5.0
    peer_wait_timeout_s: float = 20.0
    mavlink_out: str = "udpout:127.0.0.1:14550"


@dataclass(frozen=True)
class KurlConfig:
    time: TimeConfig = field(default_factory=TimeConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    gimbal: GimbalConfig = field(default_factory=GimbalConfig)
    action: ActionConfig = field(default_factory=ActionConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    uav: UavConfig = field(default_factory=UavConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def with_overrides(self, **sections: dict[str, Any]) -> KurlConfig:
        """A copy with some fields replaced, e.g. `cfg.with_overrides(target={"motion": "s_curve"})`."""
        changes = {}
        for name, values in sections.items():
            current = getattr(self, name)
            changes[name] = _build(type(current), {**dataclasses.asdict(current), **values}, name)
        return dataclasses.replace(self, **changes)


def _build(cls: type, raw: dict[str, Any], section: str) -> Any:
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(raw) - set(known)
    if unknown:
        raise ConfigError(f"[{section}]: unknown key(s) {sorted(unknown)}")
    values = {}
    for name, value in raw.items():
        default = getattr(cls(), name)
        if isinstance(default, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(default):
                raise ConfigError(f"[{section}] {name}: expected a list like {list(default)}, got {value!r}")
            value = tuple(_number(v, type(default[0]), section, name) for v in value)
        elif isinstance(default, (bool, str)):
            if not isinstance(value, type(default)):
                raise ConfigError(f"[{section}] {name}: expected {type(default).__name__}, got {value!r}")
        elif isinstance(default, (int, float)):
            value = _number(value, type(default), section, name)
        values[name] = value
    obj = cls(**values)
    _validate(obj, section)
    return obj


def _number(value: Any, kind: type, section: str, name: str) -> int | float:
    """A finite int or float of `kind` from a TOML value, or a ConfigError (never TypeError/OverflowError: a
    600-digit integer overflows math.isfinite, a table has no float())."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 1024:
        shown = f"an integer of {value.bit_length()} bits"  # repr() refuses integers of over 4300 digits
    else:
        shown = repr(value)[:200]
    bad = ConfigError(f"[{section}] {name}: expected a finite number, got {shown}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise bad
    try:
        finite = math.isfinite(value)
        number = kind(value)
    except (OverflowError, ValueError):
        raise bad from None
    if not finite or not math.isfinite(number):
        raise bad
    return number


def _validate(obj: Any, section: str) -> None:
    bad = None
    if isinstance(obj, TimeConfig):
        if obj.control_period_s <= 0 or obj.physics_rate_hz <= 0 or obj.episode_steps <= 0:
            bad = "periods, rates and steps must be positive"
        elif not math.isfinite(obj.control_period_s * obj.physics_rate_hz):  # substeps would be round(inf)
            bad = "control_period_s × physics_rate_hz is too large"
        elif abs(obj.control_period_s * obj.physics_rate_hz - obj.substeps) > 1e-9:
            bad = "control_period_s must be a whole number of physics steps"
        elif obj.substeps < 1:
            bad = f"control_period_s = {obj.control_period_s} is shorter than one physics step"
    elif isinstance(obj, CameraConfig):
        if not 0 < obj.zoom_min <= obj.zoom_start <= obj.zoom_max:
            bad = "need 0 < zoom_min <= zoom_start <= zoom_max"
        elif obj.image_width_px <= 0 or obj.image_height_px <= 0:
            bad = "image size must be positive"
    elif isinstance(obj, TargetConfig):
        if obj.motion not in MOTIONS:
            bad = f"motion must be one of {MOTIONS}, got {obj.motion!r}"
        elif obj.disturbance not in DISTURBANCES:
            bad = f"disturbance must be one of {DISTURBANCES}, got {obj.disturbance!r}"
        elif obj.speed_mps < 0:
            bad = "speed_mps must be >= 0"
    elif isinstance(obj, UavConfig):
        if obj.altitude_agl_m <= 0 or obj.slant_range_m <= obj.altitude_agl_m:
            bad = "need 0 < altitude_agl_m < slant_range_m"
    elif isinstance(obj, LossConfig) and obj.steps < 0:
        bad = "steps must be >= 0"
    if bad:
        raise ConfigError(f"[{section}]: {bad}")


def load_config(path: str | Path | None = None) -> KurlConfig:
    """Read a TOML configuration; missing sections and keys take the defaults above."""
    path = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"configuration file not found: {path}") from None
    except (tomllib.TOMLDecodeError, ValueError) as exc:  # ValueError: undecodable bytes, integers over 4300 digits
        raise ConfigError(f"configuration file {path} is not valid TOML: {exc}") from None
    sections = {f.name: f.type for f in dataclasses.fields(KurlConfig)}
    unknown = set(raw) - set(sections)
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {sorted(unknown)}")
    defaults = KurlConfig()
    built = {}
    for name in sections:
        table = raw.get(name, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: [{name}] must be a table")
        cls = type(getattr(defaults, name))
        built[name] = _build(cls, {**dataclasses.asdict(getattr(defaults, name)), **table}, name)
    return KurlConfig(**built)

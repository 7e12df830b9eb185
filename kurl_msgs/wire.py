"""Wire format of the Zenoh bus: fixed-layout little-endian structs with a version byte.

Every payload starts with the same 20-byte header
    version u8 | msg_type u8 | flags u16 | step_id u32 | episode u32 | sim_time_us u64
followed by the message's body. `decode` checks length, version, type, finiteness and ranges and raises
`WireError` with the reason; nothing malformed gets past it. `StepGate` rejects stale or repeated
step ids on a stream.
"""

from __future__ import annotations

import enum
import math
import operator
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import ClassVar, NamedTuple, TypeVar

import numpy as np

WIRE_VERSION = 2  # 2: CameraState carries the camera tracker's state
HEADER = struct.Struct("<BBHIIQ")


class WireError(ValueError):
    """A payload that is not a valid message of the expected type."""


class MsgType(enum.IntEnum):
    CAMERA_STATE = 1
    UAV_STATE = 2
    GIMBAL_CMD = 3
    CONTROLLER_STATUS = 4


class CameraFlags(enum.IntFlag):
    TARGET_VALID = 1  # the camera's tracker has the target this frame (f = 1)
    EPISODE_START = 2  # first step of an episode: the controller resets its memory
    EPISODE_END = 4  # last step of an episode
    RECOGNITION_VALID = 8  # recognition_prob holds the image-based recognizer's p̄


# the bits as plain ints for the per-message tests: an int & IntFlag builds an enum member (~1 µs a test, several a
# camera state on both sides of the bus)
_TARGET_VALID = int(CameraFlags.TARGET_VALID)
_EPISODE_START = int(CameraFlags.EPISODE_START)
_EPISODE_END = int(CameraFlags.EPISODE_END)


class GimbalMode(enum.IntEnum):
    TRACK = 0  # closed-loop tracking by the active controller
    HOLD = 1  # hold the given setpoint (tracking stopped)
    MANUAL = 2  # operator pointing from the ground station
    FAILSAFE = 3  # watchdog: pointing at the prediction, zoomed out to search


class ControllerId(enum.IntEnum):
    PID = 0
    KALMAN = 1
    ONNX = 2


class TrackerState(enum.IntEnum):
    """The camera payload's tracker (it reads pixels; the target flag is its detection)."""

    IDLE = 0  # no target designated
    TRACKING = 1  # detected in its gate this frame
    COASTING = 2  # missed: the gate follows the prediction and grows
    SEARCHING = 3  # missed for longer: a wide search window at reduced resolution


class TrackingState(enum.IntEnum):
    IDLE = 0
    TRACKING = 1
    COASTING = 2  # target not seen, position predicted
    FAILSAFE = 3  # no camera states: watchdog tripped


M = TypeVar("M", bound="Message")


@dataclass(frozen=True)
class Message:
    """Header fields common to every message; subclasses add a body."""

    step_id: int
    sim_time_us: int
    episode: int = 0
    flags: int = 0

    MSG_TYPE: ClassVar[MsgType]
    BODY: ClassVar[struct.Struct]
    # field name -> (low, high), inclusive; float fields not listed must only be finite
    RANGES: ClassVar[dict[str, tuple[float, float]]] = {}
    _HEADER_FIELDS: ClassVar[tuple[str, ...]] = ("step_id", "sim_time_us", "episode", "flags")

    @classmethod
    def body_fields(cls) -> tuple[str, ...]:
        return _layout(cls).names

    @classmethod
    def size(cls) -> int:
        return _layout(cls).wire.size

    def encode(self) -> bytes:
        layout = _layout(type(self))
        body = layout.body(self)
        self._check(body)
        return layout.wire.pack(
            WIRE_VERSION, self.MSG_TYPE, self.flags, self.step_id, self.episode, self.sim_time_us, *body
        )

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        data = bytes(payload)
        wire = _layout(cls).wire
        if len(data) != wire.size:
            raise WireError(f"{cls.__name__}: expected {wire.size} bytes, got {len(data)}")
        version, msg_type, flags, step_id, episode, sim_time_us, *body = wire.unpack(data)
        if version != WIRE_VERSION:
            raise WireError(f"{cls.__name__}: unknown wire version {version} (this build speaks {WIRE_VERSION})")
        if msg_type != cls.MSG_TYPE:
            raise WireError(f"{cls.__name__}: message type {msg_type}, expected {int(cls.MSG_TYPE)}")
        msg = cls(step_id, sim_time_us, episode, flags, *body)
        msg._check(body)
        return msg

    def _check(self, body: Sequence[float] | None = None) -> None:
        """Finiteness and ranges of the body's fields (`body`: their values in wire order, when at hand) and of the
        header's."""
        layout = _layout(type(self))
        for (key, low, high), value in zip(layout.checks, layout.body(self) if body is None else body):
            if value != value or value in (math.inf, -math.inf):  # NaN or inf, without a call per field
                raise WireError(f"{type(self).__name__}.{key} is not finite ({value})")
            if not low <= value <= high:
                raise WireError(f"{type(self).__name__}.{key} = {value} is outside [{low}, {high}]")
        for key in ("step_id", "episode"):
            if not 0 <= getattr(self, key) < 2**32:
                raise WireError(f"{type(self).__name__}.{key} out of range")
        if not 0 <= self.sim_time_us < 2**63:
            raise WireError(f"{type(self).__name__}.sim_time_us out of range")
        if not 0 <= self.flags < 2**16:
            raise WireError(f"{type(self).__name__}.flags out of range")


class _Layout(NamedTuple):
    """A message class's wire layout, worked out once (this is the hot path)."""

    names: tuple[str, ...]  # the body's fields, in wire order
    checks: tuple[tuple[str, float, float], ...]  # (name, low, high) of each
    body: Callable[[Message], tuple]  # a message's body values, in wire order
    wire: struct.Struct  # header and body as one struct: the same bytes as HEADER's followed by BODY's


_LAYOUTS: dict[type, _Layout] = {}


def _layout(cls: type[Message]) -> _Layout:
    found = _LAYOUTS.get(cls)
    if found is None:
        names = tuple(f.name for f in fields(cls) if f.name not in cls._HEADER_FIELDS)
        if len(names) < 2:  # attrgetter of one name returns the value, not a tuple
            raise TypeError(f"{cls.__name__}: a message body has at least two fields")
        if not cls.BODY.format.startswith("<"):
            raise TypeError(f"{cls.__name__}: BODY must be little-endian with standard sizes ('<'), as HEADER is")
        checks = tuple((n, *cls.RANGES.get(n, (-math.inf, math.inf))) for n in names)
        # both formats are little-endian with standard sizes ("<"): no alignment padding between them
        wire = struct.Struct(HEADER.format + cls.BODY.format.removeprefix("<"))
        found = _LAYOUTS[cls] = _Layout(names, checks, operator.attrgetter(*names), wire)
    return found


_ANGLE = (-360.0, 360.0)
_ZOOM = (1.0, 1000.0)
_PIXELS = (-1.0e5, 1.0e5)
_PROB = (0.0, 1.0)


@dataclass(frozen=True)
class CameraState(Message):
    """sim → controller: the gimbal's measured state and what the camera's tracker reports."""

    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    roll_deg: float = 0.0
    zoom: float = 50.0
    target_x_px: float = 0.0  # target centroid from the image centre, x right (valid with TARGET_VALID)
    target_y_px: float = 0.0  # y down
    target_area_px: float = 0.0
    recognition_prob: float = 0.0  # p̄ of the image-based recognizer (valid with RECOGNITION_VALID)
    tracker_state: int = TrackerState.IDLE  # the camera tracker's state (TrackerState)

    MSG_TYPE: ClassVar[MsgType] = MsgType.CAMERA_STATE
    BODY: ClassVar[struct.Struct] = struct.Struct("<8fB3x")
    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "pitch_deg": _ANGLE,
        "yaw_deg": _ANGLE,
        "roll_deg": _ANGLE,
        "zoom": _ZOOM,
        "target_x_px": _PIXELS,
        "target_y_px": _PIXELS,
        "target_area_px": (0.0, 1.0e8),
        "recognition_prob": _PROB,
        "tracker_state": (0, max(TrackerState)),
    }

    @property
    def gimbal(self) -> np.ndarray:
        """The measured gimbal state [4]: pitch_deg, yaw_deg, roll_deg, zoom (float64)."""
        return np.array([self.pitch_deg, self.yaw_deg, self.roll_deg, self.zoom], dtype=np.float64)

    @property
    def target_offset_px(self) -> np.ndarray:
        """The tracker's target centroid [2] from the image centre (x right, y down), pixels."""
        return np.array([self.target_x_px, self.target_y_px], dtype=np.float64)

    @property
    def target_valid(self) -> bool:
        return bool(self.flags & _TARGET_VALID)

    @property
    def episode_start(self) -> bool:
        return bool(self.flags & _EPISODE_START)

    @property
    def episode_end(self) -> bool:
        return bool(self.flags & _EPISODE_END)


@dataclass(frozen=True)
class UavState(Message):
    """sim → controller: the UAV's navigation solution in the local NED frame (the autopilot's)."""

    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    vn_mps: float = 0.0
    ve_mps: float = 0.0
    vd_mps: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    airspeed_mps: float = 0.0
    alt_agl_m: float = 0.0

    MSG_TYPE: ClassVar[MsgType] = MsgType.UAV_STATE
    BODY: ClassVar[struct.Struct] = struct.Struct("<3d8f")
    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "north_m": (-1e7, 1e7),
        "east_m": (-1e7, 1e7),
        "down_m": (-1e5, 1e4),
        "vn_mps": (-500.0, 500.0),
        "ve_mps": (-500.0, 500.0),
        "vd_mps": (-500.0, 500.0),
        "roll_rad": (-math.pi, math.pi),
        "pitch_rad": (-math.pi / 2, math.pi / 2),
        "yaw_rad": (-2 * math.pi, 2 * math.pi),
        "airspeed_mps": (0.0, 500.0),
        "alt_agl_m": (-1e3, 1e5),
    }


@dataclass(frozen=True)
class GimbalCmd(Message):
    """controller → sim: absolute gimbal setpoints answering the camera state with the same step_id."""

    mode: int = GimbalMode.TRACK
    controller: int = ControllerId.KALMAN
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    roll_deg: float = 0.0
    zoom: float = 50.0

    MSG_TYPE: ClassVar[MsgType] = MsgType.GIMBAL_CMD
    BODY: ClassVar[struct.Struct] = struct.Struct("<BB2x4f")
    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "mode": (0, max(GimbalMode)),
        "controller": (0, max(ControllerId)),
        "pitch_deg": _ANGLE,
        "yaw_deg": _ANGLE,
        "roll_deg": _ANGLE,
        "zoom": _ZOOM,
    }

    @classmethod
    def from_setpoint(
        cls, step_id: int, sim_time_us: int, episode: int, mode: int, controller: int, setpoint: np.ndarray
    ) -> GimbalCmd:
        """A command carrying the gimbal setpoint [4] (pitch_deg, yaw_deg, roll_deg, zoom)."""
        pitch, yaw, roll, zoom = (float(v) for v in setpoint)
        return cls(
            step_id,
            sim_time_us,
            episode=episode,
            mode=mode,
            controller=controller,
            pitch_deg=pitch,
            yaw_deg=yaw,
            roll_deg=roll,
            zoom=zoom,
        )

    @property
    def setpoint(self) -> np.ndarray:
        """The gimbal setpoint [4]: pitch_deg, yaw_deg, roll_deg, zoom (float64)."""
        return np.array([self.pitch_deg, self.yaw_deg, self.roll_deg, self.zoom], dtype=np.float64)


@dataclass(frozen=True)
class ControllerStatus(Message):
    """controller → anyone: tracking state and health counters, one per control step."""

    tracking: int = TrackingState.IDLE
    controller: int = ControllerId.KALMAN
    fallback_active: int = 0
    recognition_prob: float = 0.0
    cle_px: float = 0.0
    decision_time_us: float = 0.0
    rx_rejected: int = 0
    cmds_sent: int = 0
    watchdog_trips: int = 0
    fallbacks: int = 0

    MSG_TYPE: ClassVar[MsgType] = MsgType.CONTROLLER_STATUS
    BODY: ClassVar[struct.Struct] = struct.Struct("<BBBx3f4I")
    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "tracking": (0, max(TrackingState)),
        "controller": (0, max(ControllerId)),
        "fallback_active": (0, 1),
        "recognition_prob": _PROB,
        "cle_px": (0.0, 1.0e6),
        "decision_time_us": (0.0, 1.0e9),
        "rx_rejected": (0, 2**32 - 1),
        "cmds_sent": (0, 2**32 - 1),
        "watchdog_trips": (0, 2**32 - 1),
        "fallbacks": (0, 2**32 - 1),
    }


MESSAGES: dict[MsgType, type[Message]] = {m.MSG_TYPE: m for m in (CameraState, UavState, GimbalCmd, ControllerStatus)}


class StepGate:
    """Rejects stale or repeated step ids on one stream; a new episode number starts a new sequence."""

    def __init__(self) -> None:
        self._last: tuple[int, int] | None = None

    def admit(self, msg: Message) -> None:
        key = (msg.episode, msg.step_id)
        if self._last is not None and key <= self._last:
            raise WireError(
                f"{type(msg).__name__}: stale or repeated step (episode {msg.episode}, step {msg.step_id}) "
                f"after (episode {self._last[0]}, step {self._last[1]})"
            )
        self._last = key

    def reset(self) -> None:
        self._last = None

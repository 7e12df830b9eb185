"""What every MAVLink speaker of KURL shares: dialect, ids, signing, UDP plumbing, parsing, unit conversions.

Three processes speak MAVLink 2 (dialect `common`): the simulator as the autopilot (sim_bridge, 1:1), the
onboard controller as the gimbal/camera (firmware_sim, 1:100) and the ground station (255:190). They must agree
on ids, on the signing rule and on how values are encoded, and the simulator may not import the onboard
computer's package (nor either of them the ground station's), so the common part lives here, in the contract
package. Like kurl_msgs/bus.py with zenoh, this and kurl_msgs.mavlink_services (built on it) are the only kurl_msgs
modules that need pymavlink: `import kurl_msgs` and its other modules stay numpy-only; import them explicitly. See
docs/mavlink.md.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import struct
import time
from collections.abc import Callable, Iterator, Mapping
from typing import TYPE_CHECKING, Any

# Before pymavlink: without it mavutil speaks MAVLink 1, where the gimbal/camera messages (ids > 255) do not
# exist and arrive as UNKNOWN_285.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.quaternion import QuaternionBase

from kurl_msgs.wire import ControllerId

if TYPE_CHECKING:
    from pymavlink import mavutil


def __getattr__(name: str) -> Any:
    """`mavutil` (connections, log readers) loads on first use: the ground station does without its 13 MiB."""
    if name == "mavutil":
        from pymavlink import mavutil

        return mavutil
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ---- who is who ------------------------------------------------------------------------------------------------
VEHICLE_SYSTEM_ID = 1
AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1: the simulator
CAMERA_COMPONENT_ID = mavlink.MAV_COMP_ID_CAMERA  # 100: the onboard controller's gimbal + camera
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190

# ---- the controller choice: parameter KURL_CTRL ------------------------------------------------------------------
CONTROLLER_PARAM = "KURL_CTRL"
CONTROLLER_NAMES: tuple[str, ...] = tuple(c.name.lower() for c in sorted(ControllerId))  # KURL_CTRL 0, 1, 2
CONTROLLER_ALIASES = {"kurl": "onnx"}  # `just hil --controller kurl` runs the ONNX policy

TRACKING_STATES = ("idle", "tracking", "coasting", "failsafe")
STATUSTEXT_LEN = 50  # STATUSTEXT.text: longer texts go in chunks, a shorter chunk ends one

# ---- signing -----------------------------------------------------------------------------------------------------
SIGNING_KEY_ENV = "KURL_MAVLINK_KEY"
SIGNING_EPOCH_S = 1420070400  # MAVLink signing timestamps count 10 µs units since 2015-01-01
# Messages that make the vehicle do something: a vehicle with a key accepts them only with a valid signature.
COMMAND_MESSAGE_IDS = frozenset(
    {
        mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
        mavlink.MAVLINK_MSG_ID_COMMAND_INT,
        mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_SET_PITCHYAW,
        mavlink.MAVLINK_MSG_ID_GIMBAL_MANAGER_SET_ATTITUDE,
        mavlink.MAVLINK_MSG_ID_PARAM_SET,
        mavlink.MAVLINK_MSG_ID_MISSION_COUNT,
        mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
        mavlink.MAVLINK_MSG_ID_SETUP_SIGNING,
    }
)


def parse_signing_key(text: str) -> bytes:
    """A MAVLink 2 signing key from 64 hex digits (32 bytes); ValueError says what is wrong with `text`."""
    try:
        key = bytes.fromhex(text.strip())
    except ValueError as error:
        raise ValueError(f"signing key is not hex: {error}") from None
    if len(key) != 32:
        raise ValueError(f"a MAVLink signing key is 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


def signing_key_from(option: str | None, environ: Mapping[str, str] = os.environ) -> bytes | None:
    """The key from a `--signing-key HEX` option, else from $KURL_MAVLINK_KEY, else None (signing off)."""
    text = option if option is not None else environ.get(SIGNING_KEY_ENV)
    return parse_signing_key(text) if text else None


def signing_timestamp(wall_time_s: float | None = None) -> int:
    """The signing timestamp for now: wall-clock time by the standard (it guards against replay), never sim time."""
    now_s = time.time() if wall_time_s is None else wall_time_s
    return int((max(now_s, SIGNING_EPOCH_S) - SIGNING_EPOCH_S) * 100_000)


def setup_signing(
    mav: mavlink.MAVLink, key: bytes, link_id: int, allow_unsigned: Callable[[int], bool] | None = None
) -> None:
    """Sign what `mav` sends with `key`; what it parses unsigned or badly signed passes only where
    `allow_unsigned(msg_id)` (without one: nothing; right for an object that only packs)."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    # receivers refuse a stream whose timestamps do not increase: start from the wall clock, not from 0
    mav.signing.timestamp = signing_timestamp()
    if allow_unsigned is not None:
        mav.signing.allow_unsigned_callback = lambda _mav, msg_id: allow_unsigned(msg_id)


# ---- transport -----------------------------------------------------------------------------------------------------
def udp_connection(url: str, system_id: int, component_id: int) -> mavutil.mavudp:
    """A MAVLink UDP endpoint: `udpout:HOST:PORT` sends to a ground station, `udpin:HOST:PORT` waits for one."""
    from pymavlink import mavutil

    if not url.startswith(("udpout:", "udpin:")):
        raise ValueError(f"MAVLink url must be udpout:HOST:PORT or udpin:HOST:PORT, got {url!r}")
    return mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id, dialect="common")


class BatchWriter:
    """Collects the packets of one control step so they leave as one UDP datagram (MAVLink allows several per datagram)."""

    def __init__(self, connection: mavutil.mavudp) -> None:
        self._connection = connection
        self._pending = bytearray()

    def write(self, buf: bytes) -> None:
        self._pending.extend(buf)

    def flush(self) -> None:
        if self._pending:
            self._connection.write(bytes(self._pending))
            self._pending.clear()


class VehicleEndpoint:
    """The UDP endpoint of one vehicle component (own socket, own address, as a ground station routes them).

    `mav` packs into a BatchWriter: what is sent between two `flush` calls leaves as one datagram. With a key,
    everything sent is signed and a command-carrying message (COMMAND_MESSAGE_IDS) is only accepted signed.
    """

    def __init__(self, url: str, system_id: int, component_id: int, signing_key: bytes | None = None) -> None:
        self._connection = udp_connection(url, system_id, component_id)
        self._batch = BatchWriter(self._connection)
        self.mav: mavlink.MAVLink = self._connection.mav
        self.mav.file = self._batch
        self.signed = signing_key is not None  # what this component sends is signed
        if signing_key is not None:
            setup_signing(self.mav, signing_key, 0, allow_unsigned=lambda msg_id: msg_id not in COMMAND_MESSAGE_IDS)

    @property
    def local_address(self) -> tuple[str, int]:
        """The (host, port) this component sends from: where a ground station's replies arrive."""
        return self._connection.port.getsockname()

    def flush(self) -> None:
        self._batch.flush()

    def datagrams(self) -> Iterator[bytes]:
        """The datagrams waiting on the socket, without blocking."""
        while True:
            try:
                datagram = self._connection.recv()
            except OSError:
                return  # e.g. ICMP port unreachable surfacing as an error: nothing to read
            if not datagram:
                return
            yield bytes(datagram)

    def close(self) -> None:
        self._batch.flush()
        self._connection.close()


def _verify_then_check_timestamp(parser: mavlink.MAVLink) -> Callable[[bytearray, int, int], bool]:
    """A `check_signature` for `parser` that verifies the signature before it looks at, or records, the timestamp.

    pymavlink's own records a stream's timestamp before it checks the signature, so one forged packet with a far-future
    timestamp and the ground station's (link, system, component) makes every genuine command after it a "replay": a
    denial of service by anyone on the link, without the key (found by tests/test_fuzz.py). The rules are the
    standard's: timestamps increase per stream; a new stream may be at most a minute behind our clock.
    """
    unpack = parser.mav_sign_unpacker.unpack

    def check_signature(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        signing = parser.signing
        expected = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        low, high = unpack(msgbuf[-12:-6])
        timestamp = low + (high << 32)
        stream = (msgbuf[-13], src_system, src_component)
        last = signing.stream_timestamps.get(stream)
        if (last is not None and timestamp <= last) or (last is None and timestamp + 6_000_000 < signing.timestamp):
            return False
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True

    return check_signature


class DatagramParser:
    """Parses one UDP datagram at a time; never raises, and a truncated packet never spills into the next datagram."""

    def __init__(self, signing: mavlink.MAVLinkSigning | None = None) -> None:
        self._signing = signing
        self._parser = self._new_parser()

    def _new_parser(self) -> mavlink.MAVLink:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True  # garbage becomes BAD_DATA instead of an exception
        if self._signing is not None:
            parser.signing = self._signing  # shared with the sender: one stream-timestamp table per link
            parser.check_signature = _verify_then_check_timestamp(parser)
        return parser

    def parse(self, datagram: bytes) -> tuple[list[mavlink.MAVLink_message], list[mavlink.MAVLink_bad_data]]:
        """(decoded messages, bad packets) of one datagram; a trailing partial packet counts as one bad packet."""
        try:
            decoded = self._parser.parse_buffer(datagram) or []
        except Exception as error:  # a network boundary: nothing a peer sends may raise here
            decoded = [mavlink.MAVLink_bad_data(bytearray(datagram), f"parser error: {error}")]
            self._parser = self._new_parser()
        if self._parser.buf_len() > 0:
            # the rest of that packet is not coming (UDP): a fresh parser, or it would be glued to the next datagram
            decoded.append(mavlink.MAVLink_bad_data(bytearray(), "truncated packet"))
            self._parser = self._new_parser()
        good = [m for m in decoded if m.get_type() != "BAD_DATA"]
        bad = [m for m in decoded if m.get_type() == "BAD_DATA"]
        return good, bad


class Periodic:
    """Rate limiter on simulation time: due once per period, without drift, restarting if time goes back."""

    JITTER_US = 1_000  # sim times are rounded to µs; don't skip a slot for a 1 µs shortfall

    def __init__(self, period_us: int) -> None:
        self.period_us = period_us
        self._next_us: int | None = None

    def due(self, sim_time_us: int) -> bool:
        if self._next_us is None or not self._next_us - self.period_us <= sim_time_us < self._next_us + self.period_us:
            # first call, time went back (a new episode) or a gap of over a period: restart the schedule here
            self._next_us = sim_time_us + self.period_us
            return True
        if sim_time_us < self._next_us - self.JITTER_US:
            return False
        self._next_us += self.period_us
        return True


# ---- encodings -----------------------------------------------------------------------------------------------------
def euler_deg_to_quaternion(roll_deg: float, pitch_deg: float, yaw_deg: float) -> list[float]:
    """[w, x, y, z] of the aerospace ZYX rotation, the order of both MAVLink and kurl_msgs.geometry."""
    return [
        float(v) for v in QuaternionBase([math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg)]).q
    ]


GIMBAL_LOCK_RAD = 1.0e-3  # within this of ±90° pitch, roll and yaw are one axis: all of it is yaw (as pymavlink)


def quaternion_to_euler_deg(q: list[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees of a [w, x, y, z] quaternion, aerospace ZYX order, normalised first; NaNs for one
    that is not a rotation (a component not finite, or all zero); within GIMBAL_LOCK_RAD of ±90° pitch, roll is 0 and
    yaw carries the rotation about the vertical. pymavlink's QuaternionBase.euler written out on floats (its direction
    cosines and clamp), which asserted a unit quaternion: one a peer sent rounded or unset (NaN) raised AssertionError in
    the ground station's receive loop. 30 times cheaper, per gimbal attitude message."""
    a, b, c, d = (float(v) for v in q)
    norm = math.sqrt(a * a + b * b + c * c + d * d)
    if not (math.isfinite(norm) and norm > 0.0):
        return math.nan, math.nan, math.nan
    a, b, c, d = a / norm, b / norm, c / norm, d / norm
    a_sq, b_sq, c_sq, d_sq = a * a, b * b, c * c, d * d
    dcm_00, dcm_01, dcm_02 = a_sq + b_sq - c_sq - d_sq, 2 * (b * c - a * d), 2 * (a * c + b * d)
    dcm_10, dcm_11, dcm_12 = 2 * (b * c + a * d), a_sq - b_sq + c_sq - d_sq, 2 * (c * d - a * b)
    dcm_20, dcm_21, dcm_22 = 2 * (b * d - a * c), 2 * (a * b + c * d), a_sq - b_sq - c_sq + d_sq
    pitch = math.asin(min(1.0, max(-1.0, -dcm_20)))
    if abs(pitch - math.pi / 2) < GIMBAL_LOCK_RAD:  # looking straight up: yaw − roll is what is defined
        roll, yaw = 0.0, math.atan2(dcm_12 - dcm_01, dcm_02 + dcm_11)
    elif abs(pitch + math.pi / 2) < GIMBAL_LOCK_RAD:  # straight down: yaw + roll (pymavlink uses the case above's
        # formula here, whose terms cancel: its yaw of a nadir-pointing gimbal is rounding noise)
        roll, yaw = 0.0, math.atan2(-dcm_01 - dcm_12, dcm_11 - dcm_02)
    else:
        roll, yaw = math.atan2(dcm_21, dcm_22), math.atan2(dcm_10, dcm_00)
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def zoom_to_percent(zoom: float, zoom_range: tuple[float, float]) -> float:
    """CAMERA_SETTINGS.zoomLevel: the zoom as 0-100 % of the camera's range."""
    low, high = zoom_range
    return min(100.0, max(0.0, 100.0 * (zoom - low) / (high - low)))


def percent_to_zoom(percent: float, zoom_range: tuple[float, float]) -> float:
    """The absolute zoom at `percent` of the camera's range (MAV_CMD_SET_CAMERA_ZOOM, ZOOM_TYPE_RANGE)."""
    low, high = zoom_range
    return low + (high - low) * percent / 100.0


def tracking_status_flags(tracking: str) -> int:
    """CAMERA_TRACKING_STATUS_FLAGS for one of TRACKING_STATES."""
    return {
        "idle": mavlink.CAMERA_TRACKING_STATUS_FLAGS_IDLE,
        "tracking": mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE,
        # the tracker is still on, the target is obscured and its position predicted
        "coasting": mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE | mavlink.CAMERA_TRACKING_STATUS_FLAGS_COASTING,
        # watchdog: no camera states; the gimbal points at the prediction, zoomed out
        "failsafe": mavlink.CAMERA_TRACKING_STATUS_FLAGS_ERROR | mavlink.CAMERA_TRACKING_STATUS_FLAGS_COASTING,
    }[tracking]


def tracking_state(flags: int) -> str:
    """The inverse of tracking_status_flags, for any flags a camera may send: the most serious condition wins."""
    if flags & mavlink.CAMERA_TRACKING_STATUS_FLAGS_ERROR:
        return "failsafe"
    if flags & mavlink.CAMERA_TRACKING_STATUS_FLAGS_COASTING:
        return "coasting"
    if flags & mavlink.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE:
        return "tracking"
    return "idle"


def controller_param_value(controller: str) -> float:
    """KURL_CTRL value of a controller name or alias; -1 for a name this build does not know."""
    name = CONTROLLER_ALIASES.get(controller.lower(), controller.lower())
    return float(CONTROLLER_NAMES.index(name)) if name in CONTROLLER_NAMES else -1.0


# ---- parameter values on the wire ------------------------------------------------------------------------------------
# PARAM_VALUE/PARAM_SET carry every value in a float field. KURL encodes integer parameters byte-wise (the value's bytes
# in the float's, MAVLink's default and what QGroundControl decodes for non-ArduPilot autopilots) and says so in
# AUTOPILOT_VERSION (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).
CONTROLLER_PARAM_TYPE = mavlink.MAV_PARAM_TYPE_INT8
# integer type -> (struct format of its bytes, little-endian as MAVLink's union holds them, the values it holds)
_PARAM_INTEGERS = {
    mavlink.MAV_PARAM_TYPE_UINT8: ("<B", (0, 2**8 - 1)), mavlink.MAV_PARAM_TYPE_INT8: ("<b", (-(2**7), 2**7 - 1)),
    mavlink.MAV_PARAM_TYPE_UINT16: ("<H", (0, 2**16 - 1)), mavlink.MAV_PARAM_TYPE_INT16: ("<h", (-(2**15), 2**15 - 1)),
    mavlink.MAV_PARAM_TYPE_UINT32: ("<I", (0, 2**32 - 1)), mavlink.MAV_PARAM_TYPE_INT32: ("<i", (-(2**31), 2**31 - 1)),
}  # fmt: skip
PARAM_INTEGER_RANGES = {kind: limits for kind, (_, limits) in _PARAM_INTEGERS.items()}


def is_integer_param(param_type: int) -> bool:
    return param_type in _PARAM_INTEGERS


def encode_param_value(value: float, param_type: int) -> float:
    """The PARAM_VALUE/PARAM_SET float for `value` of `param_type`: byte-wise for integers, the value for REAL32.
    ValueError for an integer type that cannot hold `value` or a type KURL does not carry (64-bit ones)."""
    if param_type == mavlink.MAV_PARAM_TYPE_REAL32:
        return float(value)
    if param_type not in _PARAM_INTEGERS:
        raise ValueError(f"parameter type {enum_name('MAV_PARAM_TYPE', param_type)} is not supported")
    fmt, (low, high) = _PARAM_INTEGERS[param_type]
    if not (math.isfinite(value) and value == int(value) and low <= value <= high):
        raise ValueError(f"{value} is not a {enum_name('MAV_PARAM_TYPE', param_type)}")
    return struct.unpack("<f", struct.pack(fmt, int(value)).ljust(4, b"\0"))[0]


def decode_param_value(raw: float, param_type: int) -> float:
    """The value a PARAM_VALUE/PARAM_SET float of `param_type` carries (inverse of encode_param_value); NaN for a type
    KURL does not carry. Never raises: the float comes from a peer.

    An 8- or 16-bit integer encoded byte-wise leaves the float's upper bytes zero, which a C-cast nonzero integer never
    does (its exponent is there): such a value is read as the C-cast number it is, so a ground station that casts
    (ArduPilot's convention) still sets the value it means.
    """
    if param_type == mavlink.MAV_PARAM_TYPE_REAL32:
        return float(raw)
    if param_type not in _PARAM_INTEGERS:
        return math.nan
    fmt, (low, high) = _PARAM_INTEGERS[param_type]
    try:
        data = struct.pack("<f", raw)
    except (OverflowError, struct.error, TypeError):
        return math.nan
    width = struct.calcsize(fmt)
    if any(data[width:]):
        return float(raw) if math.isfinite(raw) and raw == int(raw) and low <= raw <= high else math.nan
    return float(struct.unpack(fmt, data[:width])[0])


def yaw_frame(flags: int) -> str:
    """ "earth" or "vehicle": the frame of a gimbal manager command's yaw. YAW_IN_EARTH_FRAME / YAW_IN_VEHICLE_FRAME
    say it; without either the older rule applies: YAW_LOCK means earth frame."""
    if flags & mavlink.GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME:
        return "earth"
    if flags & mavlink.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME:
        return "vehicle"
    return "earth" if flags & mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK else "vehicle"


def command_params(msg: mavlink.MAVLink_message) -> tuple[float, ...]:
    """The seven parameters of a COMMAND_LONG or COMMAND_INT (which carries params 5-7 as x, y, z)."""
    if msg.get_type() == "COMMAND_LONG":
        return (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
    return (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)


# ---- PROTOCOL_VERSION (300) ------------------------------------------------------------------------------------------
class MAVLink_protocol_version_message(mavlink.MAVLink_message):  # noqa: N801 (pymavlink's naming)
    """PROTOCOL_VERSION, which this pymavlink's `common` lacks (the standard has since deprecated it) while ground
    stations still ask for it when they connect; laid out as the message definition gives it (CRC extra 217)."""

    id = 300
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {}
    native_format = bytearray(b"<HHHBB")
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, 8, 8]
    array_lengths = [0, 0, 0, 8, 8]
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")
    instance_field = None
    instance_offset = -1

    def __init__(
        self, version: int, min_version: int, max_version: int, spec_version_hash: Any = (0,) * 8,
        library_version_hash: Any = (0,) * 8,
    ) -> None:  # fmt: skip
        super().__init__(self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field, self._instance_offset = self.instance_field, self.instance_offset
        self.version, self.min_version, self.max_version = version, min_version, max_version
        self.spec_version_hash, self.library_version_hash = list(spec_version_hash), list(library_version_hash)

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        fields = self.unpacker.pack(
            self.version, self.min_version, self.max_version, *self.spec_version_hash, *self.library_version_hash
        )
        return self._pack(mav, self.crc_extra, fields, force_mavlink1=force_mavlink1)


MAVLINK_MSG_ID_PROTOCOL_VERSION = MAVLink_protocol_version_message.id
mavlink.mavlink_map.setdefault(MAVLINK_MSG_ID_PROTOCOL_VERSION, MAVLink_protocol_version_message)  # parsers decode it


def controller_label(param_value: float) -> str:
    """The controller a KURL_CTRL value names, or "unknown (VALUE)" (a newer build's choice, -1, NaN)."""
    if not math.isfinite(param_value):
        return f"unknown ({param_value})"  # round() would raise: a peer's garbage must not stop a ground station
    index = round(param_value)
    return CONTROLLER_NAMES[index] if 0 <= index < len(CONTROLLER_NAMES) else f"unknown ({index})"


def char_field(value: str | bytes) -> str:
    """A MAVLink char[] field (param_id, name, text) as text: pymavlink gives str or bytes, NUL-padded or not."""
    text = value.decode("utf-8", "replace") if isinstance(value, bytes) else value
    return text.rstrip("\x00")


def enum_name(enum: str, value: int) -> str:
    """A value's name in a `common` enum without the enum's prefix (enum_name("MAV_RESULT", 2) == "DENIED")."""
    entry = mavlink.enums[enum].get(value)
    if entry is None or entry.name.endswith("_ENUM_END"):
        return str(value)
    return entry.name.removeprefix(f"{enum}_")

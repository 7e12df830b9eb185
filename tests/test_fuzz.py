"""Bad input to every decoder: Zenoh wire structs, the controller's receive path, MAVLink commands, configuration
files, command-line values, ONNX model files, and random bytes on the ground station's UDP port.

Each property runs twice: a short budget in CI, and `@pytest.mark.slow` with 100,000 cases (`just test-slow`).
The property is the same everywhere: a clear error (the decoder's own exception type) or a value that passes every
check, never any other exception, and nothing acted upon that failed a check.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import itertools
import math
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")

import firmware_sim.__main__ as firmware_main
import sim_bridge.__main__ as sim_main
from firmware_sim.controllers import ModelError, OnnxPolicyController, make_controller
from firmware_sim.mavlink_camera import CONTROLLER_NAMES, CameraComponent
from firmware_sim.onboard import OnboardController
from firmware_sim.settings import settings_from_args
from ground_station.link import mavlink
from ground_station.telemetry import TelemetryState
from ground_station.tlog import read_tlog
from kurl_msgs.config import ConfigError, KurlConfig, load_config
from kurl_msgs.security import SecurityError
from kurl_msgs.wire import (
    HEADER,
    MESSAGES,
    CameraFlags,
    CameraState,
    ControllerStatus,
    GimbalCmd,
    Message,
    UavState,
    WireError,
)
from tests.mavproxy_helper import free_udp_port
from tests.onnx_fixtures import build_gru_policy

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]
SLOW_CASES = 100_000
KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
_COMMON = {"deadline": None, "database": None, "suppress_health_check": list(HealthCheck), "derandomize": False}


def fuzz(strategy: st.SearchStrategy, ci_cases: int):
    """Two tests from one property: `ci_cases` examples, and a slow one with SLOW_CASES."""

    def wrap(check):
        fast = settings(max_examples=ci_cases, **_COMMON)(given(strategy)(check))
        slow = pytest.mark.slow(settings(max_examples=SLOW_CASES, **_COMMON)(given(strategy)(check)))
        return fast, slow

    return wrap


CFG = load_config()


# ---- Zenoh wire structs ------------------------------------------------------------------------------------------
def valid_message(cls: type[Message]) -> st.SearchStrategy[bytes]:
    """Encodings of well-formed messages of `cls`, every field anywhere in its range."""
    fields = {}
    for f in dataclasses.fields(cls):
        low, high = cls.RANGES.get(f.name, (-1e6, 1e6))
        if f.name in ("step_id", "episode"):
            fields[f.name] = st.integers(0, 2**32 - 1)
        elif f.name == "sim_time_us":
            fields[f.name] = st.integers(0, 2**63 - 1)
        elif f.name == "flags":
            fields[f.name] = st.integers(0, 2**16 - 1)
        elif f.type in ("int", int):
            fields[f.name] = st.integers(int(low), int(high))
        else:  # float32 on the wire: draw what float32 holds, inside the range (±π itself is not a float32)
            lo, hi = np.float32(low), np.float32(high)  # compared as float64: numpy would compare in float32
            lo = lo if float(lo) >= low else np.nextafter(lo, np.float32(np.inf))
            hi = hi if float(hi) <= high else np.nextafter(hi, np.float32(-np.inf))
            fields[f.name] = st.floats(float(lo), float(hi), width=32)
    return st.builds(lambda **kw: cls(**kw).encode(), **fields)


def mutated(payloads: st.SearchStrategy[bytes]) -> st.SearchStrategy[bytes]:
    """Payloads with bytes overwritten, cut short or extended."""

    @st.composite
    def build(draw) -> bytes:
        data = bytearray(draw(payloads))
        for _ in range(draw(st.integers(1, 4))):
            kind = draw(st.sampled_from(("poke", "poke", "float", "cut", "grow")))
            if kind == "poke" and data:
                data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
            elif kind == "float" and len(data) >= HEADER.size + 4:
                at = draw(st.integers(HEADER.size, len(data) - 4))
                struct.pack_into("<f", data, at, draw(st.sampled_from((math.nan, math.inf, -math.inf, 3e38, -1e9))))
            elif kind == "cut" and data:
                del data[draw(st.integers(0, len(data) - 1)) :]
            else:
                data += draw(st.binary(min_size=1, max_size=8))
        return bytes(data)

    return build()


def wire_payloads(cls: type[Message]) -> st.SearchStrategy[bytes]:
    others = st.sampled_from(list(MESSAGES.values())).flatmap(valid_message)  # another type's valid message
    return st.one_of(st.binary(max_size=2 * cls.size()), mutated(valid_message(cls)), others, valid_message(cls))


def check_wire(cls: type[Message], payload: bytes) -> None:
    try:
        msg = cls.decode(payload)
    except WireError:
        return
    # what decodes is a message of this type with every field finite and in range, and it survives a round trip
    assert type(msg) is cls and len(payload) == cls.size()
    for name in cls.body_fields():
        value = getattr(msg, name)
        low, high = cls.RANGES.get(name, (-math.inf, math.inf))
        assert math.isfinite(value) and low <= value <= high
    assert cls.decode(msg.encode()) == msg


def _wire_tests(cls: type[Message]):
    def check(payload: bytes) -> None:
        check_wire(cls, payload)

    check.__name__ = f"check_{cls.__name__}"
    return fuzz(wire_payloads(cls), 300)(check)


test_camera_state_decoder, test_camera_state_decoder_100k = _wire_tests(CameraState)
test_uav_state_decoder, test_uav_state_decoder_100k = _wire_tests(UavState)
test_gimbal_cmd_decoder, test_gimbal_cmd_decoder_100k = _wire_tests(GimbalCmd)
test_controller_status_decoder, test_controller_status_decoder_100k = _wire_tests(ControllerStatus)


# ---- the controller's receive path ---------------------------------------------------------------------------------
_ONBOARD = OnboardController(CFG, make_controller("kalman", CFG), time_scale=1.0)


def camera_payloads() -> st.SearchStrategy[bytes]:
    start = st.builds(
        lambda p: p[:2] + struct.pack("<H", CameraFlags.EPISODE_START) + p[4:], valid_message(CameraState)
    )
    return st.one_of(st.binary(max_size=80), mutated(valid_message(CameraState)), valid_message(CameraState), start)


@fuzz(camera_payloads(), 300)
def check_onboard(payload: bytes) -> None:
    onboard, c = _ONBOARD, _ONBOARD.counters
    before = (c.rx_rejected, c.cmds_sent, c.controller_faults)
    cmd = onboard.on_camera_state(payload, now=time.monotonic())
    if cmd is None:  # refused: counted, and the controller was not asked
        assert (c.rx_rejected, c.cmds_sent) == (before[0] + 1, before[1])
        return
    # accepted: exactly one answer, finite (GimbalCmd.encode checks) and within the gimbal's limits
    assert c.rx_rejected == before[0] and c.cmds_sent == before[1] + 1
    GimbalCmd.decode(cmd.encode())
    g = CFG.gimbal
    assert g.pitch_limits_deg[0] <= cmd.pitch_deg <= g.pitch_limits_deg[1]
    assert CFG.camera.zoom_min <= cmd.zoom <= CFG.camera.zoom_max


test_controller_receive_path, test_controller_receive_path_100k = check_onboard


# ---- MAVLink commands ------------------------------------------------------------------------------------------------
_HANDLED = (
    mavlink.MAV_CMD_CAMERA_TRACK_POINT, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, mavlink.MAV_CMD_SET_CAMERA_ZOOM,
    mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, mavlink.MAV_CMD_REQUEST_MESSAGE,
    mavlink.MAV_CMD_REQUEST_CAMERA_INFORMATION,
)  # fmt: skip
_any_float = st.one_of(st.floats(width=32), st.sampled_from((0.0, 0.5, 1.0, 50.0, 100.0, -1.0, 2.0, 260.0)))
_target = st.tuples(st.sampled_from((0, 1, 2, 255)), st.sampled_from((0, 100, 1, 154)))


def _packed(msg, seq: int, key: bytes | None) -> bytes:
    sender = mavlink.MAVLink(None, 255, 190)
    sender.seq = seq
    if key is not None:
        sender.signing.secret_key, sender.signing.sign_outgoing, sender.signing.link_id = key, True, 1
        sender.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return bytes(msg.pack(sender))


@st.composite
def mavlink_datagram(draw, keys: tuple[bytes | None, ...] = (None, KEY, bytes(32))) -> bytes:
    """One datagram: random bytes, or well-framed command messages with arbitrary fields signed with one of `keys`
    (None: unsigned), maybe damaged."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.binary(min_size=1, max_size=300))
    packets = []
    for _ in range(draw(st.integers(1, 3))):
        system, component = draw(_target)
        kind = draw(st.sampled_from(("long", "int", "pitchyaw", "param")))
        command = draw(st.one_of(st.sampled_from(_HANDLED), st.integers(0, 65535)))
        params = [draw(_any_float) for _ in range(7)]
        if kind == "long":
            msg = mavlink.MAVLink_command_long_message(system, component, command, draw(st.integers(0, 255)), *params)
        elif kind == "int":
            msg = mavlink.MAVLink_command_int_message(
                system, component, 0, command, 0, 0, *params[:4], draw(st.integers(-2**31, 2**31 - 1)),
                draw(st.integers(-2**31, 2**31 - 1)), params[6],
            )  # fmt: skip
        elif kind == "pitchyaw":
            msg = mavlink.MAVLink_gimbal_manager_set_pitchyaw_message(
                system, component, draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 255)), *params[:4]
            )
        else:
            name = draw(st.sampled_from((b"KURL_CTRL", b"KURL_CTR", b"", b"\xff\xfe")))
            msg = mavlink.MAVLink_param_set_message(system, component, name, params[0], draw(st.integers(0, 255)))
        key = draw(st.sampled_from(keys))
        raw = bytearray(_packed(msg, draw(st.integers(0, 255)), key))
        if draw(st.booleans()):
            raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(0, 255))
        packets.append(bytes(raw))
    return b"".join(packets)


class MavlinkTarget:
    """A CameraComponent listening on a UDP port, and a socket that sends it datagrams and swallows its answers."""

    def __init__(self, signing_key: bytes | None) -> None:
        self.camera = CameraComponent("udpin:127.0.0.1:0", signing_key=signing_key)
        self.address = ("127.0.0.1", self.camera.local_address[1])
        self.sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sender.setblocking(False)

    def deliver(self, datagram: bytes) -> list:
        self.sender.sendto(datagram, self.address)
        commands = self.camera.poll()
        with contextlib.suppress(BlockingIOError):
            while self.sender.recv(65535):
                pass
        return commands


_UNSIGNED, _SIGNED = MavlinkTarget(None), MavlinkTarget(KEY)


def check_command(command) -> None:
    values = command.values
    if command.kind == "track_point":
        assert all(0.0 <= values[k] <= 1.0 for k in ("x", "y", "radius"))
    elif command.kind == "set_zoom":
        assert 0.0 <= values["zoom_percent"] <= 100.0 and CFG.camera.zoom_min <= values["zoom"] <= CFG.camera.zoom_max
    elif command.kind == "set_pitch_yaw":
        assert math.isfinite(values["pitch_deg"]) and math.isfinite(values["yaw_deg"])
        assert values["frame"] in ("earth", "vehicle")
    elif command.kind == "select_controller":
        assert values["controller"] in CONTROLLER_NAMES
    else:
        assert command.kind == "stop_tracking" and values == {}


@fuzz(mavlink_datagram(), 300)
def check_mavlink_unsigned(datagram: bytes) -> None:
    for command in _UNSIGNED.deliver(datagram):
        check_command(command)


@fuzz(mavlink_datagram(keys=(None, bytes(32), OTHER_KEY)), 300)
def check_mavlink_signed(datagram: bytes) -> None:
    """With signing on, nothing unsigned or signed with another key gets through, whatever it carries."""
    assert _SIGNED.deliver(datagram) == []


test_mavlink_commands, test_mavlink_commands_100k = check_mavlink_unsigned
test_mavlink_signed_commands, test_mavlink_signed_commands_100k = check_mavlink_signed


@pytest.mark.parametrize("command, params", [
    (mavlink.MAV_CMD_SET_CAMERA_ZOOM, (math.inf, 50.0)),
    (mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, (0.0, 0.0, 0.0, 0.0, math.nan, 0.0, math.nan)),
    (mavlink.MAV_CMD_REQUEST_MESSAGE, (math.nan,)),
], ids=["zoom-type-inf", "gimbal-device-nan", "message-id-nan"])  # fmt: skip
def test_non_finite_integer_parameters_are_refused_not_raised(command, params):
    """Found by the fuzzer: int(NaN) and int(inf) raised out of CameraComponent.poll, killing the control loop."""
    padded = (*params, *([0.0] * (7 - len(params))))
    msg = mavlink.MAVLink_command_long_message(1, 100, command, 0, *padded)
    assert _UNSIGNED.deliver(_packed(msg, 0, None)) == []


def test_a_forged_signature_cannot_lock_the_ground_station_out():
    """Found by the fuzzer: pymavlink records a stream's timestamp before checking the signature, so one forged packet
    from "the ground station" with a far-future timestamp made all its genuine commands replays."""
    target = MavlinkTarget(KEY)
    msg = mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, 0, *[0.0] * 7)
    forged = bytearray(_packed(msg, 0, bytes(32)))  # the ground station's ids and link, a wrong key ...
    forged[-12:-6] = (2**47).to_bytes(6, "little")  # ... and a timestamp some 44 years ahead
    assert target.deliver(bytes(forged)) == [] and target.camera.rejected_bad_signature == 1
    assert [c.kind for c in target.deliver(_packed(msg, 1, KEY))] == ["stop_tracking"]
    replay = _packed(msg, 2, KEY)
    assert [c.kind for c in target.deliver(replay)] == ["stop_tracking"]
    assert target.deliver(replay) == []  # a genuine packet sent twice is still a replay


def test_signed_fuzz_really_signs():
    """The signed property's generator does make commands that a keyed camera accepts (so the property has teeth)."""
    msg = mavlink.MAVLink_command_long_message(1, 100, mavlink.MAV_CMD_CAMERA_STOP_TRACKING, 0, *[0.0] * 7)
    assert [c.kind for c in _SIGNED.deliver(_packed(msg, 0, KEY))] == ["stop_tracking"]
    assert _SIGNED.deliver(_packed(msg, 1, None)) == [] and _SIGNED.deliver(_packed(msg, 2, bytes(32))) == []


# ---- configuration files ---------------------------------------------------------------------------------------------
_SECTIONS = {
    f.name: [g.name for g in dataclasses.fields(type(getattr(KurlConfig(), f.name)))]
    for f in dataclasses.fields(KurlConfig)
}
_scalar = st.one_of(
    st.integers(-(2**63), 2**63 - 1), st.floats(), st.booleans(), st.text(max_size=8),
    st.sampled_from((0, -1, 1, 10**400, 1e308, -0.0, 1e-300)),
)  # fmt: skip
_value = st.one_of(_scalar, st.lists(_scalar, max_size=5), st.dictionaries(st.sampled_from("ab"), _scalar, max_size=2))


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else {math.inf: "inf", -math.inf: "-inf"}.get(v, repr(v))
    if isinstance(v, str):
        return (
            '"' + "".join(c if c.isalnum() or c in " ._-" else f"\\u{ord(c):04x}" for c in v if ord(c) < 0xD800) + '"'
        )
    if isinstance(v, list):
        return "[" + ", ".join(map(_toml, v)) + "]"
    return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"


@st.composite
def config_text(draw) -> str:
    """A TOML document over the real sections and keys (plus unknown ones) with values of any type; sometimes
    damaged text."""
    lines = []
    for name in draw(st.lists(st.sampled_from([*_SECTIONS, "bogus"]), max_size=4, unique=True)):
        lines.append(f"[{name}]")
        for key in draw(st.lists(st.sampled_from([*_SECTIONS.get(name, ["x"]), "nope"]), max_size=4, unique=True)):
            lines.append(f"{key} = {_toml(draw(_value))}")
    text = "\n".join(lines)
    if draw(st.integers(0, 5)) == 0:
        text = draw(st.text(max_size=200)) if draw(st.booleans()) else text[: draw(st.integers(0, len(text)))]
    return text


# module-level (hypothesis's tests take no function-scoped fixtures); a TemporaryDirectory is removed at exit
_CONFIG_DIR = tempfile.TemporaryDirectory(prefix="kurl-fuzz-")
_CONFIG_PATH = Path(_CONFIG_DIR.name) / "kurl.toml"


def _check_loaded(cfg: KurlConfig) -> None:
    """What load_config returns is usable: the invariants its validation promises."""
    assert cfg.time.control_period_s > 0 and cfg.time.episode_steps > 0 and cfg.time.substeps >= 1
    assert 0 < cfg.camera.zoom_min <= cfg.camera.zoom_start <= cfg.camera.zoom_max
    assert 0 < cfg.uav.altitude_agl_m < cfg.uav.slant_range_m


@fuzz(config_text(), 300)
def check_config_process(text: str) -> None:
    """The processes' path: a malformed configuration is a clear error (exit 2 with the reason), never a traceback."""
    _CONFIG_PATH.write_text(text, encoding="utf-8", errors="surrogatepass")
    args = firmware_main.build_parser().parse_args(["--controller", "kalman", "--config", str(_CONFIG_PATH)])
    try:
        settings_ = settings_from_args(args, environ={})
    except (ConfigError, ModelError, SecurityError, ValueError) as exc:
        assert str(exc)
        return
    _check_loaded(settings_.cfg)


test_configuration_files, test_configuration_files_100k = check_config_process


@pytest.mark.parametrize("text", [
    # each once escaped load_config as another exception than ConfigError:
    "[time]\nepisode_steps = 1" + "0" * 400,  # OverflowError from math.isfinite
    "[gimbal]\nroll_limits_deg = [{a = 1}, 2]",  # TypeError from float()
    '[gimbal]\nroll_limits_deg = ["", 2]',  # a plain ValueError from float()
    "[time]\ncontrol_period_s = 0.001\nphysics_rate_hz = 1",  # zero physics steps per control period
    "[time]\ncontrol_period_s = 1.4980776123852632e+306",  # substeps = round(inf): OverflowError (100k-case run)
    "[time]\nepisode_steps = 1" + "0" * 5000,  # tomllib's int() refuses over 4300 digits with a plain ValueError
], ids=["huge-int", "table-in-list", "text-in-list", "zero-substeps", "overflowing-substeps", "over-4300-digits"])  # fmt: skip
def test_load_config_raises_only_config_error(text):
    _CONFIG_PATH.write_text(text)
    with pytest.raises(ConfigError):
        load_config(_CONFIG_PATH)


# ---- command-line values ---------------------------------------------------------------------------------------------
_cli_value = st.one_of(
    st.sampled_from(("0", "-1", "1", "nan", "inf", "-inf", "1e400", "1" + "0" * 400, "", " ", "0x10", "3.5", "uav 1",
                     "tcp/127.0.0.1:7447", "tls/localhost:1", "tcp/1.2.3.4:99999", "kalman", "none", "--", "-x")),
    st.text(max_size=12),
)  # fmt: skip


def _argv(flags: list[str]) -> st.SearchStrategy[list[str]]:
    pair = st.tuples(st.sampled_from(flags), _cli_value).map(list)
    return st.lists(st.one_of(pair, st.tuples(_cli_value).map(list)), max_size=5).map(
        lambda xs: list(itertools.chain.from_iterable(xs))
    )


def _flags(parser: argparse.ArgumentParser) -> list[str]:
    skip = {"-h", "--help", "--config", "--out", "--step-times"}  # files the run would write or read: not values
    return [s for a in parser._actions for s in a.option_strings if s not in skip]


def _parse(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace | None:
    """Parsed arguments, or None when argparse refused them (exit status 2, with the reason on stderr)."""
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            return parser.parse_args(argv)
    except SystemExit as exc:
        assert exc.code == 2 and "error:" in stderr.getvalue()
        return None


_FW_PARSER, _SIM_PARSER = firmware_main.build_parser(), sim_main.build_parser()


@fuzz(_argv(_flags(_FW_PARSER)), 150)
def check_firmware_cli(argv: list[str]) -> None:
    args = _parse(_FW_PARSER, [*argv, "--controller", "kalman"])
    if args is None:
        return
    try:
        s = settings_from_args(args, environ={})
    except (ConfigError, ModelError, SecurityError, ValueError) as exc:
        assert str(exc)
        return
    assert math.isfinite(s.watchdog_s) and s.watchdog_s > 0 and math.isfinite(s.time_scale) and s.time_scale > 0


@fuzz(_argv(_flags(_SIM_PARSER)), 150)
def check_sim_cli(argv: list[str]) -> None:
    args = _parse(_SIM_PARSER, argv)
    if args is None:
        return
    try:
        cfg, _ = sim_main.settings_from_args(args)
    except (ConfigError, SecurityError, ValueError) as exc:
        assert str(exc)
        return
    _check_loaded(cfg)
    assert args.seed >= 0 and math.isfinite(args.wind) and math.isfinite(args.wind_from)
    assert cfg.network.lockstep_timeout_s > 0 and cfg.network.peer_wait_timeout_s > 0


test_firmware_command_line, test_firmware_command_line_100k = check_firmware_cli
test_simulator_command_line, test_simulator_command_line_100k = check_sim_cli


# ---- ONNX model files ------------------------------------------------------------------------------------------------
_MODEL_SCRATCH = tempfile.TemporaryDirectory(prefix="kurl-fuzz-onnx-")
_MODEL_DIR = Path(_MODEL_SCRATCH.name)
_VALID_MODEL = build_gru_policy(_MODEL_DIR / "valid.onnx", CFG).path.read_bytes()
_CAMERA = CameraState(0, 0, flags=int(CameraFlags.TARGET_VALID | CameraFlags.EPISODE_START), pitch_deg=-11.0,
                      zoom=50.0, target_x_px=3.0, target_y_px=-2.0, target_area_px=4.0)  # fmt: skip


@fuzz(st.one_of(st.binary(max_size=400), mutated(st.just(_VALID_MODEL))), 40)
def check_model_file(data: bytes) -> None:
    path = _MODEL_DIR / "candidate.onnx"
    path.write_bytes(data)
    try:
        controller = OnnxPolicyController(CFG, path)
    except ModelError as exc:
        assert str(path) in str(exc)
        return
    # a model that passed every check runs: a finite setpoint, from the policy or from its Kalman fallback
    controller.reset(_CAMERA, None)
    setpoint = controller.step(_CAMERA, None).setpoint
    assert np.isfinite(setpoint).all()


test_onnx_model_files, test_onnx_model_files_100k = check_model_file


# ---- well-formed MAVLink with any field values, into the ground station's state, dashboard and summary ---------------
_INT_RANGES = {"uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1), "uint16_t": (0, 2**16 - 1),
               "int16_t": (-(2**15), 2**15 - 1), "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
               "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1)}  # fmt: skip
# every message kind the ground station reads a field of (TelemetryState's handlers, the summary's series)
_GCS_KINDS = sorted({name[4:] for name in dir(TelemetryState) if name.startswith("_on_")}
                    | {"global_position_int", "gimbal_device_attitude_status", "camera_settings",
                       "camera_tracking_image_status", "named_value_float", "system_time"})  # fmt: skip


def _field_values(kind: str, draw: st.DrawFn) -> list[object]:
    """Values for every field of a `kind` message, in its constructor's order: any float (NaN and ±inf included),
    any integer its type holds, any bytes its char array holds."""
    cls = getattr(mavlink, f"MAVLink_{kind}_message")
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    floats = st.floats(width=32, allow_nan=True, allow_infinity=True)
    values = []
    for name, kind_of in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths[name]
        if kind_of == "char":
            values.append(draw(st.binary(max_size=max(n, 1))))
            continue
        one = floats if kind_of in ("float", "double") else st.integers(*_INT_RANGES[kind_of])
        values.append(draw(st.lists(one, min_size=n, max_size=n)) if n else draw(one))
    return values


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_the_ground_station_reads_any_field_values_without_raising(data):
    # a peer's encoding is valid, its values are anything: the state, the dashboard and the summary never raise
    from ground_station.dashboard import dashboard_text
    from ground_station.summary import compute_metrics, extract_series
    from ground_station.tlog import parse_tlog

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=mavlink.MAV_COMP_ID_GIMBAL)
    state, tlog = TelemetryState(system_id=1), b""
    for k in range(data.draw(st.integers(1, 6))):
        kind = data.draw(st.sampled_from(_GCS_KINDS))
        msg = getattr(mavlink, f"MAVLink_{kind}_message")(*_field_values(kind, data.draw))
        packed = msg.pack(mav)
        state.apply(mav.parse_char(packed), float(k))
        tlog += struct.pack(">Q", 1_000_000 * (k + 1)) + packed
    dashboard_text(state, now_s=10.0)
    contents = parse_tlog(tlog)
    compute_metrics(contents, extract_series(contents))


# ---- random bytes on the ground station's port, through the recorder process -----------------------------------------
def test_recorder_keeps_recording_through_random_bytes(tmp_path):
    port, path = free_udp_port(), tmp_path / "noisy.tlog"
    recorder = subprocess.Popen([PY, "-m", "ground_station", "record", str(path), "--listen", f"udpin:127.0.0.1:{port}"],
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    camera = CameraComponent(f"udpout:127.0.0.1:{port}")
    rng = random.Random(11)
    sent = 0
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as noise:
            deadline = time.monotonic() + 30
            while not (path.exists() and path.stat().st_size) and time.monotonic() < deadline:
                camera.statustext("hello")  # until the recorder is up
                time.sleep(0.05)
            before = len(read_tlog(path).records)
            for k in range(2000):
                noise.sendto(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), ("127.0.0.1", port))
                if k % 20 == 0:
                    camera.statustext(f"still here {sent}")
                    sent += 1
                    time.sleep(0.005)  # noise at ~4,000 datagrams/s: more than a link carries, within UDP buffers
            last = f"still here {sent - 1}"
            deadline = time.monotonic() + 30  # until the recorder has written the last text (it records per datagram)
            while time.monotonic() < deadline and not any(
                r.msg.get_type() == "STATUSTEXT" and r.msg.text == last for r in read_tlog(path).records[before:]
            ):
                time.sleep(0.05)
        recorder.send_signal(signal.SIGTERM)
        _, err = recorder.communicate(timeout=20)
    finally:
        if recorder.poll() is None:
            recorder.kill()
        camera.close()
    assert recorder.returncode == 0, err
    texts = [r.msg.text for r in read_tlog(path).records[before:] if r.msg.get_type() == "STATUSTEXT"]
    assert [t for t in texts if t.startswith("still here")] == [f"still here {i}" for i in range(sent)]


def test_a_model_whose_shape_names_are_not_utf8_is_a_model_error():
    """Found by the 100k-case run: a poked byte in a symbolic dimension's name made reading the input's shape raise
    UnicodeDecodeError outside the load's error handling."""
    data = _VALID_MODEL.replace(b"\x12\x05batch", b"\x12\x05\x00\x00\xc0\x7fh", 1)
    assert data != _VALID_MODEL
    path = _MODEL_DIR / "not-utf8.onnx"
    path.write_bytes(data)
    with pytest.raises(ModelError, match="cannot load policy"):
        OnnxPolicyController(CFG, path)

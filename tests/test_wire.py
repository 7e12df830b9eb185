"""Wire structs: round trips and a clear WireError for everything malformed."""

import math
import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kurl_msgs import keys
from kurl_msgs.wire import (
    HEADER,
    MESSAGES,
    WIRE_VERSION,
    CameraFlags,
    CameraState,
    ControllerStatus,
    GimbalCmd,
    GimbalMode,
    StepGate,
    UavState,
    WireError,
)

SAMPLES = [
    CameraState(
        7,
        700_000,
        episode=2,
        flags=CameraFlags.TARGET_VALID,
        pitch_deg=-11.5,
        yaw_deg=120.25,
        zoom=50.0,
        target_x_px=3.5,
        target_y_px=-2.0,
        target_area_px=6.0,
        recognition_prob=0.125,
    ),
    UavState(
        7,
        700_000,
        north_m=1469.5,
        east_m=-3.25,
        down_m=-300.0,
        vn_mps=1.0,
        ve_mps=45.0,
        yaw_rad=1.5,
        airspeed_mps=45.0,
        alt_agl_m=300.0,
    ),
    GimbalCmd(7, 700_000, mode=GimbalMode.TRACK, pitch_deg=-11.0, yaw_deg=121.0, roll_deg=0.0, zoom=60.0),
    ControllerStatus(7, 700_000, tracking=1, recognition_prob=0.5, cle_px=3.0, decision_time_us=40.0, cmds_sent=8),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    data = msg.encode()
    assert len(data) == type(msg).size()
    assert type(msg).decode(data) == msg
    assert MESSAGES[data[1]] is type(msg)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_wrong_length_version_and_type_are_rejected(msg):
    data = msg.encode()
    with pytest.raises(WireError, match="bytes"):
        type(msg).decode(data[:-1])
    with pytest.raises(WireError, match="bytes"):
        type(msg).decode(data + b"\0")
    with pytest.raises(WireError, match="version"):
        type(msg).decode(bytes([99]) + data[1:])
    other = (
        next(m for m in MESSAGES.values() if m is not type(msg) and m.size() == len(data))
        if any(m is not type(msg) and m.size() == len(data) for m in MESSAGES.values())
        else None
    )
    if other is not None:
        with pytest.raises(WireError, match="type"):
            other.decode(data)


def test_nan_inf_and_out_of_range_are_rejected():
    good = SAMPLES[2].encode()
    body_at = HEADER.size
    for bad in (math.nan, math.inf, -math.inf):
        data = bytearray(good)
        struct.pack_into("<f", data, body_at + 4 + 12, bad)  # zoom
        with pytest.raises(WireError, match="finite"):
            GimbalCmd.decode(bytes(data))
    data = bytearray(good)
    struct.pack_into("<f", data, body_at + 4, 1e4)  # pitch 10000°
    with pytest.raises(WireError, match="outside"):
        GimbalCmd.decode(bytes(data))
    data = bytearray(good)
    data[body_at] = 200  # unknown mode
    with pytest.raises(WireError, match="mode"):
        GimbalCmd.decode(bytes(data))
    with pytest.raises(WireError):
        CameraState(1, 1, recognition_prob=1.5).encode()


def test_step_gate_rejects_stale_and_repeated_steps():
    gate = StepGate()
    gate.admit(CameraState(5, 0, episode=0))
    with pytest.raises(WireError, match="stale or repeated"):
        gate.admit(CameraState(5, 0, episode=0))
    with pytest.raises(WireError, match="stale or repeated"):
        gate.admit(CameraState(4, 0, episode=0))
    gate.admit(CameraState(6, 0, episode=0))
    gate.admit(CameraState(0, 0, episode=1))  # a new episode restarts the step count


def test_keys_are_namespaced_per_uav_and_process():
    assert keys.camera_state("uav1") == "kurl/uav1/sim/camera_state"
    assert keys.gimbal_cmd("uav1") == "kurl/uav1/fw/gimbal_cmd"
    with pytest.raises(ValueError):
        keys.camera_state("uav/1")


def _within_ranges(msg) -> bool:
    for name in type(msg).body_fields():
        value = getattr(msg, name)
        low, high = type(msg).RANGES.get(name, (-math.inf, math.inf))
        if not (math.isfinite(value) and low <= value <= high):
            return False
    return True


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(list(MESSAGES.values())), st.data())
def test_a_well_framed_random_body_decodes_only_within_its_ranges(cls, data):
    # A valid header of the right type and length, then random body bytes: decoding gets past the framing checks
    # and must either refuse the body or give a message whose every field is in range and re-encodes to the bytes.
    header = HEADER.pack(WIRE_VERSION, cls.MSG_TYPE, 0, data.draw(st.integers(0, 2**32 - 1)), 0, 0)
    body = data.draw(st.binary(min_size=cls.BODY.size, max_size=cls.BODY.size))
    try:
        msg = cls.decode(header + body)
    except WireError:
        return
    assert _within_ranges(msg)
    assert cls.decode(msg.encode()) == msg


@pytest.mark.parametrize("cls", list(MESSAGES.values()), ids=lambda c: c.__name__)
def test_random_bodies_reach_the_range_checks(cls):
    # The property above is only worth something if its inputs get past the framing: most random bodies of a
    # fixed-layout struct carry at least one value out of range or not finite, and a share decode.
    rng = random.Random(3)
    outcomes = {"decoded": 0, "refused": 0}
    for _ in range(2000):
        body = bytes(rng.getrandbits(8) for _ in range(cls.BODY.size))
        try:
            cls.decode(HEADER.pack(WIRE_VERSION, cls.MSG_TYPE, 0, 1, 0, 0) + body)
            outcomes["decoded"] += 1
        except WireError as exc:
            assert "expected" not in str(exc) and "version" not in str(exc)  # not a framing refusal
            outcomes["refused"] += 1
    assert outcomes["refused"] > 0

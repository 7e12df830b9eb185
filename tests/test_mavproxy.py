"""Interoperability: a real third-party ground station (MAVProxy, headless) sees the vehicle and both components.

The vehicle here is the two link classes driven with fake but plausible kinematics; the same helper serves a
variant against a real `just hil` run (tests/mavproxy_helper.py).
"""

from __future__ import annotations

import time
from collections import Counter

import pytest

from firmware_sim.mavlink_camera import CameraComponent
from sim_bridge.mavlink_autopilot import AutopilotLink
from tests.mavproxy_helper import drive_vehicle, headless_mavproxy, mavproxy_available

pytestmark = [
    pytest.mark.mavproxy,
    pytest.mark.skipif(not mavproxy_available(), reason="mavproxy.py not installed (just setup-dev installs it)"),
]


def test_headless_mavproxy_detects_vehicle_and_components_and_logs_them(tmp_path):
    with headless_mavproxy(tmp_path / "mavproxy") as mavproxy:
        url = f"udpout:127.0.0.1:{mavproxy.port}"
        autopilot, camera = AutopilotLink(url), CameraComponent(url)
        step = 0

        def fly(steps: int = 2) -> None:
            # 5x real time: several heartbeats per wall second, still a gentle rate for MAVProxy
            nonlocal step
            drive_vehicle(autopilot, camera, steps, start_step=step, coasting=range(150, 170), pace_s=0.02)
            step += steps

        detected = mavproxy.wait_detected({(1, 1), (1, 100)}, timeout_s=25.0, keep_alive=fly)
        fly(60)  # a little more telemetry after detection, so its log holds a bit of everything
        autopilot.close()
        camera.close()
        time.sleep(0.3)
        exit_code = mavproxy.stop()
        output = mavproxy.output()
        messages = mavproxy.tlog_messages()

    assert {(1, 1), (1, 100)} <= detected, output
    assert "online system 1" in output
    # a clean shutdown on SIGTERM (MAVProxy unloads its modules, then always exits with status 1), not a kill
    assert exit_code >= 0 and "Unloading module link" in output, output
    by_component = Counter((m.get_srcSystem(), m.get_srcComponent(), m.get_type()) for m in messages)
    for kind in ("HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD"):
        assert by_component[(1, 1, kind)] > 0, kind
    for kind in ("HEARTBEAT", "GIMBAL_DEVICE_ATTITUDE_STATUS", "CAMERA_TRACKING_IMAGE_STATUS", "CAMERA_SETTINGS",
                 "NAMED_VALUE_FLOAT"):  # fmt: skip
        assert by_component[(1, 100, kind)] > 0, kind
    # decoded by pymavlink with their values intact (MAVLink 2 ids > 255 included)
    position = next(m for m in messages if m.get_type() == "GLOBAL_POSITION_INT")
    assert position.relative_alt == 300_000
    camera_heartbeat = next(m for m in messages if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 100)
    assert camera_heartbeat.type == 30  # MAV_TYPE_CAMERA

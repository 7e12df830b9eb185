"""Interoperability: a real third-party ground station (MAVProxy, headless) sees the vehicle and both components.

The vehicle here is the two link classes driven with fake but plausible kinematics; the same helper serves a
variant against a real `just hil` run (tests/mavproxy_helper.py).
"""

from __future__ import annotations

import re
from collections import Counter

import pytest

from firmware_sim.mavlink_camera import CameraComponent
from kurl_msgs.config import KurlConfig
from kurl_msgs.mavlink import mavlink
from sim_bridge.flight import JsbsimUav
from sim_bridge.mavlink_autopilot import AutopilotLink
from tests.mavproxy_helper import drive_vehicle, headless_mavproxy, mavproxy_available

pytestmark = [
    pytest.mark.mavproxy,
    pytest.mark.skipif(not mavproxy_available(), reason="mavproxy.py not installed (just setup-dev installs it)"),
]


AUTOPILOT_KINDS = ("HEARTBEAT", "SYS_STATUS", "BATTERY_STATUS", "HOME_POSITION", "GLOBAL_POSITION_INT", "ATTITUDE",
                   "VFR_HUD")  # fmt: skip
CAMERA_KINDS = ("HEARTBEAT", "GIMBAL_DEVICE_ATTITUDE_STATUS", "CAMERA_TRACKING_IMAGE_STATUS", "CAMERA_SETTINGS",
                "NAMED_VALUE_FLOAT", "GIMBAL_MANAGER_STATUS")  # fmt: skip
LOGGED = {(1, 1, k) for k in AUTOPILOT_KINDS} | {(1, 100, k) for k in CAMERA_KINDS}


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
        logged = mavproxy.wait_logged(LOGGED, 20.0, keep_alive=fly)  # MAVProxy has written what it received
        autopilot.close()
        camera.close()
        exit_code = mavproxy.stop()
        output = mavproxy.output()
        messages = mavproxy.tlog_messages()

    assert {(1, 1), (1, 100)} <= detected, output
    assert logged, f"MAVProxy's tlog lacks {LOGGED - mavproxy.logged()}"
    assert "online system 1" in output
    # a clean shutdown on SIGTERM (MAVProxy unloads its modules, then always exits with status 1), not a kill
    assert not mavproxy.killed and exit_code in (0, 1) and "Unloading module link" in output, output
    by_component = Counter((m.get_srcSystem(), m.get_srcComponent(), m.get_type()) for m in messages)
    for key in LOGGED:
        assert by_component[key] > 0, key
    # decoded by pymavlink with their values intact (MAVLink 2 ids > 255 included)
    position = next(m for m in messages if m.get_type() == "GLOBAL_POSITION_INT")
    assert position.relative_alt == 300_000
    camera_heartbeat = next(m for m in messages if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 100)
    assert camera_heartbeat.type == mavlink.MAV_TYPE_CAMERA


def test_mavproxy_param_show_lists_the_autopilots_parameters_and_param_set_retunes_the_aircraft(tmp_path):
    aircraft = JsbsimUav(KurlConfig())
    with headless_mavproxy(tmp_path / "mavproxy", interactive=True) as mavproxy:
        url = f"udpout:127.0.0.1:{mavproxy.port}"
        autopilot, camera = AutopilotLink(url, aircraft=aircraft), CameraComponent(url)
        step = 0

        def fly() -> None:
            nonlocal step
            drive_vehicle(autopilot, camera, 1, start_step=step, pace_s=0.02)
            step += 1

        fetched = mavproxy.wait_output("Received 4 parameters", 30.0, keep_alive=fly)
        mavproxy.command("param show *")
        shown = mavproxy.wait_output("ORBIT_RADIUS_M", 10.0, keep_alive=fly)
        mavproxy.command("param set ORBIT_ALT_AGL_M 350")
        retuned = False
        for _ in range(500):  # until the autopilot has the PARAM_SET (MAVProxy resends until it is echoed)
            fly()
            if aircraft.altitude_agl_m == 350.0:
                retuned = True
                break
        output = mavproxy.output()
        autopilot.close()
        camera.close()
    aircraft.close()
    assert fetched and shown, output
    # `param show *` prints "NAME value" lines (the first after MAVProxy's prompt); the first of each is the listing
    shown_lines = re.findall(
        r"(ORBIT_RADIUS_M|ORBIT_ALT_AGL_M|AIRSPEED_MPS|BANK_LIMIT_DEG) +([-0-9.e]+)$", output, re.M
    )
    table = dict(reversed(shown_lines))
    uav = KurlConfig().uav
    assert {k: float(v) for k, v in table.items()} == pytest.approx({
        "ORBIT_RADIUS_M": uav.standoff_radius_m, "ORBIT_ALT_AGL_M": 300.0, "AIRSPEED_MPS": 45.0, "BANK_LIMIT_DEG": 25.0,
    })  # fmt: skip
    assert retuned and autopilot.parameters.value("ORBIT_ALT_AGL_M") == 350.0

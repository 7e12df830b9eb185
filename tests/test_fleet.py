"""`just hil --vehicles N`: N simulator and controller pairs through one Zenoh router. Each vehicle flies what a
single-vehicle lockstep run of its seed flies, speaks MAVLink as its own system, the ground station shows every
vehicle, and `just gs cmd --system K` reaches vehicle K only."""

from __future__ import annotations

import contextlib
import csv
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ground_station.link import GroundLink, NoRouteError
from kurl_msgs.mavlink import (
    CAMERA_COMPONENT_ID,
    CONTROLLER_PARAM,
    char_field,
    controller_label,
    decode_param_value,
    mavlink,
)
from sim_bridge.fleet import FLEET_SEED_STRIDE, fleet
from sim_bridge.hil import free_port

PY = sys.executable
STEPS = 50
SEED = 7


def _rows(path: Path) -> list[list[str]]:
    with open(path) as f:
        return list(csv.reader(f))


def _hil(out: Path, *flags: str) -> subprocess.CompletedProcess:
    run = subprocess.run([PY, "-m", "sim_bridge.hil", "--controller", "kalman", "--episodes", "2", "--steps", str(STEPS),
                          "--motion", "random", "--out", str(out), *flags],
                         capture_output=True, text=True, timeout=240)  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    return run


@pytest.mark.timeout(400)
def test_each_vehicle_flies_its_own_single_vehicle_run_and_is_its_own_mavlink_system(tmp_path):
    from ground_station.dashboard import dashboard_text
    from ground_station.telemetry import FleetState
    from ground_station.tlog import read_tlog

    run = _hil(tmp_path / "fleet", "--vehicles", "2", "--seed", str(SEED), "--gcs", "none")
    assert "[uav1] episode   1" in run.stdout and "[uav2] episode   1" in run.stdout
    for k in (1, 2):
        alone = tmp_path / f"alone{k}"
        _hil(alone, "--seed", str(SEED + (k - 1) * FLEET_SEED_STRIDE), "--no-tlog", "--quiet")
        rows = _rows(tmp_path / "fleet" / f"uav{k}" / "episodes.csv")
        assert len(rows) == 1 + 2 * STEPS
        assert rows == _rows(alone / "episodes.csv")  # bit for bit: every column as written

    summaries = [json.loads((tmp_path / "fleet" / f"uav{k}" / "summary.json").read_text()) for k in (1, 2)]
    assert [(s["uav_id"], s["mavlink_system_id"], s["seed"]) for s in summaries] == [
        ("uav1", 1, SEED),
        ("uav2", 2, SEED + FLEET_SEED_STRIDE),
    ]
    assert all(s["transport"] == "tcp" and s["commands_missed"] == 0 for s in summaries)
    facts = json.loads((tmp_path / "fleet" / "fleet.json").read_text())
    assert facts["vehicles"] == 2 and facts["steps"] == 4 * STEPS and facts["aggregate_steps_per_s"] > 0
    assert [v["mavlink_system_id"] for v in facts["per_vehicle"]] == [1, 2]

    # one tlog for the fleet: both vehicles' autopilot and camera, each as its own system, and the dashboard shows both
    contents = read_tlog(tmp_path / "fleet" / "flight.tlog")
    heartbeats = {(r.msg.get_srcSystem(), r.msg.get_srcComponent()) for r in contents.records
                  if r.msg.get_type() == "HEARTBEAT"}  # fmt: skip
    assert heartbeats == {(1, 1), (1, 100), (2, 1), (2, 100)}
    state = FleetState()
    for record in contents.records:
        state.apply(record.msg, record.stamp_us / 1e6)
    screen = dashboard_text(state, contents.records[-1].stamp_us / 1e6, width=160)
    assert "2 vehicles" in screen
    for component in ("1:1 autopilot", "1:100 camera", "2:1 autopilot", "2:100 camera"):
        assert component in screen


def _controllers_heard(link, systems: set[int], deadline_s: float) -> dict[int, str]:
    """Ask each system's camera for KURL_CTRL until every one answered: {system: controller name}."""
    held: dict[int, str] = {}
    next_ask = 0.0
    deadline = time.monotonic() + deadline_s
    while set(held) != systems:
        assert time.monotonic() < deadline, f"KURL_CTRL heard from {sorted(held)} of {sorted(systems)}"
        if time.monotonic() >= next_ask:
            for system in systems - set(held):
                request = mavlink.MAVLink_param_request_read_message(system, CAMERA_COMPONENT_ID,
                                                                     CONTROLLER_PARAM.encode(), -1)  # fmt: skip
                with contextlib.suppress(NoRouteError):  # its camera has not spoken yet: ask again later
                    link.send(request, system, CAMERA_COMPONENT_ID)
            next_ask = time.monotonic() + 1.0
        for packet in link.receive(0.1):
            msg = packet.msg
            if msg.get_type() == "PARAM_VALUE" and char_field(msg.param_id) == CONTROLLER_PARAM:
                held[msg.get_srcSystem()] = controller_label(decode_param_value(msg.param_value, msg.param_type))
    return held


@pytest.mark.timeout(300)
def test_gs_cmd_system_k_reaches_vehicle_k_only(tmp_path):
    gcs_port = free_port(socket.SOCK_DGRAM)
    hil = subprocess.Popen([PY, "-m", "sim_bridge.hil", "--vehicles", "2", "--controller", "kalman", "--rtf", "1",
                            "--steps", "400", "--episodes", "3", "--out", str(tmp_path / "run"), "--quiet",
                            "--gcs", f"udpout:127.0.0.1:{gcs_port}"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        with GroundLink(f"udpin:127.0.0.1:{gcs_port}") as link:  # both vehicles' cameras are up and flying
            assert _controllers_heard(link, {1, 2}, 120.0) == {1: "kalman", 2: "kalman"}
        cmd = subprocess.run([PY, "-m", "ground_station", "cmd", "controller", "pid", "--system", "2", "--target",
                              f"udpin:127.0.0.1:{gcs_port}", "--timeout", "20"],
                             capture_output=True, text=True, timeout=60)  # fmt: skip
        assert cmd.returncode == 0, cmd.stdout + cmd.stderr
        assert "(pid)" in cmd.stdout
        with GroundLink(f"udpin:127.0.0.1:{gcs_port}") as link:
            assert _controllers_heard(link, {1, 2}, 60.0) == {1: "kalman", 2: "pid"}
        assert hil.poll() is None, "the fleet stopped before the test did"
    finally:
        hil.send_signal(signal.SIGTERM)
        output, _ = hil.communicate(timeout=60)
    assert hil.returncode == 130, output  # stopped as asked, every child with it
    assert "[uav1] firmware: stopped" in output and "[uav2] firmware: stopped" in output and "router: stopped" in output


def test_fleet_flags_are_checked():
    with pytest.raises(ValueError, match="past 254"):
        fleet(4, 0, 252, 1, Path("x"))
    with pytest.raises(ValueError, match="seeds 1000 apart"):
        fleet(2, 0, 1, FLEET_SEED_STRIDE + 1, Path("x"))
    assert [(v.uav_id, v.system_id, v.seed) for v in fleet(3, 5, 10, 2, Path("r"))] == [
        ("uav1", 10, 5),
        ("uav2", 11, 1005),
        ("uav3", 12, 2005),
    ]
    for flags, reason in ((["--uav-id", "a"], "--uav-id names one vehicle"),
                          (["--zenoh-mode", "peer"], "clients of its Zenoh router"),
                          (["--system-id", "254"], "past 254")):  # fmt: skip
        run = subprocess.run([PY, "-m", "sim_bridge.hil", "--vehicles", "2", *flags], capture_output=True, text=True,
                             timeout=60)  # fmt: skip
        assert run.returncode == 2 and reason in run.stderr, run.stderr


def test_a_client_without_its_router_and_tls_through_a_router_are_clear_errors(tmp_path):
    from kurl_msgs.bus import ROUTER_CONNECT_TIMEOUT_S
    from kurl_msgs.security import SecurityError, TlsIdentity, security_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    fw = subprocess.run([PY, "-m", "firmware_sim", "--controller", "kalman", "--zenoh-mode", "client", "--endpoint",
                         endpoint, "--mavlink-out", "none"], capture_output=True, text=True,
                        timeout=ROUTER_CONNECT_TIMEOUT_S + 60)  # fmt: skip
    assert fw.returncode == 2 and f"cannot reach the Zenoh router at {endpoint}" in fw.stderr, fw.stderr
    identity = TlsIdentity(tmp_path / "ca.pem", tmp_path / "cert.pem", tmp_path / "key.pem")
    with pytest.raises(SecurityError, match="through a Zenoh router"):
        security_config("tls/localhost:7447", identity, zenoh_mode="client")
    with pytest.raises(SecurityError, match="through a Zenoh router"):
        security_config("tcp/127.0.0.1:7447", None, ("controller",), zenoh_mode="client")


@pytest.mark.parametrize("kind", [socket.SOCK_STREAM, socket.SOCK_DGRAM])
def test_free_ports_lie_below_the_ephemeral_range_so_no_outgoing_connection_can_hold_them(kind, monkeypatch, tmp_path):
    from sim_bridge import hil

    start = hil._ephemeral_port_start()
    ports = {free_port(kind) for _ in range(20)}
    assert all(hil.LOWEST_FREE_PORT <= p < start for p in ports) and len(ports) > 1
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", ports.pop()))  # free when handed out
    ranges = tmp_path / "ip_local_port_range"
    ranges.write_text("20500\t60999\n")  # no room below: the kernel picks one, from its own ephemeral range
    monkeypatch.setattr(hil, "EPHEMERAL_PORTS", ranges)
    assert free_port(kind) >= start

"""The autopilot's parameters are the flight's: set through the parameter protocol, they change what the simulated
aircraft flies (the real simulator and controller processes; the flight read back from episodes.csv)."""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest

from ground_station.link import GroundLink
from kurl_msgs.mavlink import mavlink
from kurl_msgs.mavlink_services import ParameterSpec, ParameterTable
from sim_bridge import autopilot_parameters
from sim_bridge.hil import free_port
from tests.gcs_station import Station
from tests.mavproxy_helper import REPO, free_udp_port

PY = sys.executable
STEPS = 400  # 40 s of flight: time to climb 60 m at the altitude loop's 3 m/s and settle


def test_parameters_set_by_a_ground_station_retune_the_flight(tmp_path):
    endpoint, port = f"tcp/127.0.0.1:{free_port()}", free_udp_port()
    out = tmp_path / "run"
    with GroundLink(f"udpin:127.0.0.1:{port}") as link:
        station = Station(link)
        fw = subprocess.Popen([PY, "-m", "firmware_sim", "--controller", "kalman", "--endpoint", endpoint,
                               "--mavlink-out", "none"], cwd=REPO)  # fmt: skip
        # paced at 10x real time, so the change arrives in the episode's first seconds
        sim = subprocess.Popen(
            [PY, "-m", "sim_bridge", "--steps", str(STEPS), "--seed", "3", "--rtf", "10", "--endpoint", endpoint,
             "--out", str(out), "--mavlink-out", f"udpout:127.0.0.1:{port}"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            heartbeat = station.wait_for(lambda m: m.get_type() == "HEARTBEAT", 120.0)
            assert heartbeat is not None, "no autopilot heartbeat"
            altitude = station.set_parameter(1, "ORBIT_ALT_AGL_M", 360.0, mavlink.MAV_PARAM_TYPE_REAL32)
            airspeed = station.set_parameter(1, "AIRSPEED_MPS", 50.0, mavlink.MAV_PARAM_TYPE_REAL32)
            _, err = sim.communicate(timeout=120)
        finally:
            if sim.poll() is None:
                sim.kill()
            fw.terminate()
            fw.wait(10)
    assert sim.returncode == 0, err
    assert altitude is not None and altitude.param_value == 360.0
    assert airspeed is not None and airspeed.param_value == 50.0
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == STEPS
    assert float(rows[0]["uav_alt_agl_m"]) == pytest.approx(300.0, abs=3.0)  # where the episode began
    assert float(rows[0]["uav_airspeed_mps"]) == pytest.approx(45.0, abs=0.5)
    for row in rows[-50:]:  # the last 5 s: at the new height (the altitude loop settles within a few metres)
        assert float(row["uav_alt_agl_m"]) == pytest.approx(360.0, abs=6.0)
    # the throttle loop swings a couple of m/s about its new target while the aircraft climbs: its mean holds it
    second_half = [float(row["uav_airspeed_mps"]) for row in rows[STEPS // 2 :]]
    assert sum(second_half) / len(second_half) == pytest.approx(50.0, abs=1.0)


class _Aircraft:
    def __init__(self) -> None:
        self.radius_m, self.altitude_agl_m, self.airspeed_mps, self.max_bank_deg = 1000.0, 250.0, 40.0, 20.0
        self.retargeted: list[dict] = []

    def retarget(self, **targets: float) -> None:
        self.retargeted.append(targets)
        for name, value in targets.items():
            setattr(self, name, value)


def test_parameter_table_holds_the_aircrafts_targets_and_applies_within_limits():
    aircraft = _Aircraft()
    specs = autopilot_parameters.parameter_specs(aircraft)
    table = ParameterTable(specs)
    assert [(s.name, s.default) for s in specs] == [
        ("ORBIT_RADIUS_M", 1000.0), ("ORBIT_ALT_AGL_M", 250.0), ("AIRSPEED_MPS", 40.0), ("BANK_LIMIT_DEG", 20.0),
    ]  # fmt: skip
    assert not table.set("AIRSPEED_MPS", 90.0) and not table.set("AIRSPEED_MPS", float("nan"))
    assert table.set("AIRSPEED_MPS", 55.0) and table.value("AIRSPEED_MPS") == 55.0
    autopilot_parameters.apply(aircraft, "AIRSPEED_MPS", 55.0)
    assert aircraft.retargeted == [{"airspeed_mps": 55.0}] and aircraft.airspeed_mps == 55.0
    # a configuration outside the usual limits widens them, so the vehicle can be set back to where it began
    aircraft.altitude_agl_m = 2500.0
    wide = {s.name: s for s in autopilot_parameters.parameter_specs(aircraft)}["ORBIT_ALT_AGL_M"]
    assert wide.maximum == 2500.0 and wide.admits(2500.0)
    with pytest.raises(ValueError, match="1-16 characters"):
        ParameterSpec("A_NAME_LONGER_THAN_16", mavlink.MAV_PARAM_TYPE_REAL32, 0.0, 0.0, 1.0)

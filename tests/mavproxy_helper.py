"""Test helpers for the MAVLink side: free ports, plausible fake flight, and a headless MAVProxy ground station.

`headless_mavproxy` is meant to be reused against a real `just hil` run: point the run's MAVLink output at
`mavproxy.port`, then `wait_detected({(1, 1), (1, 100)})` and read `mavproxy.tlog_messages()`.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kurl_msgs import geometry
from sim_bridge.flight import UavKinematics
from sim_bridge.hil import free_port

REPO = Path(__file__).resolve().parents[1]
MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
DETECTED = re.compile(r"Detected vehicle (\d+):(\d+) on link")

LAT0_DEG, LON0_DEG, GROUND_MSL_M = 47.397742, 8.545594, 488.0
ORBIT_RADIUS_M, AIRSPEED_MPS, ALT_AGL_M = 1500.0, 45.0, 300.0
TARGET_SPEED_MPS = 8.0


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (for subprocesses that need a number up front)."""
    return free_port(socket.SOCK_DGRAM)


def target_position(t_s: float) -> np.ndarray:
    """The ground vehicle: driving north-east at constant speed from the origin (NED, z = 0 on the ground)."""
    s = TARGET_SPEED_MPS * t_s / math.sqrt(2.0)
    return np.array([s, s, 0.0])


def fake_uav(t_s: float) -> UavKinematics:
    """A clockwise orbit (seen from above) at 45 m/s, 1.5 km radius, 300 m AGL around the moving target."""
    omega = AIRSPEED_MPS / ORBIT_RADIUS_M
    angle = omega * t_s
    centre = target_position(t_s)
    north, east = centre[0] + ORBIT_RADIUS_M * math.cos(angle), centre[1] + ORBIT_RADIUS_M * math.sin(angle)
    course = angle + math.pi / 2.0  # clockwise seen from above in NED: heading = bearing + 90°
    vel_n, vel_e = AIRSPEED_MPS * math.cos(course), AIRSPEED_MPS * math.sin(course)
    lat = LAT0_DEG + math.degrees(north / 6_378_137.0)
    lon = LON0_DEG + math.degrees(east / (6_378_137.0 * math.cos(math.radians(LAT0_DEG))))
    return UavKinematics(
        pos_ned=np.array([north, east, -ALT_AGL_M]),
        vel_ned=np.array([vel_n, vel_e, 0.0]),
        roll_rad=math.atan(AIRSPEED_MPS**2 / (9.81 * ORBIT_RADIUS_M)),
        pitch_rad=0.03,
        yaw_rad=(course + math.pi) % (2 * math.pi) - math.pi,
        airspeed_mps=AIRSPEED_MPS,
        alt_agl_m=ALT_AGL_M,
        lat_deg=lat,
        lon_deg=lon,
        alt_msl_m=GROUND_MSL_M + ALT_AGL_M,
        throttle=0.62,
        heading_deg=math.degrees(course) % 360.0,
        climb_mps=0.0,
    )


@dataclass(frozen=True)
class CameraSample:
    """What the onboard controller would report at one step: the gimbal looking straight at the target."""

    pitch_deg: float
    yaw_deg: float
    zoom: float
    tracking: str
    cle_px: float | None
    recognition_prob: float | None


def camera_sample(step: int, t_s: float, coasting: range = range(0)) -> CameraSample:
    uav = fake_uav(t_s)
    line_of_sight = target_position(t_s) - np.array(uav.pos_ned)
    pitch, yaw = geometry.look_angles(line_of_sight[None, :])
    seen = step not in coasting
    return CameraSample(
        pitch_deg=float(pitch[0]),
        yaw_deg=float(yaw[0]),
        zoom=50.0 + 0.5 * step,
        tracking="tracking" if seen else "coasting",
        cle_px=float(step % 17) if seen else None,  # known values: the summary's statistics can be checked exactly
        recognition_prob=0.1 + 0.001 * step if seen else None,
    )


def drive_vehicle(autopilot, camera, steps: int, *, start_step: int = 0, coasting: range = range(0), dt_s: float = 0.1,
                  pace_s: float = 0.0, controller: str = "onnx", poll: bool = True,
                  gimbal_mode: str = "track") -> list:  # fmt: skip
    """Run `steps` control steps of fake flight through the two link classes; returns the commands polled.

    In gimbal mode "track" the tracker reports tracking (or coasting); in "hold" or "manual" the operator has the
    gimbal and the tracker is idle, as on the onboard controller."""
    polled = []
    for step in range(start_step, start_step + steps):
        t_s = step * dt_s
        sim_time_us = round(t_s * 1e6)
        autopilot.update(sim_time_us, fake_uav(t_s))
        sample = camera_sample(step, t_s, coasting)
        camera.update(
            sim_time_us, pitch_deg=sample.pitch_deg, yaw_deg=sample.yaw_deg, roll_deg=0.0, zoom=sample.zoom,
            tracking=sample.tracking if gimbal_mode == "track" else "idle", target_x_norm=0.5, target_y_norm=0.5,
            recognition_prob=sample.recognition_prob, cle_px=sample.cle_px, loop_time_us=180.0, controller=controller,
            gimbal_mode=gimbal_mode,
        )  # fmt: skip
        if poll:
            polled.extend(camera.poll())
        if pace_s:
            time.sleep(pace_s)
    return polled


@dataclass
class Mavproxy:
    process: subprocess.Popen
    port: int
    home: Path
    stdout_path: Path
    killed: bool = False  # stop() had to SIGKILL it: it did not shut down cleanly

    @property
    def tlog(self) -> Path:
        return self.home / "mp.tlog"

    def output(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def command(self, line: str) -> None:
        """Type a command at MAVProxy's prompt (an interactive one: `headless_mavproxy(..., interactive=True)`)."""
        self.process.stdin.write(line.encode() + b"\n")
        self.process.stdin.flush()

    def _wait(self, done, timeout_s: float, keep_alive=None) -> bool:
        """Until `done()`, for at most `timeout_s`; `keep_alive()` (the vehicle's next steps) runs meanwhile."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not done():
            if self.process.poll() is not None:
                raise RuntimeError(f"MAVProxy exited with {self.process.returncode}:\n{self.output()}")
            if keep_alive is not None:
                keep_alive()
            else:
                time.sleep(0.05)
        return done()

    def wait_output(self, text: str, timeout_s: float, keep_alive=None) -> bool:
        """Until MAVProxy has printed `text`."""
        return self._wait(lambda: text in self.output(), timeout_s, keep_alive)

    def detected(self) -> set[tuple[int, int]]:
        return {(int(s), int(c)) for s, c in DETECTED.findall(self.output())}

    def wait_detected(self, wanted: set[tuple[int, int]], timeout_s: float, keep_alive=None) -> set[tuple[int, int]]:
        """Waits until MAVProxy reports every wanted (system, component)."""
        self._wait(lambda: wanted <= self.detected(), timeout_s, keep_alive)
        return self.detected()

    def wait_logged(self, wanted: set[tuple[int, int, str]], timeout_s: float, keep_alive=None) -> bool:
        """Until MAVProxy's own tlog holds a message of each (system, component, type)."""
        return self._wait(lambda: wanted <= self.logged(), timeout_s, keep_alive)

    def logged(self) -> set[tuple[int, int, str]]:
        if not self.tlog.exists():
            return set()
        return {(m.get_srcSystem(), m.get_srcComponent(), m.get_type()) for m in self.tlog_messages()}

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM (MAVProxy's clean shutdown, which closes its tlog), then SIGKILL if it hangs."""
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.killed = True
                self.process.wait(5.0)
        return self.process.returncode

    def tlog_messages(self) -> list:
        """Every message of MAVProxy's own tlog, decoded by pymavlink's tlog reader."""
        from kurl_msgs.mavlink import mavutil  # through kurl_msgs.mavlink: MAVLINK20 is set, ids > 255 decode

        log = mavutil.mavlink_connection(str(self.tlog), dialect="common")
        messages = []
        while (msg := log.recv_match()) is not None:
            messages.append(msg)
        log.close()
        return messages


def mavproxy_available() -> bool:
    return MAVPROXY.exists() or shutil.which("mavproxy.py") is not None


@contextmanager
def headless_mavproxy(workdir: Path, port: int | None = None, interactive: bool = False) -> Iterator[Mavproxy]:
    """MAVProxy as a real third-party ground station: no GUI, listening on udpin:127.0.0.1:PORT; a daemon, or with
    `interactive` a prompt that `Mavproxy.command` types at. It fetches parameters by the parameter protocol: the
    vehicle offers no MAVLink FTP (its AUTOPILOT_VERSION does not declare it)."""
    port = port or free_udp_port()
    workdir.mkdir(parents=True, exist_ok=True)
    executable = str(MAVPROXY) if MAVPROXY.exists() else shutil.which("mavproxy.py") or "mavproxy.py"
    env = {**os.environ, "MAVLINK20": "1", "HOME": str(workdir)}
    stdout_path = workdir / "mavproxy.out"
    with open(stdout_path, "wb") as stdout:
        process = subprocess.Popen(
            [sys.executable, executable, f"--master=udpin:127.0.0.1:{port}", *([] if interactive else ["--daemon"]),
             "--nowait", "--mav20", f"--state-basedir={workdir}", f"--logfile={workdir / 'mp.tlog'}",
             "--cmd=set param_ftp 0"],
            cwd=workdir, env=env, stdout=stdout, stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if interactive else subprocess.DEVNULL,
            start_new_session=True,  # its own process group: stop() signals MAVProxy and nothing else
        )  # fmt: skip
    handle = Mavproxy(process, port, workdir, stdout_path)
    try:
        yield handle
    finally:
        handle.stop()

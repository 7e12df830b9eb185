"""The aircraft on a core of its own: `JsbsimUav` (and its MAVLink autopilot link) in a child process, one control
period ahead of the camera.

Nothing the gimbal does changes the flight, so while the simulator moves the gimbal, renders and tracks period k, the
child flies period k + 1 (JSBSim's 12 physics steps and the 120 Hz inner loops, and the autopilot's telemetry and
parameter traffic after it). On two cores that takes the flight off the lockstep's critical path. The child runs the
same code as the in-process aircraft on the same inputs, so an episode is the same bit for bit either way; the
world's random stream stays in the simulator (the start bearing is drawn there and sent).

The protocol is a pipe of small pickled tuples: ("reset", bearing, target_pos, target_vel, wind_kt, wind_from_deg)
is answered by ("ok", UavKinematics) or ("error", message), and ("close",) ends the child. A period's step goes as
raw float64s instead (`STEP_REQUEST`, `KINEMATICS`: pickling numpy arrays cost ~75 µs a period on each side): the
target's position and velocity, answered by the aircraft's kinematics, or by a pickled ("error", message). Each
message's first byte says which it is. A child that dies is a `FlightProcessError`, never a hang: every reply is read
with a timeout. The child is spawned (not forked: the simulator's process runs Zenoh's threads), so a script that
starts one needs the usual `if __name__ == "__main__":` guard.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import operator
import os
import pickle
import signal
import struct
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from kurl_msgs.config import KurlConfig
from sim_bridge.flight import JsbsimUav, UavKinematics

FLIGHT_NICENESS = 10
REPLY_TIMEOUT_S = 30.0  # a reset loads and trims the aircraft (~15 ms); the child's start imports JSBSim (~1 s)
STEP_REQUEST = struct.Struct("<c6d")  # b"S", the target's position and velocity, NED
KINEMATICS = struct.Struct("<c17d")  # b"K", UavKinematics: position, velocity and its 11 numbers, in field order
PICKLED = b"P"  # a pickled tuple follows


class FlightProcessError(RuntimeError):
    """The flight process stopped, or did not answer."""


# UavKinematics' floats after its position and velocity, in KINEMATICS' order
_KINEMATICS_FLOATS = ("roll_rad", "pitch_rad", "yaw_rad", "airspeed_mps", "alt_agl_m", "lat_deg", "lon_deg",
                      "alt_msl_m", "throttle", "heading_deg", "climb_mps")  # fmt: skip
_kinematics_floats = operator.attrgetter(*_KINEMATICS_FLOATS)


def pack_kinematics(k: UavKinematics) -> bytes:
    """A period's answer: KINEMATICS, exactly the floats of `k`."""
    return KINEMATICS.pack(b"K", *k.pos_ned.tolist(), *k.vel_ned.tolist(), *_kinematics_floats(k))


def unpack_kinematics(data: bytes) -> UavKinematics:
    """The kinematics `pack_kinematics` sent: the same floats, read-only arrays and field types."""
    v = KINEMATICS.unpack(data)
    pos_ned, vel_ned = np.array(v[1:4]), np.array(v[4:7])
    pos_ned.flags.writeable = vel_ned.flags.writeable = False
    floats = dict(zip(_KINEMATICS_FLOATS, v[7:]))
    floats["climb_mps"] = np.float64(floats["climb_mps"])  # JsbsimUav gives it as a numpy scalar (of its velocity)
    return UavKinematics(pos_ned=pos_ned, vel_ned=vel_ned, **floats)


def _pickled(message: tuple) -> bytes:
    return PICKLED + pickle.dumps(message)


def _send(conn: Connection, data: bytes) -> bool:
    """Send a reply; False when the simulator is gone."""
    try:
        conn.send_bytes(data)
    except OSError:
        return False
    return True


def _answer(conn: Connection, kind: str, value: object) -> bool:
    return _send(conn, _pickled((kind, value)))


def serve(conn: Connection, cfg: KurlConfig, output_dir: str | None, mavlink: bool) -> None:
    """The child's loop: fly what the simulator asks, then send the autopilot's telemetry of the period."""
    # Below the controller's priority: on two cores the flight shares one with the controller, whose answer the
    # lockstep waits for, while the flight is only needed after the camera's work of the period.
    os.nice(FLIGHT_NICENESS)
    # Ctrl-C reaches the whole process group: the simulator stops, and closes this child (or its pipe ends)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        uav = JsbsimUav(cfg, output_dir=output_dir)
        autopilot = None
        if mavlink:
            from sim_bridge.mavlink_autopilot import autopilot_link

            autopilot = autopilot_link(cfg, uav)
    except Exception as exc:  # a wrong aircraft name, an unreachable MAVLink address: the simulator says why
        _answer(conn, "error", f"{type(exc).__name__}: {exc}")
        return
    if not _answer(conn, "ok", None):
        return
    step = 0
    try:
        while True:
            try:
                data = conn.recv_bytes()
            except (EOFError, OSError):  # the simulator is gone (closed its end, with or without replies unread)
                return
            is_step = data[:1] == b"S"
            request = ("step",) if is_step else pickle.loads(data[1:])
            if request[0] == "close":
                return
            try:
                if is_step:
                    v = STEP_REQUEST.unpack(data)
                    flown_from = uav.kinematics
                    reply = uav.step(np.array(v[1:4]), np.array(v[4:7]))
                else:
                    _, bearing, target_pos, target_vel, wind_kt, wind_from_deg = request
                    reply = uav.reset_on_bearing(bearing, target_pos, target_vel, wind_kt, wind_from_deg)
            except Exception as exc:
                if not _answer(conn, "error", f"{type(exc).__name__}: {exc}"):
                    return
                continue
            if not (_send(conn, pack_kinematics(reply)) if is_step else _answer(conn, "ok", reply)):
                return
            if not is_step:
                step = 0
                continue
            if autopilot is not None:  # after the answer: the telemetry is off the simulator's critical path
                # the time and the state of the camera frame this period starts from (Truth.sim_time_us, Truth.uav)
                autopilot.update(round(step * cfg.time.control_period_s * 1e6), flown_from)
            step += 1
    finally:
        if autopilot is not None:
            autopilot.close()
        uav.close()


class FlightProcess:
    """`JsbsimUav`'s interface to the simulator (reset, start_step, finish_step, close), flown in a child process.

    `mavlink`: the child also runs the autopilot's MAVLink link (sim_bridge.mavlink_autopilot) on
    cfg.network.mavlink_out, so that a ground station's parameters retune the aircraft where it flies."""

    flies_ahead = True  # start_step returns at once: the simulator asks for the next period as soon as it can

    def __init__(self, cfg: KurlConfig, output_dir: str | Path | None = None, *, mavlink: bool = False) -> None:
        self.cfg = cfg
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe()
        self._proc = ctx.Process(target=serve, args=(child_conn, cfg, None if output_dir is None else str(output_dir),
                                                     mavlink), name="kurl-flight", daemon=True)  # fmt: skip
        self._proc.start()
        child_conn.close()
        self._started = False  # its ready answer is read with the first request: the start overlaps the caller's
        self._in_flight = 0  # periods asked for and not collected
        self.kinematics: UavKinematics | None = None

    def _reply(self) -> object:
        if not self._conn.poll(REPLY_TIMEOUT_S):
            raise FlightProcessError(f"the flight process did not answer within {REPLY_TIMEOUT_S:.0f} s")
        try:
            data = self._conn.recv_bytes()
        except (EOFError, OSError):
            self._proc.join(1.0)
            raise FlightProcessError(f"the flight process stopped (exit code {self._proc.exitcode})") from None
        if data[:1] == b"K":
            return unpack_kinematics(data)
        kind, value = pickle.loads(data[1:])
        if kind == "error":
            raise FlightProcessError(f"the flight process: {value}")
        return value

    def _request(self, *request: object) -> None:
        self._send(_pickled(request))

    def _send(self, data: bytes) -> None:
        if not self._started:
            self._started = True
            self._reply()
        try:
            self._conn.send_bytes(data)
        except (BrokenPipeError, OSError):
            raise FlightProcessError(f"the flight process stopped (exit code {self._proc.exitcode})") from None

    def reset(self, target_pos: np.ndarray, target_vel: np.ndarray, rng: np.random.Generator, wind_kt: float = 0.0,
              wind_from_deg: float = 0.0) -> UavKinematics:  # fmt: skip
        """JsbsimUav.reset: the start bearing drawn here, from the world's stream, as JsbsimUav.reset draws it."""
        while self._in_flight:  # the period flown ahead past the episode's end
            self.finish_step()
        self._request("reset", rng.uniform(-math.pi, math.pi), np.asarray(target_pos, np.float64),
                      np.asarray(target_vel, np.float64), wind_kt, wind_from_deg)  # fmt: skip
        self.kinematics = self._reply()
        return self.kinematics

    def start_step(self, target_pos: np.ndarray, target_vel: np.ndarray) -> None:
        """Fly the next control period in the child (after the ones already asked for); `finish_step` collects the
        oldest."""
        self._send(STEP_REQUEST.pack(b"S", *np.asarray(target_pos, np.float64).tolist(),
                                     *np.asarray(target_vel, np.float64).tolist()))  # fmt: skip
        self._in_flight += 1

    def finish_step(self) -> UavKinematics:
        if not self._in_flight:
            raise RuntimeError("FlightProcess.finish_step without start_step")
        self._in_flight -= 1
        self.kinematics = self._reply()
        return self.kinematics

    def close(self) -> None:
        """Stop the child (its autopilot link and JSBSim's files closed)."""
        if self._proc.is_alive():
            with contextlib.suppress(OSError):  # it is going anyway
                self._conn.send_bytes(_pickled(("close",)))
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()
        self._conn.close()

    def __enter__(self) -> FlightProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

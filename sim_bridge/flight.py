"""The UAV: a JSBSim fixed-wing flown around the standoff orbit by the project's own autopilot.

JSBSim does the flight dynamics (any fixed-wing the PyPI wheel ships: c172x by default, c182, pa28, ...).
On top of it, two loops of different rates, as on a real autopilot:

* guidance, once per control period (10 Hz): the Lyapunov standoff vector field (`sim_bridge.guidance`)
  gives the desired ground course and its rate from the UAV's position relative to the target;
* the inner loops, at the physics rate (120 Hz), in plain Python floats: course → bank (coordinated turn,
  with the desired course extrapolated by its rate between guidance updates), bank → aileron, altitude →
  climb rate → flight-path angle → pitch → elevator, airspeed → throttle, sideslip → rudder.

All loops close on trim values that JSBSim's own trim routine finds at every reset, so one set of gains
flies aircraft of quite different size. The guidance works on ground course and ground speed, so a steady
wind only shifts the crab angle.

Positions are metres in a local NED frame whose origin is a fixed home point on flat terrain (a desert
basin at `HOME_LAT_DEG`, `HOME_LON_DEG`, `HOME_GROUND_MSL_M`): ground at down = 0, down = −AGL height.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import jsbsim
import numpy as np

from kurl_msgs import geometry as geo
from kurl_msgs.config import KurlConfig
from sim_bridge.guidance import bank_command_scalar, orbit_start, standoff_guidance

HOME_LAT_DEG = 36.0
HOME_LON_DEG = -115.0
HOME_GROUND_MSL_M = 700.0

FT_TO_M = 0.3048
M_TO_FT = 1.0 / FT_TO_M
KT_TO_MPS = 1852.0 / 3600.0

# WGS-84 radii of curvature at the home latitude: the equirectangular map below is exact at home and within
# ~2·10⁻⁴ of the ellipsoid's distances a few kilometres away, far below anything the camera resolves.
_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3
_SIN_HOME = math.sin(math.radians(HOME_LAT_DEG))
_MERIDIAN_RADIUS_M = _WGS84_A_M * (1 - _WGS84_E2) / (1 - _WGS84_E2 * _SIN_HOME**2) ** 1.5 + HOME_GROUND_MSL_M
_PARALLEL_RADIUS_M = (_WGS84_A_M / math.sqrt(1 - _WGS84_E2 * _SIN_HOME**2) + HOME_GROUND_MSL_M) * math.cos(
    math.radians(HOME_LAT_DEG)
)


def geodetic_to_ned(lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """North and east metres from home of a geodetic latitude/longitude (inverse of `ned_to_geodetic`)."""
    return (
        math.radians(lat_deg - HOME_LAT_DEG) * _MERIDIAN_RADIUS_M,
        math.radians(lon_deg - HOME_LON_DEG) * _PARALLEL_RADIUS_M,
    )


def ned_to_geodetic(north_m: float, east_m: float) -> tuple[float, float]:
    """Geodetic latitude/longitude (degrees) of a point north/east metres from home, e.g. for MAVLink."""
    return (
        HOME_LAT_DEG + math.degrees(north_m / _MERIDIAN_RADIUS_M),
        HOME_LON_DEG + math.degrees(east_m / _PARALLEL_RADIUS_M),
    )


@dataclass(frozen=True, eq=False)  # eq=False: arrays make field-wise equality ambiguous
class UavKinematics:
    """One UAV's navigation state after a step (what an INS/GPS would report); its arrays are read-only."""

    pos_ned: np.ndarray  # [3] metres from the scenario origin (ground at down = 0)
    vel_ned: np.ndarray  # [3] m/s, relative to the ground
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    airspeed_mps: float  # true airspeed
    alt_agl_m: float
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    throttle: float  # 0..1 (the first engine's command)
    heading_deg: float  # 0..360, true
    climb_mps: float

    @property
    def ground_speed_mps(self) -> float:
        return math.hypot(self.vel_ned[0], self.vel_ned[1])

    @property
    def course_rad(self) -> float:
        """Ground course (from north towards east); differs from the heading by the crab angle in wind."""
        return math.atan2(self.vel_ned[1], self.vel_ned[0])


@dataclass(frozen=True)
class AutopilotGains:
    """Gains of the inner loops (SI units, radians). Tuned on c172x; c182 and pa28 fly with them too."""

    course_per_s: float = 0.3  # commanded course rate per rad of course error
    roll_kp: float = 1.0  # aileron per rad of bank error
    roll_kd: float = 0.15  # aileron per rad/s of roll rate
    climb_per_s: float = 0.25  # commanded climb rate per metre of altitude error
    max_climb_mps: float = 3.0
    gamma_kp: float = 1.0  # pitch per rad of flight-path-angle error
    gamma_ki_per_s: float = 0.25
    pitch_limits_rad: tuple[float, float] = (math.radians(-10.0), math.radians(15.0))
    pitch_kp: float = 2.0  # elevator per rad of pitch error
    pitch_kd: float = 0.6  # elevator per rad/s of pitch rate
    speed_kp: float = 0.06  # throttle per m/s of airspeed error
    speed_ki_per_s: float = 0.02
    sideslip_kp: float = 1.0  # rudder per rad of sideslip


@dataclass
class _Trim:
    """Control positions of steady level flight, found by JSBSim's trim at each reset."""

    throttle: float
    elevator: float
    aileron: float
    rudder: float
    pitch_rad: float


@dataclass
class _LoopState:
    """Integrators of the inner loops (reset with the aircraft)."""

    pitch_integral_rad: float = 0.0
    throttle_integral: float = 0.0


@dataclass
class _Guidance:
    """The latest 10 Hz guidance output, held (and extrapolated) by the 120 Hz loop."""

    course_rad: float = 0.0
    course_rate_rad_s: float = 0.0


class JsbsimUav:
    """One JSBSim aircraft flying a standoff orbit around a moving ground target.

    Every reset loads the model afresh (~7 ms, plus ~6 ms of trim). A reused FDMExec
    (`reset_to_initial_conditions`) flies too, but it carries its previous episode into the next one: JSBSim's
    iterative geodetic conversion and its trim start from the state they find, which left 1e-15 in the
    trimmed controls and ~4e-9 m in the trajectory after 10 s. With a fresh load an episode is a function of
    its seed alone, so any one of a batch of evaluation episodes can be rerun by itself, bit for bit.

    `output_dir`: where JSBSim writes the aircraft's own output files, one per episode (e.g.
    JSBout172B_0003.csv); None disables them (JSBSim still opens the file, in a scratch directory).
    """

    def __init__(
        self,
        cfg: KurlConfig,
        aircraft: str | None = None,
        output_dir: str | Path | None = None,
        *,
        clockwise: bool = False,
        gains: AutopilotGains | None = None,
    ) -> None:
        self.cfg = cfg
        self.aircraft = aircraft or cfg.uav.aircraft
        self.clockwise = clockwise
        self.gains = gains or AutopilotGains()
        # the targets the autopilot flies, from the configuration until a ground station retunes them (`retarget`)
        self.radius_m = cfg.uav.standoff_radius_m
        self.altitude_agl_m = cfg.uav.altitude_agl_m
        self.airspeed_mps = cfg.uav.airspeed_mps
        self.max_bank_deg = cfg.uav.max_bank_deg
        self.dt_s = cfg.time.physics_dt_s
        self.substeps = cfg.time.substeps
        self.episode = -1  # index of the current episode (resets so far − 1)
        self._scratch = None if output_dir is not None else tempfile.TemporaryDirectory(prefix="kurl_jsbsim_")
        self._output_enabled = output_dir is not None
        self._output_dir = Path(output_dir) if output_dir is not None else Path(self._scratch.name)
        self._output_dir.mkdir(parents=True, exist_ok=True)
        self._load_model()  # now, so that a wrong aircraft name fails at construction
        self._trim = _Trim(0.0, 0.0, 0.0, 0.0, 0.0)
        self._loops = _LoopState()
        self._guidance = _Guidance()
        self.kinematics: UavKinematics | None = None
        self._next: UavKinematics | None = None  # start_step's period, until finish_step

    def _load_model(self) -> None:
        fdm = jsbsim.FGFDMExec(None)
        fdm.set_debug_level(0)
        fdm.set_output_path(str(self._output_dir))  # before load_model, or c172x writes into the working directory
        if not fdm.load_model(self.aircraft):
            raise ValueError(f"JSBSim has no aircraft model {self.aircraft!r}")
        fdm.set_dt(self.dt_s)
        if self._output_enabled:
            i = 0
            while name := fdm.get_output_filename(i):
                stem, suffix = Path(name).stem, Path(name).suffix
                fdm.set_output_filename(i, f"{stem}_{self.episode + 1:04d}{suffix}")
                i += 1
        else:
            fdm.disable_output()
        self.fdm = fdm
        self._fresh = True
        self._engines = fdm.get_propulsion().get_num_engines()
        node = fdm.get_property_manager().get_node
        # property nodes: ~0.07 µs per read, against ~0.4 µs through a name lookup
        self._phi, self._theta, self._psi = (node(f"attitude/{a}-rad", False) for a in ("phi", "theta", "psi"))
        self._p, self._q = node("velocities/p-rad_sec", False), node("velocities/q-rad_sec", False)
        self._vt = node("velocities/vt-fps", False)
        self._vn, self._ve, self._vd = (node(f"velocities/v-{a}-fps", False) for a in ("north", "east", "down"))
        self._agl = node("position/h-agl-ft", False)
        self._beta = node("aero/beta-rad", False)
        self._aileron = node("fcs/aileron-cmd-norm", False)
        self._elevator = node("fcs/elevator-cmd-norm", False)
        self._rudder = node("fcs/rudder-cmd-norm", False)
        self._throttles = [node(f"fcs/throttle-cmd-norm[{i}]", False) for i in range(self._engines)]

    # -- lifecycle ---------------------------------------------------------------------------------

    def close(self) -> None:
        """Remove the scratch output directory (when output_dir was None)."""
        if self._scratch is not None:
            self._scratch.cleanup()
            self._scratch = None

    def __enter__(self) -> JsbsimUav:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def sim_time_s(self) -> float:
        return self.fdm.get_sim_time()

    def reset(
        self,
        target_pos: np.ndarray,
        target_vel: np.ndarray,
        rng: np.random.Generator,
        wind_kt: float = 0.0,
        wind_from_deg: float = 0.0,
    ) -> UavKinematics:
        """In-air start on the standoff circle around the target at a random bearing, tangent heading,
        cruise airspeed, engines running, trimmed for level flight in the given steady wind."""
        return self.reset_on_bearing(rng.uniform(-math.pi, math.pi), target_pos, target_vel, wind_kt, wind_from_deg)

    def reset_on_bearing(self, bearing: float, target_pos: np.ndarray, target_vel: np.ndarray, wind_kt: float = 0.0,
                         wind_from_deg: float = 0.0) -> UavKinematics:  # fmt: skip
        """`reset` at a given bearing (radians, from the target to the UAV)."""
        target_pos = np.asarray(target_pos, dtype=np.float64)
        pos_ne, heading = orbit_start(target_pos[None, :2], np.array([bearing]), self.radius_m, self.clockwise)
        north, east = float(pos_ne[0, 0]), float(pos_ne[0, 1])
        heading_rad = float(heading[0])
        lat, lon = ned_to_geodetic(north, east)
        wind_fps = wind_kt * KT_TO_MPS * M_TO_FT
        wind_from = math.radians(wind_from_deg)
        wind_n_fps, wind_e_fps = -wind_fps * math.cos(wind_from), -wind_fps * math.sin(wind_from)
        air_fps = self.airspeed_mps * M_TO_FT

        if not self._fresh:
            self._load_model()
        self._fresh = False
        self._next = None
        self.episode += 1
        fdm = self.fdm
        fdm["ic/terrain-elevation-ft"] = HOME_GROUND_MSL_M * M_TO_FT
        fdm["ic/lat-geod-deg"] = lat
        fdm["ic/long-gc-deg"] = lon
        fdm["ic/h-agl-ft"] = self.altitude_agl_m * M_TO_FT
        # The order matters: JSBSim's initial condition keeps the ground velocity when the wind changes,
        # so wind first, then the attitude, then the ground velocity = air velocity along the heading + wind.
        # (Trimming with ic/vt-kts after the wind leaves a large sideslip that the full trim cannot remove.)
        fdm["ic/vw-mag-fps"] = wind_fps
        fdm["ic/vw-dir-deg"] = math.degrees(math.atan2(wind_e_fps, wind_n_fps)) if wind_fps > 0 else 0.0
        fdm["ic/psi-true-deg"] = geo.wrap_360(math.degrees(heading_rad))
        fdm["ic/theta-deg"] = 2.0
        fdm["ic/phi-deg"] = 0.0
        fdm["ic/vn-fps"] = air_fps * math.cos(heading_rad) + wind_n_fps
        fdm["ic/ve-fps"] = air_fps * math.sin(heading_rad) + wind_e_fps
        fdm["ic/vd-fps"] = 0.0
        if not fdm.run_ic():
            raise RuntimeError(f"JSBSim could not initialise {self.aircraft}")
        fdm.get_propulsion().init_running(-1)
        try:
            fdm["simulation/do_simple_trim"] = 1
        except jsbsim.TrimFailureError as exc:
            raise RuntimeError(
                f"JSBSim cannot trim {self.aircraft} for level flight at {self.airspeed_mps} m/s and "
                f"{self.altitude_agl_m} m AGL (wind {wind_kt} kt): choose another airspeed or aircraft"
            ) from exc
        for i in range(self._engines):
            rpm = fdm[f"propulsion/engine[{i}]/engine-rpm"]
            if not rpm > 0:
                raise RuntimeError(f"{self.aircraft}: engine {i} is not running after the trim (rpm {rpm})")
        self._trim = _Trim(
            throttle=self._throttles[0].get_double_value(),
            elevator=self._elevator.get_double_value(),
            aileron=self._aileron.get_double_value(),
            rudder=self._rudder.get_double_value(),
            pitch_rad=self._theta.get_double_value(),
        )
        self._loops = _LoopState()
        self.kinematics = self._read_kinematics()
        self._update_guidance(target_pos, np.asarray(target_vel, dtype=np.float64))
        return self.kinematics

    # -- flight ------------------------------------------------------------------------------------

    def retarget(
        self, *, radius_m: float | None = None, altitude_agl_m: float | None = None,
        airspeed_mps: float | None = None, max_bank_deg: float | None = None,
    ) -> None:  # fmt: skip
        """New targets for the guidance and the inner loops, flown from the next physics step (and trimmed for at the
        next reset); None keeps a target. The caller checks the values (the autopilot's parameter limits)."""
        if radius_m is not None:
            self.radius_m = float(radius_m)
        if altitude_agl_m is not None:
            self.altitude_agl_m = float(altitude_agl_m)
        if airspeed_mps is not None:
            self.airspeed_mps = float(airspeed_mps)
        if max_bank_deg is not None:
            self.max_bank_deg = float(max_bank_deg)

    def step(self, target_pos: np.ndarray, target_vel: np.ndarray) -> UavKinematics:
        """One control period: the guidance update, then `substeps` physics steps of the inner loops."""
        if self.kinematics is None:
            raise RuntimeError("JsbsimUav.step before reset")
        self._update_guidance(np.asarray(target_pos, dtype=np.float64), np.asarray(target_vel, dtype=np.float64))
        for k in range(self.substeps):
            self._inner_loops(k * self.dt_s)
            self.fdm.run()
        self.kinematics = self._read_kinematics()
        return self.kinematics

    flies_ahead = False  # start_step flies the period at once: the simulator asks for each one when it is due

    def start_step(self, target_pos: np.ndarray, target_vel: np.ndarray) -> None:
        """`step`, collected by `finish_step`: the interface sim_bridge.flight_process.FlightProcess flies ahead with
        (here the period is flown at once)."""
        self._next = self.step(target_pos, target_vel)

    def finish_step(self) -> UavKinematics:
        next_kinematics, self._next = self._next, None
        if next_kinematics is None:
            raise RuntimeError("JsbsimUav.finish_step without start_step")
        return next_kinematics

    def _update_guidance(self, target_pos: np.ndarray, target_vel: np.ndarray) -> None:
        kin = self.kinematics
        rel = kin.pos_ned[None, :2] - target_pos[None, :2]
        rel_vel = kin.vel_ned[None, :2] - target_vel[None, :2]
        course, rate = standoff_guidance(
            rel, rel_vel, target_vel[None, :2], self.radius_m, np.array([kin.ground_speed_mps]), self.clockwise
        )
        self._guidance = _Guidance(float(course[0]), float(rate[0]))

    def _inner_loops(self, since_guidance_s: float) -> None:
        """The 120 Hz autopilot: reads the aircraft state and writes aileron, elevator, rudder and throttle."""
        g, trim, loops, dt = self.gains, self._trim, self._loops, self.dt_s
        phi = self._phi.get_double_value()
        theta = self._theta.get_double_value()
        vn = self._vn.get_double_value() * FT_TO_M
        ve = self._ve.get_double_value() * FT_TO_M
        climb = -self._vd.get_double_value() * FT_TO_M
        airspeed = self._vt.get_double_value() * FT_TO_M

        # course → bank → aileron
        guidance = self._guidance
        desired_course = guidance.course_rad + guidance.course_rate_rad_s * since_guidance_s
        bank_cmd = bank_command_scalar(
            math.atan2(ve, vn),
            desired_course,
            math.hypot(vn, ve),
            guidance.course_rate_rad_s,
            math.radians(self.max_bank_deg),
            g.course_per_s,
        )
        aileron = trim.aileron + g.roll_kp * (bank_cmd - phi) - g.roll_kd * self._p.get_double_value()

        # altitude → climb rate → flight-path angle → pitch → elevator (positive elevator pitches down)
        altitude_error = self.altitude_agl_m - self._agl.get_double_value() * FT_TO_M
        climb_cmd = min(max(g.climb_per_s * altitude_error, -g.max_climb_mps), g.max_climb_mps)
        gamma_error = (climb_cmd - climb) / max(airspeed, 1.0)
        pitch_cmd = trim.pitch_rad + loops.pitch_integral_rad + g.gamma_kp * gamma_error
        lo, hi = g.pitch_limits_rad
        if lo < pitch_cmd < hi:  # integrate only while the command is not limited (anti-windup)
            loops.pitch_integral_rad += g.gamma_ki_per_s * gamma_error * dt
        pitch_cmd = min(max(pitch_cmd, lo), hi)
        elevator = trim.elevator - g.pitch_kp * (pitch_cmd - theta) + g.pitch_kd * self._q.get_double_value()

        # airspeed → throttle
        speed_error = self.airspeed_mps - airspeed
        throttle = trim.throttle + loops.throttle_integral + g.speed_kp * speed_error
        if 0.0 < throttle < 1.0:
            loops.throttle_integral += g.speed_ki_per_s * speed_error * dt

        # sideslip → rudder (positive rudder yaws left and raises the sideslip)
        rudder = trim.rudder - g.sideslip_kp * self._beta.get_double_value()

        self._aileron.set_double_value(min(max(aileron, -1.0), 1.0))
        self._elevator.set_double_value(min(max(elevator, -1.0), 1.0))
        self._rudder.set_double_value(min(max(rudder, -1.0), 1.0))
        throttle = min(max(throttle, 0.0), 1.0)
        for node in self._throttles:
            node.set_double_value(throttle)

    def _read_kinematics(self) -> UavKinematics:
        fdm = self.fdm
        lat = fdm["position/lat-geod-deg"]
        lon = fdm["position/long-gc-deg"]
        north, east = geodetic_to_ned(lat, lon)
        agl = self._agl.get_double_value() * FT_TO_M
        vel = np.array([self._vn.get_double_value(), self._ve.get_double_value(), self._vd.get_double_value()])
        psi = self._psi.get_double_value()  # JSBSim: 0..2π
        pos_ned = np.array([north, east, -agl])
        vel_ned = vel * FT_TO_M
        pos_ned.flags.writeable = vel_ned.flags.writeable = False
        return UavKinematics(
            pos_ned=pos_ned,
            vel_ned=vel_ned,
            roll_rad=self._phi.get_double_value(),
            pitch_rad=self._theta.get_double_value(),
            yaw_rad=(psi + math.pi) % (2.0 * math.pi) - math.pi,
            airspeed_mps=self._vt.get_double_value() * FT_TO_M,
            alt_agl_m=agl,
            lat_deg=lat,
            lon_deg=lon,
            alt_msl_m=fdm["position/h-sl-meters"],
            throttle=self._throttles[0].get_double_value(),
            heading_deg=geo.wrap_360(math.degrees(psi)),
            climb_mps=-vel_ned[2],
        )

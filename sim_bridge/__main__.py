"""The simulator process: owns time, flies the world, publishes camera and UAV states, applies gimbal commands.

Lockstep by default, real time with --realtime / --rtf (sim_bridge.episodes, sim_bridge.realtime). This module
parses the command line, opens the bus and the links, runs the episodes and writes the run's summary.
"""

from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from kurl_msgs import cli
from kurl_msgs.config import ConfigError, KurlConfig
from kurl_msgs.parent_watch import end_with_parent
from kurl_msgs.profiling import add_profile_arg, profiled
from kurl_msgs.security import SecurityError, check_mavlink_url, security_config
from sim_bridge.bound import truth_pointing
from sim_bridge.cli import add_scenario_args, config_from_args
from sim_bridge.episodes import EpisodeRunner, Pacing, episode_line
from sim_bridge.flight import JsbsimUav
from sim_bridge.flight_process import FlightProcess, FlightProcessError
from sim_bridge.node import PeerError, SimNode, zenoh_transport
from sim_bridge.recorder import RunRecorder
from sim_bridge.simulator import Simulator


def settings_from_args(args: argparse.Namespace) -> tuple[KurlConfig, dict[str, Any]]:
    """The configuration and the Zenoh security fragment; raises ConfigError, SecurityError or ValueError."""
    timeouts = {}
    if args.peer_timeout is not None:
        timeouts["peer_wait_timeout_s"] = args.peer_timeout
    if args.lockstep_timeout is not None:
        timeouts["lockstep_timeout_s"] = args.lockstep_timeout
    cfg = config_from_args(args).with_overrides(network=timeouts)
    net = cfg.network
    for name, value in (("peer-timeout", net.peer_wait_timeout_s), ("lockstep-timeout", net.lockstep_timeout_s)):
        if not value > 0:
            raise ValueError(f"--{name} must be > 0 seconds, got {value}")
    check_mavlink_url(net.mavlink_out)
    if net.mavlink_out and net.mavlink_out != "none":
        from kurl_msgs.mavlink import signing_key_from

        signing_key_from(None)  # a $KURL_MAVLINK_KEY that is set must be a valid key (ValueError says why)
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    cli.check_network(cfg)  # the id and endpoint in the file must be as valid as on the command line
    extra = security_config(
        net.zenoh_endpoint, cli.tls_identity(args), args.acl_controller_cn or (), net.uav_id, net.zenoh_mode
    )
    return cfg, extra


def rtf_of(args: argparse.Namespace) -> float | None:
    """The pacing: --rtf, else 1 in real-time mode, else None (as fast as lockstep goes)."""
    return args.rtf if args.rtf is not None else (1.0 if args.realtime else None)


def run(args: argparse.Namespace) -> int:
    if args.bound_without_vibration and not args.bound:
        print("sim: --bound-without-vibration is a variant of --bound", file=sys.stderr)
        return 2
    try:
        cfg, zenoh_extra = settings_from_args(args)
    except (ConfigError, SecurityError, ValueError) as exc:
        print(f"sim: {exc}", file=sys.stderr)
        return 2
    pacing = Pacing(realtime=args.realtime, rtf=rtf_of(args))
    node = None
    if not args.bound:  # the bound flies without a controller, so without the bus
        import zenoh

        try:
            node = SimNode(cfg, zenoh_extra)
        except zenoh.ZError as exc:
            how = "listen on" if cfg.network.zenoh_mode == "peer" else "reach the Zenoh router at"
            print(f"sim: cannot {how} {cfg.network.zenoh_endpoint}: {exc}", file=sys.stderr)
            return 2
    try:
        video = _camera_video(args, cfg)
    except ValueError as exc:  # VideoError: no encoder, or a path it cannot write
        print(f"sim: {exc}", file=sys.stderr)
        if node is not None:
            node.close()
        return 2
    recorder = RunRecorder(Path(args.out) if args.out else None, cfg)
    # JSBSim's own output files (the aircraft's CSV, one per episode) only when asked for: nothing reads them, and
    # every run used to leave ~1 MB an episode in a temporary folder nobody removed
    jsbsim_dir = args.jsbsim_output
    if args.flight_in_process:
        from sim_bridge.mavlink_autopilot import autopilot_link

        uav = JsbsimUav(cfg, output_dir=jsbsim_dir)
        autopilot = autopilot_link(cfg, uav)
    else:  # the aircraft and its MAVLink link fly on another core, a period ahead (sim_bridge.flight_process)
        uav = FlightProcess(cfg, jsbsim_dir, mavlink=True)
        autopilot = None
    sim = Simulator(cfg, wind_kt=args.wind, wind_from_deg=args.wind_from, uav=uav)
    step_times = np.full((args.episodes * cfg.time.episode_steps, 2), np.nan) if args.step_times else None
    runner = EpisodeRunner(sim, node, recorder, pacing, autopilot, step_times, video,
                           partial(truth_pointing, knows_vibration=not args.bound_without_vibration) if args.bound
                           else None)  # fmt: skip
    wall_start = loop_start = time.perf_counter()
    loop_start_unix = time.time()
    # The first frame pays one-time initialisation (the recognizer's, ~1 s): spend it before step 0, while the
    # controller connects, not inside a real-time period. reset() reseeds everything, so runs stay bit-identical.
    try:
        sim.reset(seed=args.seed, episode=0)
        sim.recognize()
        if node is not None:
            node.wait_for_controller(cfg.network.peer_wait_timeout_s)
        loop_start, loop_start_unix = time.perf_counter(), time.time()
        for ep in range(args.episodes):
            metrics, missed = runner.fly_episode(ep, args.seed + ep)
            print(episode_line(metrics, missed if args.realtime else None), flush=True)
    except (PeerError, FlightProcessError) as exc:
        print(f"sim: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("sim: interrupted", file=sys.stderr)
        return 130
    finally:
        timing = {"wall_seconds": round(time.perf_counter() - wall_start, 3),
                  # from step 0, without the peer wait
                  "loop_wall_seconds": round(time.perf_counter() - loop_start, 3),
                  # of it, waiting for the controller's commands (lockstep; what the prefetch did not hide)
                  "command_wait_seconds": round(runner.command_wait_s, 3),
                  # the same span on the wall clock, where the runs of a fleet are put side by side
                  "loop_start_unix_s": round(loop_start_unix, 3), "loop_end_unix_s": round(time.time(), 3)}  # fmt: skip
        timing["video"] = video.close() if video is not None else None
        recorder.write_summary(_summary(args, cfg, runner, zenoh_extra, timing))
        recorder.close()
        if step_times is not None:
            np.save(args.step_times, step_times[: runner.steps_done])
        if autopilot is not None:
            autopilot.close()
        uav.close()
        if node is not None:
            node.close()
    return 0


def _summary(args: argparse.Namespace, cfg: KurlConfig, runner: EpisodeRunner, zenoh_extra: dict[str, Any],
             timing: dict[str, float]) -> dict[str, Any]:  # fmt: skip
    """summary.json: the recorder's tracking figures and what the run was, how it was paced, what it counted."""
    node, counts, recorder = runner.node, runner.counts, runner.recorder
    return recorder.summary({
        "controller": args.label,
        "uav_id": cfg.network.uav_id,
        "mavlink_system_id": cfg.network.mavlink_system_id,
        "mode": "realtime" if args.realtime else "lockstep",
        "rtf_requested": runner.pacing.rtf,
        "motion": cfg.target.motion,
        "disturbance": cfg.target.disturbance,
        "aircraft": cfg.uav.aircraft,
        "loss_start": cfg.loss.start_step if cfg.loss.enabled else None,
        "loss_steps": cfg.loss.steps if cfg.loss.enabled else None,
        "seed": args.seed,
        "sim_seconds": round(sum(e.steps for e in recorder.episodes) * cfg.time.control_period_s, 3),
        **timing,
        "commands_missed": counts.missed,
        "commands_late": counts.late,
        "failsafe_commands": counts.failsafe,
        "deadline_overruns": counts.overruns,
        **({} if node is None else {
            "commands_rejected": node.rejected,
            "commands_stale": node.stale,
            "controller_lost": node.controller_lost,
            "inbox_dropped": node.inbox.dropped,
            "transport": zenoh_transport(cfg.network.zenoh_endpoint, zenoh_extra),
        }),
    })  # fmt: skip


def _camera_video(args: argparse.Namespace, cfg: KurlConfig):
    """The camera video of --video (None without it: then its module is never imported)."""
    if not args.video:
        return None
    from sim_bridge.camera_video import CameraVideo, VideoError

    try:
        return CameraVideo(args.video, 1.0 / cfg.time.control_period_s, args.video_binning, cfg.camera.image_width_px,
                           cfg.camera.image_height_px)  # fmt: skip
    except VideoError as exc:
        raise ValueError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim_bridge", description=__doc__.split("\n\n")[0])
    add_scenario_args(p)
    p.add_argument("--out", default=None, help="write episodes.csv and summary.json here")
    p.add_argument("--label", default="unknown", help="controller name recorded in summary.json")
    p.add_argument(
        "--bound",
        action="store_true",
        help="no controller: the simulator points at the true target and zooms in fully (the truth-fed "
        "limit of the tracking figures, for comparison; never a method)",
    )
    p.add_argument(
        "--bound-without-vibration",
        action="store_true",
        help="with --bound: point at the true target as the gimbal's encoders see it, without the camera "
        "vibration they miss (what a controller that knew the target exactly could do)",
    )
    p.add_argument(
        "--video",
        default=None,
        metavar="FILE.mp4",
        help="write the camera's video with the tracker's overlay (H.264; needs the video extra)",
    )
    p.add_argument(
        "--video-binning",
        type=int,
        choices=(1, 2, 4),
        default=2,
        help="the video's readout: 1 = 1024 x 768, 2 = 512 x 384 (default), 4 = 256 x 192",
    )
    p.add_argument(
        "--peer-timeout", type=cli.seconds, default=None, help="seconds to wait for the controller before step 0"
    )
    p.add_argument(
        "--lockstep-timeout", type=cli.seconds, default=None, help="seconds to wait for each command in lockstep"
    )
    p.add_argument(
        "--flight-in-process",
        action="store_true",
        help="fly the aircraft in this process (one core) instead of a child process a period ahead",
    )
    p.add_argument(
        "--jsbsim-output",
        default=None,
        metavar="DIR",
        help="write JSBSim's own output files (the aircraft model's CSV, one per episode) to DIR",
    )
    p.add_argument(
        "--step-times",
        default=None,
        metavar="FILE.npy",
        help="save per-step wall times [steps, 2] (step, wait for the command; s) for soak analysis",
    )
    g = cli.add_tls_args(
        p,
        "Zenoh over mutual TLS (endpoint tls/HOST:PORT) and access control",
        ca_help="CA certificate (PEM) that signs every peer's certificate",
        cert_help="the simulator's certificate (PEM; its names must cover HOST)",
    )
    g.add_argument(
        "--acl-controller-cn",
        action="append",
        default=[],
        metavar="CN",
        help="access control: only a peer whose certificate has this common name may publish gimbal "
        "commands or declare the controller's liveliness (repeatable)",
    )
    add_profile_arg(p)
    return p  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    end_with_parent()  # started by `just hil` or an evaluation: ends with it (its SIGTERM, when that one is killed)
    return profiled(args.profile_out, run, args)


if __name__ == "__main__":
    sys.exit(main())

"""Scenario flags shared by `python -m sim_bridge`, `just hil` and the evaluation, and their mapping onto the config."""

from __future__ import annotations

import argparse
from pathlib import Path

from kurl_msgs import cli
from kurl_msgs.config import DISTURBANCES, MOTIONS, KurlConfig, load_config


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument("--config", type=Path, default=None, help="configuration file (default config/kurl.toml)")
    g.add_argument("--episodes", type=cli.positive(int), default=1)
    g.add_argument("--steps", type=cli.positive(int), default=None, help="steps per episode (default 400)")
    g.add_argument("--motion", choices=MOTIONS, default=None)
    g.add_argument("--disturbance", choices=DISTURBANCES, default=None)
    g.add_argument("--seed", type=int, default=0, help="episode i uses seed + i")
    g.add_argument("--aircraft", default=None, help="JSBSim aircraft model (default c172x)")
    g.add_argument("--altitude", type=cli.positive(float), default=None, help="m above ground")
    g.add_argument("--vehicle-speed", type=cli.finite(), default=None, help="m/s")
    g.add_argument("--wind", type=cli.finite(), default=0.0, help="wind speed, kt")
    g.add_argument("--wind-from", type=cli.real, default=270.0, help="wind direction it blows from, deg")
    g.add_argument(
        "--distractors",
        type=int,
        default=None,
        help="other vehicles like the target on the ground (default 0, the paper's scene)",
    )
    g.add_argument("--loss-start", type=int, default=None, help="signal-loss start step (the paper: 100)")
    g.add_argument("--loss-steps", type=int, default=None, help="signal-loss length (the paper: 20)")
    g.add_argument("--uav-id", type=cli.uav_id, default=None)
    g.add_argument("--endpoint", type=cli.endpoint, default=None, help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    cli.add_vehicle_args(g)
    g.add_argument(
        "--rtf",
        type=cli.finite(positive=True),
        default=None,
        help="pace to the wall clock at this real-time factor (default: as fast as possible)",
    )
    g.add_argument(
        "--realtime",
        action="store_true",
        help="real-time mode: never wait for a command, count late/missing ones (implies --rtf 1 if not given)",
    )
    g.add_argument(
        "--mavlink-out", default=None, help="MAVLink telemetry URL (default udpout:127.0.0.1:14550; 'none' disables)"
    )


def config_from_args(args: argparse.Namespace) -> KurlConfig:
    cfg = load_config(args.config)
    target, uav, loss, time, scene = {}, {}, {}, {}, {}
    if args.motion:
        target["motion"] = args.motion
    if args.disturbance:
        target["disturbance"] = args.disturbance
    if args.vehicle_speed is not None:
        target["speed_mps"] = args.vehicle_speed
    if args.aircraft:
        uav["aircraft"] = args.aircraft
    if args.altitude is not None:
        uav["altitude_agl_m"] = args.altitude
    if args.loss_start is not None:
        loss["start_step"] = args.loss_start
    if args.loss_steps is not None:
        loss["steps"] = args.loss_steps
    if args.distractors is not None:
        scene["distractors"] = args.distractors
    if args.steps is not None:
        time["episode_steps"] = args.steps
    return cfg.with_overrides(
        target=target, uav=uav, loss=loss, time=time, scene=scene, network=cli.network_overrides(args)
    )

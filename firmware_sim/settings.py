"""The onboard process's settings: the command line, the configuration file, the policy and the keys, checked
before anything is opened."""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

from firmware_sim.controllers import Controller, ModelError, make_controller
from firmware_sim.onboard import WATCHDOG_PERIODS
from kurl_msgs import cli
from kurl_msgs.config import ConfigError, KurlConfig, load_config
from kurl_msgs.paths import CONTROLLER_NAMES, DEFAULT_POLICIES
from kurl_msgs.security import check_mavlink_url, security_config

CONTROLLERS = CONTROLLER_NAMES


def resolve_controller(name: str, model: str | Path | None) -> tuple[str, Path | None]:
    """Map a user-facing controller name onto a controller kind and model file."""
    if name in DEFAULT_POLICIES:
        return "onnx", Path(model) if model else DEFAULT_POLICIES[name]
    if name == "onnx":
        if not model:
            raise ModelError("--controller onnx needs --model PATH")
        return "onnx", Path(model)
    return name, None


def policy_model(controller: str, model: str | Path | None) -> str | None:
    """The policy a switch to the onnx controller loads: --model, else the one the process started with."""
    if model:
        return str(model)
    return str(DEFAULT_POLICIES[controller]) if controller in DEFAULT_POLICIES else None


@dataclass(frozen=True)
class Settings:
    """Everything the process needs, checked before anything is opened."""

    cfg: KurlConfig
    controller: Controller
    watchdog_s: float
    time_scale: float
    zenoh_extra: dict
    signing_key: bytes | None


def settings_from_args(args: argparse.Namespace, environ: dict[str, str] | os._Environ[str] = os.environ) -> Settings:
    """Validate the command line, the configuration file, the policy and the keys; raises ConfigError, ModelError,
    SecurityError or ValueError with the reason."""
    cfg = load_config(args.config).with_overrides(network=cli.network_overrides(args))
    cli.check_network(cfg)  # a bad id in the file is as bad as one on the command line
    check_mavlink_url(cfg.network.mavlink_out)
    net = cfg.network
    extra = security_config(net.zenoh_endpoint, cli.tls_identity(args), uav_id=net.uav_id, zenoh_mode=net.zenoh_mode)
    from kurl_msgs.mavlink import signing_key_from  # pymavlink, which the camera component loads anyway

    signing_key = signing_key_from(args.signing_key, environ)
    kind, model = resolve_controller(args.controller, args.model)
    try:
        controller = make_controller(kind, cfg, model)
    except ArithmeticError as exc:  # a configuration the controller's design equations cannot use
        raise ConfigError(f"configuration unusable by the {kind} controller: {type(exc).__name__}: {exc}") from None
    time_scale = args.rtf if args.rtf else 1.0
    watchdog_s = WATCHDOG_PERIODS * cfg.time.control_period_s / args.rtf if args.rtf else args.watchdog_s
    return Settings(cfg, controller, watchdog_s, time_scale, extra, signing_key)

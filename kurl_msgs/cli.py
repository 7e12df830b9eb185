"""Command-line plumbing every process shares: argument types that refuse bad values with the reason, the network
flags (Zenoh endpoint, uav id, mutual-TLS identity) and their mapping onto the configuration.

argparse calls the types below while it parses, so a malformed value is a usage error (exit 2) naming the flag,
before anything is opened.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

from kurl_msgs import keys
from kurl_msgs.config import MAX_VEHICLE_SYSTEM_ID, ZENOH_MODES, KurlConfig
from kurl_msgs.security import SecurityError, TlsIdentity, endpoint_protocol


def _number(text: str, what: str = "a number") -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def finite(*, positive: bool = False) -> Callable[[str], float]:
    """A finite number, >= 0 (or > 0 with `positive`)."""

    def parse(text: str) -> float:
        value = _number(text)
        if not math.isfinite(value) or value < 0 or (positive and value == 0):
            raise argparse.ArgumentTypeError(f"must be a finite number {'>' if positive else '>='} 0, got {text}")
        return value

    return parse


def real(text: str) -> float:
    """Any finite number."""
    value = _number(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def positive(kind: type[int] | type[float]) -> Callable[[str], int | float]:
    """An int or float > 0 (a float may be inf: 'as long as it takes')."""

    def parse(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


def seconds(text: str) -> float:
    """A finite number of seconds > 0."""
    value = _number(text, "a number of seconds")
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds > 0, got {text}")
    return value


def probability(text: str) -> float:
    value = _number(text, "a probability")
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def checked_by(check: Callable[[str], object]) -> Callable[[str], str]:
    """An argument type that keeps the text `check` accepts, and makes the ValueError it raises a usage error with
    its reason."""

    def parse(text: str) -> str:
        try:
            check(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return text

    return parse


uav_id = checked_by(keys.controller_alive)  # an id that makes valid Zenoh key expressions


def system_id(text: str) -> int:
    """A vehicle's MAVLink system id, 1..254 (255 is the ground station's)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer system id, got {text!r}") from None
    if not 1 <= value <= MAX_VEHICLE_SYSTEM_ID:
        raise argparse.ArgumentTypeError(
            f"must be in 1..{MAX_VEHICLE_SYSTEM_ID} (255 is the ground station), got {text}"
        )
    return value


def add_vehicle_args(group: argparse._ArgumentGroup | argparse.ArgumentParser) -> None:
    """--zenoh-mode and --system-id: how a vehicle's process joins the bus, and its MAVLink system."""
    group.add_argument(
        "--zenoh-mode",
        choices=ZENOH_MODES,
        default=None,
        help="peer: the simulator listens on --endpoint and its controller connects (default); "
        "client: both connect to the Zenoh router at --endpoint",
    )
    group.add_argument("--system-id", type=system_id, default=None, help="this vehicle's MAVLink system id (default 1)")


endpoint = checked_by(endpoint_protocol)  # a Zenoh endpoint proto/host:port (SecurityError is a ValueError)


def add_tls_args(parser: argparse.ArgumentParser, title: str, ca_help: str, cert_help: str) -> argparse._ArgumentGroup:
    """--tls-ca/--tls-cert/--tls-key in a group of their own."""
    g = parser.add_argument_group(title)
    g.add_argument("--tls-ca", default=None, help=ca_help)
    g.add_argument("--tls-cert", default=None, help=cert_help)
    g.add_argument("--tls-key", default=None, help="its private key (PEM)")
    return g


def tls_identity(args: argparse.Namespace) -> TlsIdentity | None:
    """The TLS identity from --tls-ca/--tls-cert/--tls-key: all three, or none."""
    given = [args.tls_ca, args.tls_cert, args.tls_key]
    if not any(given):
        return None
    if not all(given):
        raise SecurityError("TLS needs all of --tls-ca, --tls-cert and --tls-key")
    return TlsIdentity(Path(args.tls_ca), Path(args.tls_cert), Path(args.tls_key))


def network_overrides(args: argparse.Namespace) -> dict[str, str | int]:
    """The [network] entries that --uav-id, --endpoint, --mavlink-out, --zenoh-mode and --system-id override (those
    given)."""
    overrides = {}
    for flag, key in (("uav_id", "uav_id"), ("endpoint", "zenoh_endpoint"), ("mavlink_out", "mavlink_out"),
                      ("zenoh_mode", "zenoh_mode"), ("system_id", "mavlink_system_id")):  # fmt: skip
        value = getattr(args, flag, None)
        if value:
            overrides[key] = value
    return overrides


def check_network(cfg: KurlConfig) -> None:
    """What the configuration file holds must be as valid as what a flag would: a bad id or endpoint in the file is
    refused the same way (SecurityError / ValueError)."""
    keys.controller_alive(cfg.network.uav_id)
    endpoint_protocol(cfg.network.zenoh_endpoint)

"""Zenoh transport security as configuration fragments: mutual TLS and access control (stdlib only).

Each builder returns a flat `{config path: value}` dict for `kurl_msgs.bus.zenoh_config(extra=...)`, which inserts
every entry with `zenoh.Config.insert_json5`. Nothing here imports zenoh.

Mutual TLS: every process holds one certificate, signed by the project's CA, and presents it both when it listens
and when it connects; each side verifies the other's against the CA. The endpoint must then be `tls/HOST:PORT`, and
HOST must be a name or address in the listener's certificate (subjectAltName).

Endpoints are checked here too (`endpoint_protocol`, `check_mavlink_url`), so a process refuses a malformed one
before it opens anything.

Access control: the simulator's session admits a gimbal command, and the controller's liveliness token, only from a
peer whose certificate's common name is the controller's. Everyone who passed the TLS handshake may still subscribe
to what the simulator publishes (a ground station, a logger). Zenoh filters on ingress, in the simulator's own
session, so a forged command is dropped before any subscriber callback runs.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kurl_msgs import keys

_TLS = "transport/link/tls"
_ENDPOINT = re.compile(r"^(?P<proto>[a-z]+)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(?P<port>[0-9]{1,5})$")
_PEM_MARKERS = {"certificate": b"-----BEGIN CERTIFICATE-----", "private key": b"-----BEGIN "}
# An X.509 common name as a certificate may carry it: printable, no control characters, at most 64 (RFC 5280).
_COMMON_NAME = re.compile(r"^[A-Za-z0-9 ._:@-]{1,64}$")


class SecurityError(ValueError):
    """Security settings that cannot be used: missing or non-PEM files, an endpoint that is not TLS, a bad name."""


@dataclass(frozen=True)
class TlsIdentity:
    """One process's identity on a mutually authenticated link: the CA it trusts, its certificate and key (PEM)."""

    ca_certificate: Path
    certificate: Path
    private_key: Path

    def check(self) -> None:
        """Raise SecurityError unless all three files exist and look like PEM of the right kind."""
        for what, path, marker in (
            ("CA certificate", self.ca_certificate, _PEM_MARKERS["certificate"]),
            ("certificate", self.certificate, _PEM_MARKERS["certificate"]),
            ("private key", self.private_key, _PEM_MARKERS["private key"]),
        ):
            try:
                head = Path(path).read_bytes()[:4096]
            except OSError as exc:
                raise SecurityError(f"TLS {what} {path}: {exc.strerror or exc}") from None
            if marker not in head:
                raise SecurityError(f"TLS {what} {path} is not a PEM file ({marker.decode()} missing)")


def endpoint_protocol(endpoint: str) -> str:
    """The protocol of a Zenoh endpoint `proto/host:port` (e.g. "tcp", "tls"); SecurityError if malformed."""
    match = _ENDPOINT.match(endpoint)
    if match is None or not 0 < int(match["port"]) < 65536:
        raise SecurityError(f"endpoint {endpoint!r} is not of the form proto/host:port (e.g. tcp/127.0.0.1:7447)")
    return match["proto"]


def check_mavlink_url(url: str) -> None:
    """`none`, or udpout:HOST:PORT / udpin:HOST:PORT with a port in 1..65535 (0 for udpin: any free port)."""
    if not url or url == "none":
        return
    mode, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if (
        mode not in ("udpout", "udpin")
        or not host
        or not (port.isascii() and port.isdigit())
        or not int(mode == "udpout") <= int(port) < 65536
    ):
        raise SecurityError(f"MAVLink url must be none, udpout:HOST:PORT or udpin:HOST:PORT, got {url!r}")


def tls_config(identity: TlsIdentity, *, mutual: bool = True) -> dict[str, Any]:
    """Config entries for Zenoh over TLS with `identity` on both the listening and the connecting side.

    With `mutual` (the default) a listener refuses peers without a certificate signed by the CA.
    """
    identity.check()
    cert, key = str(identity.certificate), str(identity.private_key)
    return {
        f"{_TLS}/root_ca_certificate": str(identity.ca_certificate),
        f"{_TLS}/listen_certificate": cert,
        f"{_TLS}/listen_private_key": key,
        f"{_TLS}/connect_certificate": cert,
        f"{_TLS}/connect_private_key": key,
        f"{_TLS}/enable_mtls": mutual,
        # a peer that is not who its certificate says must fail the handshake, not just be logged
        f"{_TLS}/verify_name_on_connect": True,
    }


def gimbal_command_acl(uav_id: str, controller_common_names: Sequence[str]) -> dict[str, Any]:
    """Access control for the simulator's session: only `controller_common_names` may command the gimbal.

    Default deny. Allowed for every authenticated peer: declaring subscribers and liveliness subscribers anywhere
    under the vehicle's keys, receiving what the simulator publishes (`sim/**`) and its liveliness token. Allowed for
    the controller only: publishing under `fw/**` (gimbal commands, status) and declaring the `fw/alive` token, so
    no one else can pose as a present controller either.
    """
    names = list(controller_common_names)
    if not names:
        raise SecurityError("gimbal_command_acl needs at least one controller certificate common name")
    for name in names:
        if not _COMMON_NAME.match(name):
            raise SecurityError(f"{name!r} is not a certificate common name (1-64 of [A-Za-z0-9 ._:@-])")
    keys.controller_alive(uav_id)  # validates the id
    root = f"{keys.ROOT}/{uav_id}"
    rules = [
        {"id": "subscribe", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [f"{root}/**"]},
        {"id": "simulator-out", "permission": "allow", "flows": ["egress"], "messages": ["put", "liveliness_token"],
         "key_exprs": [f"{root}/sim/**"]},
        {"id": "controller-in", "permission": "allow", "flows": ["ingress"], "messages": ["put", "liveliness_token"],
         "key_exprs": [f"{root}/fw/**"]},
    ]  # fmt: skip
    subjects = [
        {"id": "controller", "cert_common_names": names},
        {"id": "any-peer"},  # no property: matches every peer (all of them passed the mutual TLS handshake)
    ]
    policies = [
        {"id": "everyone", "rules": ["subscribe", "simulator-out"], "subjects": ["any-peer"]},
        {"id": "controller", "rules": ["controller-in"], "subjects": ["controller"]},
    ]
    return {
        "access_control": {
            "enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies,
        }
    }  # fmt: skip


def security_config(
    endpoint: str,
    identity: TlsIdentity | None,
    acl_controller_names: Sequence[str] = (),
    uav_id: str = "uav1",
    zenoh_mode: str = "peer",
) -> dict[str, Any]:
    """The `extra` fragment for a process: TLS when `identity` is given, plus the simulator's access control when
    `acl_controller_names` are. Checks that the combination makes sense for `endpoint` and `zenoh_mode`."""
    protocol = endpoint_protocol(endpoint)
    if zenoh_mode == "client" and (identity is not None or acl_controller_names or protocol == "tls"):
        # the certificates and the access control are set up for the direct link, where the simulator listens
        raise SecurityError(
            "mutual TLS and access control cover the direct simulator-controller link (zenoh_mode "
            "peer); through a Zenoh router (zenoh_mode client) the endpoint is tcp/HOST:PORT"
        )
    if identity is None:
        if protocol == "tls":
            raise SecurityError(f"endpoint {endpoint} is TLS: give a CA certificate, a certificate and a key")
        if acl_controller_names:
            raise SecurityError("access control by certificate common name needs TLS (a certificate and a key)")
        return {}
    if protocol != "tls":
        raise SecurityError(f"a TLS identity was given but the endpoint {endpoint} is {protocol}/: use tls/HOST:PORT")
    extra = tls_config(identity)
    if acl_controller_names:
        extra.update(gimbal_command_acl(uav_id, acl_controller_names))
    return extra

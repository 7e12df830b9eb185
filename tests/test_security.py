"""Zenoh over mutual TLS with access control: certificates made here with openssl; only the controller's certificate
may command the gimbal, a peer without a certificate from the project's CA gets nothing at all."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from benchmarks.faults import processes
from kurl_msgs import keys
from kurl_msgs.bus import Inbox, zenoh_config
from kurl_msgs.security import (
    SecurityError,
    TlsIdentity,
    endpoint_protocol,
    gimbal_command_acl,
    security_config,
    tls_config,
)
from kurl_msgs.wire import GimbalCmd, GimbalMode
from sim_bridge.hil import free_port

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]
CONTROLLER_CN = "kurl-controller"
INTRUDER_SETPOINT = {"pitch_deg": 29.0, "yaw_deg": 123.0, "roll_deg": 0.0, "zoom": 11.0}
STEPS = 40

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def make_pki(folder: Path, hosts: tuple[str, ...] = ("localhost", "127.0.0.1")) -> dict[str, TlsIdentity]:
    """A CA and certificates under it: "simulator" (valid for `hosts`), "controller" (CN kurl-controller) and
    "intruder" (CN intruder); and "forged": CN kurl-controller too, but signed by another CA."""
    folder.mkdir(parents=True, exist_ok=True)

    def ca(name: str) -> tuple[Path, Path]:
        key, cert = folder / f"{name}.key", folder / f"{name}.pem"
        _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", str(key),
                 "-out", str(cert), "-days", "2", "-subj", f"/CN={name}")  # fmt: skip
        return cert, key

    def leaf(name: str, cn: str, signer: tuple[Path, Path], ca_cert: Path) -> TlsIdentity:
        key, csr, cert, ext = (folder / f"{name}{suffix}" for suffix in (".key", ".csr", ".pem", ".ext"))
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", str(key),
                 "-out", str(csr), "-subj", f"/CN={cn}")  # fmt: skip
        names = ",".join(f"IP:{h}" if h.replace(".", "").isdigit() else f"DNS:{h}" for h in hosts)
        ext.write_text(f"subjectAltName={names}\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n"
                       "extendedKeyUsage=serverAuth,clientAuth\n")  # fmt: skip
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(signer[0]), "-CAkey", str(signer[1]), "-CAcreateserial",
                 "-out", str(cert), "-days", "2", "-extfile", str(ext))  # fmt: skip
        return TlsIdentity(ca_cert, cert, key)

    root, rogue = ca("kurl-test-ca"), ca("rogue-ca")
    return {
        "simulator": leaf("simulator", "kurl-simulator", root, root[0]),
        "controller": leaf("controller", CONTROLLER_CN, root, root[0]),
        "intruder": leaf("intruder", "intruder", root, root[0]),
        "forged": leaf("forged", CONTROLLER_CN, rogue, rogue[0]),  # trusts its own CA, so it would accept ours
    }


def tls_flags(identity: TlsIdentity) -> list[str]:
    return ["--tls-ca", str(identity.ca_certificate), "--tls-cert", str(identity.certificate),
            "--tls-key", str(identity.private_key)]  # fmt: skip


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"))


class Peer:
    """A Zenoh peer of the test's own on the simulator's endpoint: counts the camera states it sees and can flood
    gimbal commands for every step of the run."""

    def __init__(self, endpoint: str, identity: TlsIdentity, uav_id: str = "uav1") -> None:
        import zenoh

        self.session = zenoh.open(zenoh_config(endpoint, listen=False, extra=tls_config(identity)))
        self.seen = Inbox(maxsize=100_000)
        self._sub = self.session.declare_subscriber(keys.camera_state(uav_id), self.seen)
        self._pub = self.session.declare_publisher(keys.gimbal_cmd(uav_id))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0

    def flood(self, steps: int, period_s: float = 0.005) -> None:
        """Commands answering steps 0..steps-1 of episode 0, over and over: whichever step the simulator waits for,
        one of these is there first unless something stops it."""
        commands = [
            GimbalCmd(k, 0, episode=0, mode=GimbalMode.TRACK, **INTRUDER_SETPOINT).encode() for k in range(steps)
        ]

        def run() -> None:
            while not self._stop.is_set():
                for payload in commands:
                    self._pub.put(payload)
                self.sent += len(commands)
                time.sleep(period_s)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        self.session.close()


def run_secured(tmp: Path, pki: dict[str, TlsIdentity], name: str, acl: bool, intruders: bool):
    """A lockstep run over mutual TLS (and access control if `acl`), with or without the intruders attached."""
    endpoint, out = f"tls/localhost:{free_port()}", tmp / name
    sim_flags = tls_flags(pki["simulator"]) + (["--acl-controller-cn", CONTROLLER_CN] if acl else [])
    peers: list[Peer] = []
    with processes() as children:
        sim = subprocess.Popen(
            [PY, "-m", "sim_bridge", "--steps", str(STEPS), "--seed", "5", "--endpoint", endpoint, "--out", str(out),
             "--mavlink-out", "none", "--peer-timeout", "30", *sim_flags],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        children.append(sim)
        try:
            if intruders:
                peers = [Peer(endpoint, pki["intruder"]), Peer(endpoint, pki["forged"])]
                for peer in peers:
                    peer.flood(STEPS)
                # before the controller comes, the intruder whose certificate our CA signed is connected to the
                # simulator and flooding (the forged one never connects: that is the point)
                deadline = time.monotonic() + 60.0
                while not (peers[0].session.info.peers_zid() and peers[0].sent) and time.monotonic() < deadline:
                    time.sleep(0.01)
                assert peers[0].session.info.peers_zid(), "the intruder never reached the simulator"
            children.append(subprocess.Popen(
                [PY, "-m", "firmware_sim", "--controller", "kalman", "--endpoint", endpoint, "--mavlink-out", "none",
                 *tls_flags(pki["controller"])], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            ))  # fmt: skip
            _, err = sim.communicate(timeout=120)
        finally:
            seen = [len(p.seen.drain()) for p in peers]
            sent = [p.sent for p in peers]
            for peer in peers:
                peer.close()
    assert sim.returncode == 0, err
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    return rows, json.loads((out / "summary.json").read_text()), seen, sent


def intruder_steps(rows: list[dict[str, str]]) -> int:
    """Steps that applied the intruder's setpoint."""
    return sum(float(r["cmd_pitch_deg"]) == INTRUDER_SETPOINT["pitch_deg"] for r in rows)


# ---- the fragments ---------------------------------------------------------------------------------------------------
def test_fragments_check_what_they_are_given(pki, tmp_path):
    identity = pki["controller"]
    assert security_config("tcp/127.0.0.1:7447", None) == {}
    fragment = security_config("tls/localhost:7447", pki["simulator"], [CONTROLLER_CN], "uav1")
    assert fragment["transport/link/tls/enable_mtls"] is True
    acl = fragment["access_control"]
    assert acl["default_permission"] == "deny"
    assert {"id": "controller", "cert_common_names": [CONTROLLER_CN]} in acl["subjects"]
    controller_rules = next(p["rules"] for p in acl["policies"] if p["subjects"] == ["controller"])
    for rule in (r for r in acl["rules"] if r["id"] in controller_rules):
        assert rule["key_exprs"] == ["kurl/uav1/fw/**"] and rule["flows"] == ["ingress"]
    with pytest.raises(SecurityError, match="endpoint tls/localhost:7447 is TLS"):
        security_config("tls/localhost:7447", None)
    with pytest.raises(SecurityError, match="use tls/HOST:PORT"):
        security_config("tcp/127.0.0.1:7447", identity)
    with pytest.raises(SecurityError, match="needs TLS"):
        security_config("tcp/127.0.0.1:7447", None, [CONTROLLER_CN])
    for bad in ("127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "tcp/a b:1", ""):
        with pytest.raises(SecurityError):
            endpoint_protocol(bad)
    with pytest.raises(SecurityError, match="not a PEM"):
        tls_config(TlsIdentity(identity.ca_certificate, identity.private_key, identity.private_key))
    with pytest.raises(SecurityError, match="No such file"):
        tls_config(TlsIdentity(tmp_path / "missing.pem", identity.certificate, identity.private_key))
    with pytest.raises(SecurityError):
        gimbal_command_acl("uav1", [])
    with pytest.raises(SecurityError):
        gimbal_command_acl("uav1", ['kurl"controller'])
    with pytest.raises(ValueError):
        gimbal_command_acl("uav 1", [CONTROLLER_CN])


def test_fragments_are_zenoh_configuration(pki):
    for listen, identity in ((True, pki["simulator"]), (False, pki["controller"])):
        extra = security_config("tls/localhost:7447", identity, [CONTROLLER_CN] if listen else [])
        cfg = zenoh_config("tls/localhost:7447", listen=listen, extra=extra)
        assert json.loads(cfg.get_json("transport/link/tls/enable_mtls")) is True
        if listen:
            assert json.loads(cfg.get_json("access_control/default_permission")) == "deny"


def test_process_flags_refuse_a_half_configured_tls(pki):
    ca = str(pki["controller"].ca_certificate)
    for module in ("firmware_sim", "sim_bridge"):
        result = subprocess.run([PY, "-m", module, "--endpoint", "tls/localhost:7447", "--tls-ca", ca, "--mavlink-out",
                                 "none", *(["--controller", "kalman"] if module == "firmware_sim" else [])],
                                cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert result.returncode == 2 and "TLS needs all of --tls-ca, --tls-cert and --tls-key" in result.stderr


# ---- through the processes -------------------------------------------------------------------------------------------
def test_only_the_controller_may_command_the_gimbal(tmp_path, pki):
    rows, summary, seen, sent = run_secured(tmp_path, pki, "acl", acl=True, intruders=True)
    assert summary["transport"] == "tls (mutual) + access control"
    assert min(sent) > 10 * STEPS  # both intruders kept publishing for the whole run
    # not one of thousands of forged commands reached the simulator: none applied, none even seen and dropped
    assert intruder_steps(rows) == 0
    assert summary["commands_stale"] == 0 and summary["commands_rejected"] == 0
    assert len(rows) == STEPS and summary["commands_missed"] == 0
    intruder_seen, forged_seen = seen
    assert intruder_seen > 0  # an authenticated peer may watch ...
    assert forged_seen == 0  # ... one without a certificate from our CA gets nothing at all
    # control: the same attack without access control takes the gimbal over
    rows, summary, seen, _ = run_secured(tmp_path, pki, "no-acl", acl=False, intruders=True)
    assert summary["transport"] == "tls (mutual)"
    assert intruder_steps(rows) > 0 and summary["commands_stale"] > 0
    assert seen[1] == 0  # mutual TLS alone already keeps the forged certificate out


def test_a_controller_with_the_wrong_certificate_is_not_a_controller(tmp_path, pki):
    endpoint = f"tls/localhost:{free_port()}"
    with processes() as children:
        for who in ("intruder", "forged"):
            children.append(subprocess.Popen(
                [PY, "-m", "firmware_sim", "--controller", "kalman", "--endpoint", endpoint, "--mavlink-out", "none",
                 *tls_flags(pki[who])], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            ))  # fmt: skip
        sim = subprocess.run(
            [PY, "-m", "sim_bridge", "--steps", "5", "--endpoint", endpoint, "--mavlink-out", "none",
             "--peer-timeout", "3", *tls_flags(pki["simulator"]), "--acl-controller-cn", CONTROLLER_CN],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert sim.returncode == 3 and "no controller on kurl/uav1/fw/alive" in sim.stderr

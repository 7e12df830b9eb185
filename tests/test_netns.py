"""HIL over a real network: the simulator and the controller in two network namespaces joined by a veth pair
(10.200.0.1/30 and 10.200.0.2/30, loopback down in both), in lockstep over TCP and over mutual TLS with access
control. Skips, with the reason, where namespaces cannot be made (not root, no `ip`, no permission)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from benchmarks.faults import processes
from sim_bridge.hil import free_port
from tests.test_security import CONTROLLER_CN, INTRUDER_SETPOINT, make_pki, tls_flags

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]
SIM_ADDR, FW_ADDR = "10.200.0.1", "10.200.0.2"  # this test's own two hosts; nothing else is ever addressed
STEPS = 60
SIM_ARGS = ["--episodes", "2", "--steps", str(STEPS), "--motion", "random", "--seed", "7", "--disturbance", "both",
            "--mavlink-out", "none"]  # fmt: skip

pytestmark = pytest.mark.netns


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True)


def _why_no_namespaces() -> str | None:
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    probe = f"kurl-probe-{os.getpid()}"
    made = _ip("netns", "add", probe)
    if made.returncode != 0:
        return f"cannot create a network namespace: {made.stderr.strip()}"
    _ip("netns", "del", probe)
    return None


@pytest.fixture(scope="module")
def veth():
    """Two namespaces, "sim" with 10.200.0.1 and "fw" with 10.200.0.2, on the two ends of one veth pair."""
    reason = _why_no_namespaces()
    if reason:
        pytest.skip(reason)
    tag = os.getpid() % 1_000_000
    ns = {"sim": f"kurl-sim-{tag}", "fw": f"kurl-fw-{tag}"}
    dev = {"sim": f"kv{tag}s", "fw": f"kv{tag}f"}  # at most 15 characters
    steps = [
        ("netns", "add", ns["sim"]), ("netns", "add", ns["fw"]),
        ("link", "add", dev["sim"], "type", "veth", "peer", "name", dev["fw"]),
        ("link", "set", dev["sim"], "netns", ns["sim"]), ("link", "set", dev["fw"], "netns", ns["fw"]),
        ("-n", ns["sim"], "addr", "add", f"{SIM_ADDR}/30", "dev", dev["sim"]),
        ("-n", ns["fw"], "addr", "add", f"{FW_ADDR}/30", "dev", dev["fw"]),
        ("-n", ns["sim"], "link", "set", dev["sim"], "up"), ("-n", ns["fw"], "link", "set", dev["fw"], "up"),
    ]  # fmt: skip
    try:
        for args in steps:
            result = _ip(*args)
            if result.returncode != 0:
                pytest.skip(f"cannot set up the veth pair (ip {' '.join(args)}): {result.stderr.strip()}")
        yield ns, dev
    finally:
        for name in ns.values():
            _ip("netns", "del", name)  # takes its end of the veth pair with it


def in_ns(namespace: str, *command: str) -> list[str]:
    return ["ip", "netns", "exec", namespace, *command]


def veth_bytes(namespace: str, device: str) -> int:
    """Bytes received on `device` inside `namespace` (the kernel's own counter)."""
    out = subprocess.run(in_ns(namespace, "cat", f"/sys/class/net/{device}/statistics/rx_bytes"),
                         capture_output=True, text=True, check=True)  # fmt: skip
    return int(out.stdout)


def lockstep_pair(out: Path, endpoint: str, sim_prefix: list[str], fw_prefix: list[str], sim_extra=(), fw_extra=(),
                  intruder: list[str] | None = None):  # fmt: skip
    """One lockstep run: controller, optional intruder, simulator; episodes.csv rows and summary.json."""
    with processes() as children:
        children.append(subprocess.Popen(
            [*fw_prefix, PY, "-m", "firmware_sim", "--controller", "kalman", "--endpoint", endpoint, "--mavlink-out",
             "none", *fw_extra], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        ))  # fmt: skip
        if intruder is not None:
            children.append(subprocess.Popen(intruder, cwd=REPO, stdout=subprocess.PIPE, text=True))
        sim = subprocess.run([*sim_prefix, PY, "-m", "sim_bridge", *SIM_ARGS, "--endpoint", endpoint, "--out", str(out),
                              *sim_extra], cwd=REPO, capture_output=True, text=True, timeout=180)  # fmt: skip
        intruder_report = None
        if intruder is not None:
            children[-1].send_signal(signal.SIGTERM)
            intruder_report = children[-1].communicate(timeout=20)[0].split()
    assert sim.returncode == 0, sim.stderr
    with open(out / "episodes.csv") as f:
        rows = list(csv.reader(f))
    return rows, json.loads((out / "summary.json").read_text()), intruder_report


@pytest.fixture(scope="module")
def loopback_reference(tmp_path_factory):
    """The same scenario with both processes on 127.0.0.1, for comparison."""
    out = tmp_path_factory.mktemp("loopback")
    rows, _, _ = lockstep_pair(out, f"tcp/127.0.0.1:{free_port()}", [], [])
    return rows


INTRUDER = textwrap.dedent("""
    import signal, sys, threading
    from pathlib import Path
    from kurl_msgs.security import TlsIdentity
    from tests.test_security import Peer
    endpoint, ca, cert, key, steps = sys.argv[1:6]
    peer = Peer(endpoint, TlsIdentity(Path(ca), Path(cert), Path(key)))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    peer.flood(int(steps))
    stop.wait(300)
    print(peer.sent, len(peer.seen.drain()), flush=True)
    peer.close()
""")


def test_lockstep_across_the_veth_pair_is_the_loopback_run(veth, loopback_reference, tmp_path):
    ns, dev = veth
    before = veth_bytes(ns["sim"], dev["sim"])
    rows, summary, _ = lockstep_pair(tmp_path / "veth", f"tcp/{SIM_ADDR}:{free_port()}", in_ns(ns["sim"]),
                                     in_ns(ns["fw"]))  # fmt: skip
    received = veth_bytes(ns["sim"], dev["sim"]) - before
    assert rows == loopback_reference  # bit-identical: the network changes the timing, never the result
    assert summary["commands_missed"] == 0 and summary["steps"] == 2 * STEPS
    assert received > 2 * STEPS * 36  # every gimbal command (36 bytes) crossed the wire, plus Zenoh's framing


def test_mutual_tls_and_access_control_across_the_veth_pair(veth, loopback_reference, tmp_path):
    ns, _ = veth
    pki = make_pki(tmp_path / "pki", hosts=(SIM_ADDR,))
    endpoint = f"tls/{SIM_ADDR}:{free_port()}"
    intruder = pki["intruder"]
    rows, summary, report = lockstep_pair(
        tmp_path / "tls", endpoint, in_ns(ns["sim"]), in_ns(ns["fw"]),
        sim_extra=[*tls_flags(pki["simulator"]), "--acl-controller-cn", CONTROLLER_CN],
        fw_extra=tls_flags(pki["controller"]),
        intruder=in_ns(ns["fw"], PY, "-c", INTRUDER, endpoint, str(intruder.ca_certificate), str(intruder.certificate),
                       str(intruder.private_key), str(STEPS)),
    )  # fmt: skip
    assert summary["transport"] == "tls (mutual) + access control"
    sent, seen = map(int, report)
    assert sent > 0 and seen > 0  # the intruder, on the controller's host, flooded commands and watched the states
    assert summary["commands_stale"] == 0 and summary["commands_rejected"] == 0  # none reached the simulator
    pitch = rows[0].index("cmd_pitch_deg")
    assert all(float(r[pitch]) != INTRUDER_SETPOINT["pitch_deg"] for r in rows[1:])
    assert rows == loopback_reference

"""`python -m sim_bridge.router`: one Zenoh router for a fleet (Zenoh's own router mode, not a mesh of peers).

Every simulator and controller of the fleet connects to it as a client (`--zenoh-mode client --endpoint` its
address); it routes each vehicle's keys, `kurl/<uav_id>/...`, and their liveliness tokens between them. It prints
ROUTER_READY_LINE once it listens, and runs until SIGTERM or Ctrl-C.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from kurl_msgs import cli
from kurl_msgs.bus import zenoh_config
from kurl_msgs.parent_watch import end_with_parent

ROUTER_READY_LINE = "router: listening on"


def serve(endpoint: str, stop: threading.Event) -> None:
    """Run a router-mode session that listens on `endpoint` until `stop` is set; raises zenoh.ZError when it cannot
    listen there."""
    import zenoh

    with zenoh.open(zenoh_config(endpoint, listen=True, mode="router")):
        print(f"{ROUTER_READY_LINE} {endpoint}", flush=True)
        while not stop.wait(0.5):  # a short wait keeps the signal handler's flag seen promptly
            pass


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_bridge.router", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--listen", type=cli.endpoint, default="tcp/127.0.0.1:7447", help="endpoint, e.g. tcp/127.0.0.1:7447"
    )
    args = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    end_with_parent()  # a fleet's router ends with its `just hil`, even a killed one
    import zenoh

    try:
        serve(args.listen, stop)
    except zenoh.ZError as exc:
        print(f"router: cannot listen on {args.listen}: {exc}", file=sys.stderr)
        return 2
    print("router: stopped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

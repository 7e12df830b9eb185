"""The far end of the bus round-trip benchmark: a process that answers every payload on `<prefix>/ping` with the same
payload on `<prefix>/pong`, the way the onboard process answers a camera state with a command (minus the decision).

    python -m benchmarks.bus_echo ENDPOINT PREFIX

It connects to ENDPOINT, prints "ready" once its subscriber is declared, and runs until stdin closes.
"""

from __future__ import annotations

import sys

from kurl_msgs.bus import zenoh_config


def main() -> int:
    import zenoh

    endpoint, prefix = sys.argv[1], sys.argv[2]
    with zenoh.open(zenoh_config(endpoint, listen=False)) as session:
        pong = session.declare_publisher(f"{prefix}/pong")
        session.declare_subscriber(f"{prefix}/ping", lambda sample: pong.put(sample.payload.to_bytes()))
        print("ready", flush=True)
        sys.stdin.read()  # the benchmark closes it when done
    return 0


if __name__ == "__main__":
    sys.exit(main())

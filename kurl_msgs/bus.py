"""Zenoh session configuration shared by the processes (explicit endpoints, no multicast scouting).

zenoh is imported inside the function: this package stays importable with numpy alone (the training
side and the ground station use it without a bus).
"""

from __future__ import annotations

import json
from typing import Any


def zenoh_config(endpoint: str, *, listen: bool, mode: str = "peer", extra: dict[str, Any] | None = None) -> Any:
    """A zenoh.Config that listens on (simulator side) or connects to (controller side) `endpoint`."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("listen/endpoints" if listen else "connect/endpoints", json.dumps([endpoint]))
    if not listen:
        # retry quickly: the listener may come up a moment after us
        cfg.insert_json5("connect/timeout_ms", "-1")
        cfg.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}')
    for key, value in (extra or {}).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg

"""Zenoh key expressions. Each process publishes only under its own prefix: `sim/` is the simulator's,
`fw/` the onboard controller's."""

from __future__ import annotations

import re

ROOT = "kurl"
_UAV_ID = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


def _check(uav_id: str) -> str:
    if not _UAV_ID.match(uav_id):
        raise ValueError(f"uav id {uav_id!r} must be 1-32 characters of [A-Za-z0-9_-]")
    return uav_id


def _key(uav_id: str, owner: str, topic: str) -> str:
    return f"{ROOT}/{_check(uav_id)}/{owner}/{topic}"


def camera_state(uav_id: str) -> str:
    return _key(uav_id, "sim", "camera_state")


def uav_state(uav_id: str) -> str:
    return _key(uav_id, "sim", "uav_state")


def simulator_alive(uav_id: str) -> str:
    """Liveliness token the simulator holds while it runs."""
    return _key(uav_id, "sim", "alive")


def gimbal_cmd(uav_id: str) -> str:
    return _key(uav_id, "fw", "gimbal_cmd")


def controller_status(uav_id: str) -> str:
    return _key(uav_id, "fw", "status")


def controller_alive(uav_id: str) -> str:
    """Liveliness token the controller holds while it runs; the simulator waits for it."""
    return _key(uav_id, "fw", "alive")

"""A fleet of vehicles in one SIL run: who each vehicle is (uav id, MAVLink system id, seed, run folder) and what the
fleet did together.

Vehicle k (1..N) is `uav<k>` on the bus, MAVLink system `first_system_id + k − 1`, flies the seeds
`seed + (k − 1)·FLEET_SEED_STRIDE + i` for its episodes i (so vehicle 1 flies what a single-vehicle run of the same
seed flies) and writes its run into `<run>/uav<k>/`. Each vehicle is its own simulator and controller pair in lockstep
on its own keys: the same seed gives the same episodes whatever the other vehicles do.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kurl_msgs.config import MAX_VEHICLE_SYSTEM_ID

FLEET_SEED_STRIDE = 1000  # vehicle k's seeds start this far from vehicle k − 1's: their episodes never share a seed


@dataclass(frozen=True)
class Vehicle:
    """One simulator and controller pair of the run."""

    uav_id: str | None  # None: the configuration's (a single vehicle)
    system_id: int | None  # MAVLink system id; None: the configuration's
    seed: int  # of its first episode
    out: Path  # its run folder

    @property
    def label(self) -> str:
        return self.uav_id or "uav"


def fleet(vehicles: int, seed: int, first_system_id: int, episodes: int, out: Path) -> list[Vehicle]:
    """The vehicles of a fleet run; ValueError when their system ids or seeds would not be distinct."""
    if vehicles < 1:
        raise ValueError(f"--vehicles must be >= 1, got {vehicles}")
    last = first_system_id + vehicles - 1
    if last > MAX_VEHICLE_SYSTEM_ID:
        raise ValueError(f"{vehicles} vehicles from MAVLink system {first_system_id} need ids up to {last}, "
                         f"past {MAX_VEHICLE_SYSTEM_ID} (255 is the ground station)")  # fmt: skip
    if vehicles > 1 and episodes > FLEET_SEED_STRIDE:
        raise ValueError(f"--episodes {episodes}: a fleet's vehicles fly seeds {FLEET_SEED_STRIDE} apart, so at most "
                         f"{FLEET_SEED_STRIDE} episodes each")  # fmt: skip
    return [Vehicle(f"uav{k}", first_system_id + k - 1, seed + (k - 1) * FLEET_SEED_STRIDE, out / f"uav{k}")
            for k in range(1, vehicles + 1)]  # fmt: skip


def fleet_summary(vehicles: list[Vehicle], summaries: list[dict[str, Any]], router: str) -> dict[str, Any]:
    """fleet.json: each vehicle's identity and key figures, and the steps the fleet simulated per wall-clock second
    from the first vehicle's step 0 to the last vehicle's last step."""
    steps = sum(s["steps"] for s in summaries)
    start = min(s["loop_start_unix_s"] for s in summaries)
    end = max(s["loop_end_unix_s"] for s in summaries)
    keep = ("steps", "episodes", "cle_px_median", "lost_frames_percent", "ro_percent", "recognition_p_mean",
            "zoom_mean", "fallback_steps", "watchdog_trips", "controller_faults", "loop_wall_seconds")  # fmt: skip
    return {
        "vehicles": len(vehicles),
        "router": router,
        "seed_stride": FLEET_SEED_STRIDE,
        "steps": steps,
        "wall_seconds": round(end - start, 3),
        "aggregate_steps_per_s": round(steps / (end - start), 1) if end > start else None,
        "per_vehicle": [
            {"uav_id": v.uav_id, "mavlink_system_id": v.system_id, "seed": v.seed, "folder": str(v.out),
             **{key: s.get(key) for key in keep}}
            for v, s in zip(vehicles, summaries)
        ],
    }  # fmt: skip

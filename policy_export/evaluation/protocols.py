"""What `just eval` runs: the experiments (protocols), the methods and backends, and the plan of episode counts."""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from dataclasses import dataclass

from kurl_msgs.config import DISTURBANCES, MOTIONS, PAPER_SIGNAL_LOSS

METHODS = ("kurl", "kurl_nosrm", "pid", "kalman")
POLICY_METHODS = ("kurl", "kurl_nosrm")
BACKENDS = ("world_model", "full_sim")


@dataclass(frozen=True)
class Protocol:
    """One experiment: what the vehicle does, what disturbs it, and the signal loss."""

    name: str  # "stability/<motion>/<disturbance>" or "loss/<variant>"
    family: str  # "stability" | "robustness"
    motion: str
    disturbance: str
    loss_start: int = -1
    loss_steps: int = 0
    extension: bool = False  # not in the paper: our harder variant
    description: str = ""

    @property
    def slug(self) -> str:
        return self.name.replace("/", "-")

    @property
    def seed(self) -> int:
        """The same for every method and every run (pairing), different between protocols."""
        return zlib.crc32(self.name.encode()) % 1_000_000


def stability_protocols() -> list[Protocol]:
    return [
        Protocol(f"stability/{m}/{d}", "stability", m, d, description=f"{m}, disturbance {d}")
        for m in MOTIONS
        for d in DISTURBANCES
    ]


_LOSS_AT, _LOSS_STEPS = PAPER_SIGNAL_LOSS.start_step, PAPER_SIGNAL_LOSS.steps
ROBUSTNESS = (
    Protocol("loss/paper", "robustness", "random", "none", _LOSS_AT, _LOSS_STEPS,
             description=f"the paper's protocol: random motion, loss at step {_LOSS_AT} for {_LOSS_STEPS} steps"),
    Protocol("loss/long60", "robustness", "random", "none", _LOSS_AT, 60, extension=True,
             description="extension: a 60-step (6 s) loss; the line of sight turns ~10° meanwhile"),
    Protocol("loss/vehicle", "robustness", "random", "vehicle", _LOSS_AT, _LOSS_STEPS, extension=True,
             description=f"extension: the {_LOSS_STEPS}-step loss while the vehicle turns and changes speed (0-20 m/s)"),
    Protocol("loss/vehicle-long60", "robustness", "random", "vehicle", _LOSS_AT, 60, extension=True,
             description="extension: a 60-step loss while the vehicle manoeuvres"),
)  # fmt: skip


def all_protocols() -> list[Protocol]:
    return [*stability_protocols(), *ROBUSTNESS]


@dataclass(frozen=True)
class Plan:
    """What to run: protocols, methods, backends and the episode counts per (backend, family)."""

    protocols: tuple[Protocol, ...]
    methods: tuple[str, ...]
    backends: tuple[str, ...]
    episodes: dict[tuple[str, str], int]  # (backend, family) → episodes; extensions: ("full_sim", "extension")
    train_budget_s: float
    quick: bool

    def episodes_for(self, backend: str, protocol: Protocol) -> int:
        if protocol.extension and (backend, "extension") in self.episodes:
            return self.episodes[(backend, "extension")]
        return self.episodes[(backend, protocol.family)]


QUICK_PROTOCOLS = ("stability/random/none", "stability/s_curve/both", "loss/paper", "loss/long60")
QUICK_EPISODES = {
    ("world_model", "stability"): 10,
    ("world_model", "robustness"): 20,
    ("full_sim", "stability"): 3,
    ("full_sim", "robustness"): 5,
}
# the paper's counts (30 per stability scenario, 50 for its loss protocol) in both backends, and 30 for each of our
# harder loss variants; in the full simulator (~2.2 s per episode per pair of processes, three pairs at a time:
# ~0.75 s per episode) ~2000 episodes, ~30 min on two cores
FULL_EPISODES = {
    ("world_model", "stability"): 30,
    ("world_model", "robustness"): 50,
    ("full_sim", "stability"): 30,
    ("full_sim", "robustness"): 50,
    ("full_sim", "extension"): 30,
}


def make_plan(
    quick: bool = False,
    episodes: int | None = None,
    methods: Iterable[str] = METHODS,
    backends: Iterable[str] = BACKENDS,
    protocol_prefixes: Iterable[str] | None = None,
    train_budget_s: float | None = None,
) -> Plan:
    """The default plan (the paper's 30/50 episodes in the world model, what fits in well under an hour in the full
    simulator) or the quick one; `episodes` overrides every count."""
    protocols = all_protocols()
    if quick:
        protocols = [p for p in protocols if p.name in QUICK_PROTOCOLS]
    if protocol_prefixes:
        prefixes = tuple(protocol_prefixes)
        protocols = [p for p in all_protocols() if p.name.startswith(prefixes)]
        if not protocols:
            raise ValueError(f"no protocol starts with any of {prefixes}")
    counts = dict(QUICK_EPISODES if quick else FULL_EPISODES)
    if episodes is not None:
        counts = {key: episodes for key in counts}
    methods = tuple(methods)
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; expected some of {METHODS}")
    backends = tuple(backends)
    for b in backends:
        if b not in BACKENDS:
            raise ValueError(f"unknown backend {b!r}; expected some of {BACKENDS}")
    budget = train_budget_s if train_budget_s is not None else (20.0 if quick else 120.0)
    return Plan(tuple(protocols), methods, backends, counts, budget, quick)

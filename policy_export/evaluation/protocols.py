"""What `just eval` runs: the experiments (protocols), the methods and backends, and the plan of episode counts."""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from dataclasses import dataclass

from kurl_msgs.config import DISTURBANCES, MOTIONS, PAPER_SIGNAL_LOSS

METHODS = ("kurl", "kurl_nosrm", "kurl_plus", "pid", "kalman")
POLICY_METHODS = ("kurl", "kurl_nosrm", "kurl_plus")
BACKENDS = ("world_model", "full_sim")
# The truth-fed bound (sim_bridge.bound): run like a method, stored and reported apart from them, never compared
LIMIT = "limit"
SEEDED_METHODS = ("kurl", "kurl_plus")  # trained once per training seed by `just train --seeds K`
SEED_MARK = "@seed"  # "kurl_plus@seed3": the policy of training seed 3
ABLATION_PREFIX = "ablation:"  # "ablation:kurl_plus-no_srm": models/ablations/kurl_plus-no_srm.onnx
# what the seeds and the ablations fly in the full simulator (every protocol in the world model)
VARIANT_FULL_SIM_PROTOCOLS = ("loss/paper", "stability/random/none")


def seed_method(method: str, seed: int) -> str:
    return f"{method}{SEED_MARK}{seed}"


def ablation_method(name: str) -> str:
    return f"{ABLATION_PREFIX}{name}"


def is_variant(method: str) -> bool:
    """A training seed's or an ablation's policy: evaluated as a method, reported in its own tables."""
    return SEED_MARK in method or method.startswith(ABLATION_PREFIX)


def flies_policy(method: str) -> bool:
    """Whether `method` is an ONNX policy (a method of POLICY_METHODS, a seed's or an ablation's)."""
    return method in POLICY_METHODS or is_variant(method)


def seed_of(method: str) -> tuple[str, int] | None:
    """(method, training seed) of a seed's method name, else None."""
    base, mark, seed = method.partition(SEED_MARK)
    return (base, int(seed)) if mark and seed.isdigit() else None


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
    distractors: int = 0  # other vehicles like the target (the camera's tracker can lock onto one); full simulator only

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


DISTRACTORS = 3
WITH_DISTRACTORS = (
    Protocol(f"stability/random/none+{DISTRACTORS}vehicles", "stability", "random", "none", extension=True,
             distractors=DISTRACTORS,
             description=f"extension: random motion, no disturbance, {DISTRACTORS} other vehicles like the target"),
    Protocol(f"loss/paper+{DISTRACTORS}vehicles", "robustness", "random", "none", _LOSS_AT, _LOSS_STEPS,
             extension=True, distractors=DISTRACTORS,
             description=f"extension: the paper's protocol with {DISTRACTORS} other vehicles like the target"),
)  # fmt: skip


def all_protocols() -> list[Protocol]:
    return [*stability_protocols(), *ROBUSTNESS, *WITH_DISTRACTORS]


def matches(name: str, prefix: str) -> bool:
    """Whether protocol `name` is selected by `prefix`, whole name components at a time: "loss/" and "loss" select
    every loss protocol, "loss/paper" selects loss/paper alone (not loss/paper+3vehicles), "stability/random" every
    random-motion scenario."""
    return name == prefix or name.startswith(prefix if prefix.endswith("/") else prefix + "/")


@dataclass(frozen=True)
class Plan:
    """What to run: protocols, methods, backends and the episode counts per (backend, family)."""

    protocols: tuple[Protocol, ...]
    methods: tuple[str, ...]
    backends: tuple[str, ...]
    # (backend, family) → episodes; our extensions: (backend, "extension"); one protocol: (backend, its name)
    episodes: dict[tuple[str, str], int]
    train_budget_s: float
    quick: bool
    limit: bool = True  # the truth-fed bound of every protocol and backend
    seeds: bool = True  # every training seed's policy of the planned methods, where models/seeds/ has them
    ablations: bool = True  # every ablation of kurl_plus (when it is planned), where models/ablations/ has them

    def episodes_for(self, backend: str, protocol: Protocol) -> int:
        """A count for the protocol itself, else for our extensions, else for its family."""
        for key in ((backend, protocol.name), (backend, "extension") if protocol.extension else None):
            if key in self.episodes:
                return self.episodes[key]
        return self.episodes[(backend, protocol.family)]


QUICK_PROTOCOLS = ("stability/random/none", "stability/s_curve/both", "loss/paper", "loss/long60")
QUICK_EPISODES = {
    ("world_model", "stability"): 10,
    ("world_model", "robustness"): 20,
    ("full_sim", "stability"): 3,
    ("full_sim", "robustness"): 5,
}
# the paper's counts (30 per stability scenario, 50 for its loss protocol) in both backends, and 30 for each of our
# harder loss variants: 2000 episodes of the five methods in the full simulator. The last full run on two cores (before
# the camera's tracker) took 3.4 s per episode per hil run, three at a time: 1.14 s per episode, 38 of its 44 minutes.
# The distractor protocols add 5 × (30 + 50) episodes (the paper's loss protocol with them keeps its 50 runs, each
# ~1.3 times an episode without them), the limit 580 (each ~0.78 of a hil episode), and each training seed's or
# ablation's policy found 80 (loss/paper and stability/random/none; a seed's copy of a committed policy none).
FULL_EPISODES = {
    ("world_model", "stability"): 30,
    ("world_model", "robustness"): 50,
    ("full_sim", "stability"): 30,
    ("full_sim", "robustness"): 50,
    ("full_sim", "extension"): 30,
    ("full_sim", f"loss/paper+{DISTRACTORS}vehicles"): 50,
}


def make_plan(
    quick: bool = False,
    episodes: int | None = None,
    methods: Iterable[str] = METHODS,
    backends: Iterable[str] = BACKENDS,
    protocol_prefixes: Iterable[str] | None = None,
    train_budget_s: float | None = None,
    limit: bool = True,
    seeds: bool = True,
    ablations: bool = True,
) -> Plan:
    """The default plan (the paper's 30/50 episodes in both backends) or the quick one (without the distractor
    protocols); `episodes` overrides every count; `protocol_prefixes` selects protocols (`matches`)."""
    protocols = all_protocols()
    if quick:
        protocols = [p for p in protocols if p.name in QUICK_PROTOCOLS]
    if protocol_prefixes:
        prefixes = tuple(protocol_prefixes)
        protocols = [p for p in all_protocols() if any(matches(p.name, x) for x in prefixes)]
        if not protocols:
            raise ValueError(f"no protocol is selected by any of {prefixes}")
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
    return Plan(tuple(protocols), methods, backends, counts, budget, quick, limit, seeds, ablations)

"""`just eval`: the paper's experiments in the world model and in the full simulator, results.json and the report.

    python -m policy_export.evaluation [--quick] [--episodes N] [--methods kurl,pid,...]
                                       [--backends world_model,full_sim] [--protocols PREFIX,...] [--model NAME=PATH]
                                       [--workers 2] [--hil-workers 3] [--train-budget S] [--cache DIR] [--out DIR]
                                       [--no-report]

What the protocols, backends and the cache are: policy_export.evaluation's docstring.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from kurl_msgs.paths import REPORTS_DIR, RUNS_DIR
from policy_export.evaluation.model_files import ModelFiles
from policy_export.evaluation.protocols import BACKENDS, METHODS, POLICY_METHODS, make_plan
from policy_export.evaluation.runner import run_evaluation


def _model_override(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or name not in POLICY_METHODS:
        raise argparse.ArgumentTypeError(f"expected kurl=PATH or kurl_nosrm=PATH, got {text!r}")
    if not Path(path).is_file():
        raise argparse.ArgumentTypeError(f"no such file: {path}")
    return name, Path(path).resolve()


def _csv(choices: tuple[str, ...] | None = None) -> Callable[[str], tuple[str, ...]]:
    def parse(text: str) -> tuple[str, ...]:
        items = tuple(x.strip() for x in text.split(",") if x.strip())
        bad = [x for x in items if choices is not None and x not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of {choices}, got {text!r}")
        return items

    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="just eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a small version: 4 protocols, few episodes, 20 s training")
    p.add_argument("--episodes", type=int, default=None, help="episodes per run, overriding every count of the plan")
    p.add_argument("--methods", type=_csv(METHODS), default=METHODS)
    p.add_argument("--backends", type=_csv(BACKENDS), default=BACKENDS)
    p.add_argument("--protocols", type=_csv(), default=None, help="protocol name prefixes, e.g. loss/,stability/random")
    p.add_argument(
        "--model",
        type=_model_override,
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="policy file for kurl or kurl_nosrm (default models/kurl_policy.onnx, models/kurl_nosrm.onnx)",
    )
    p.add_argument("--srm", type=Path, default=None, help="the world model's SRM (default models/srm.npz)")
    p.add_argument(
        "--correction",
        type=Path,
        default=None,
        help="the world model's correction model (default models/correction.npz)",
    )
    p.add_argument("--workers", type=int, default=2, help="world-model runs at a time (processes)")
    p.add_argument(
        "--hil-workers",
        type=int,
        default=3,
        help="full-simulator runs at a time (each a simulator and a firmware process; in lockstep each "
        "waits for the other half the time, so on two cores three pairs ran ~15 %% faster than two)",
    )
    p.add_argument(
        "--train-budget",
        type=float,
        default=None,
        help="seconds of PPO per environment for the training-speed figure (0 skips it)",
    )
    p.add_argument("--config", default=None, help="configuration file (default config/kurl.toml)")
    p.add_argument("--cache", type=Path, default=None, help="finished runs (default runs/eval-cache[-quick])")
    p.add_argument("--out", type=Path, default=None, help="report folder (default reports/, --quick: runs/eval-quick)")
    p.add_argument("--no-report", action="store_true", help="write results.json only")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        print("eval: --episodes must be >= 1", file=sys.stderr)
        return 2
    plan = make_plan(args.quick, args.episodes, args.methods, args.backends, args.protocols, args.train_budget)
    run_evaluation(
        plan,
        ModelFiles.discover(dict(args.model), args.srm, args.correction),
        cache=args.cache or RUNS_DIR / ("eval-cache-quick" if args.quick else "eval-cache"),
        out=args.out or (RUNS_DIR / "eval-quick" if args.quick else REPORTS_DIR),
        config_path=args.config,
        workers=args.workers,
        hil_workers=args.hil_workers,
        report=not args.no_report,
        command="python -m policy_export.evaluation " + " ".join(argv if argv is not None else sys.argv[1:]),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

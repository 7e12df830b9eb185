"""`just eval`: the paper's experiments in the world model and in the full simulator, results.json and the report.

    python -m policy_export.evaluation [--quick] [--episodes N] [--methods kurl,pid,...]
                                       [--backends world_model,full_sim] [--protocols PREFIX,...] [--model NAME=PATH]
                                       [--models-dir DIR] [--no-limit] [--no-seeds] [--no-ablations]
                                       [--workers CPUS] [--hil-per-cpu 1.5] [--ray | --ray-address HOST:PORT]
                                       [--episodes-per-task N] [--train-budget S] [--cache DIR] [--out DIR]
                                       [--no-report]

What the protocols, backends and the cache are: policy_export.evaluation's docstring.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from kurl_msgs.config import ConfigError, load_config
from kurl_msgs.paths import MODELS_DIR, REPORTS_DIR, RUNS_DIR
from policy_export.evaluation.model_files import ModelFiles
from policy_export.evaluation.protocols import BACKENDS, METHODS, POLICY_METHODS, make_plan
from policy_export.evaluation.runner import run_evaluation
from policy_export.sweep import SweepError, add_pool_arguments, pool_argument_error, pool_from_arguments


def _model_override(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or name not in POLICY_METHODS:
        raise argparse.ArgumentTypeError(
            f"expected NAME=PATH with NAME one of {', '.join(POLICY_METHODS)}, got {text!r}"
        )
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
    p.add_argument(
        "--protocols",
        type=_csv(),
        default=None,
        help="protocols by name or leading name components, e.g. loss/,stability/random,loss/paper+3vehicles",
    )
    p.add_argument(
        "--models-dir",
        type=Path,
        default=MODELS_DIR,
        help="where the trained files are: the policies, seeds/seed<k>/, ablations/, srm.npz, correction.npz, "
        "detection.npz (default models/)",
    )
    p.add_argument("--no-limit", action="store_true", help="leave out the truth-fed bound's runs")
    p.add_argument("--no-seeds", action="store_true", help="leave out the training seeds' policies (seeds/seed<k>/)")
    p.add_argument("--no-ablations", action="store_true", help="leave out kurl_plus's ablations (ablations/*.onnx)")
    p.add_argument(
        "--model",
        type=_model_override,
        action="append",
        default=[],
        metavar="NAME=PATH",
        help=f"policy file for one of {', '.join(POLICY_METHODS)} (default: its file in models/)",
    )
    p.add_argument("--srm", type=Path, default=None, help="the world model's SRM (default srm.npz of --models-dir)")
    p.add_argument(
        "--correction",
        type=Path,
        default=None,
        help="the world model's correction model (default models/correction.npz)",
    )
    p.add_argument(
        "--detection",
        type=Path,
        default=None,
        help="the world model's detection model of the camera's tracker (default models/detection.npz)",
    )
    add_pool_arguments(
        p,
        "CPUs the local process pool (or a local Ray instance) fills (default: this machine's cores); "
        "a world-model run takes one",
    )
    p.add_argument(
        "--hil-per-cpu",
        type=float,
        default=1.5,
        help="full-simulator runs per CPU (each a simulator and a firmware process; in lockstep each waits for the "
        "other part of the time, so on two cores three runs were faster than two)",
    )
    p.add_argument(
        "--episodes-per-task",
        type=int,
        default=None,
        help="split each full-simulator run into tasks of at most this many episodes (default: one task per run; "
        "on a cluster, smaller tasks spread wider, each paying its start-up); the records are the same",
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


def argument_error(args: argparse.Namespace) -> str | None:
    """What is wrong with the arguments that argparse does not check, if anything."""
    for name in ("episodes", "episodes_per_task"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            return f"--{name.replace('_', '-')} must be >= 1"
    if not args.hil_per_cpu > 0:
        return "--hil-per-cpu must be > 0"
    return pool_argument_error(args)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    error = argument_error(args)
    if error:
        print(f"eval: {error}", file=sys.stderr)
        return 2
    if not args.models_dir.is_dir():
        print(f"eval: --models-dir {args.models_dir} is not a folder", file=sys.stderr)
        return 2
    plan = make_plan(
        args.quick,
        args.episodes,
        args.methods,
        args.backends,
        args.protocols,
        args.train_budget,
        limit=not args.no_limit,
        seeds=not args.no_seeds,
        ablations=not args.no_ablations,
    )
    models = ModelFiles.discover(dict(args.model), args.srm, args.correction, args.detection, args.models_dir)
    try:
        problems = models.problems(load_config(args.config))
    except ConfigError as exc:
        problems = [str(exc)]
    if problems:
        print("\n".join(f"eval: {problem}" for problem in problems), file=sys.stderr)
        return 2
    pool = pool_from_arguments(args)
    try:
        run_evaluation(
            plan,
            models,
            cache=args.cache or RUNS_DIR / ("eval-cache-quick" if args.quick else "eval-cache"),
            out=args.out or (RUNS_DIR / "eval-quick" if args.quick else REPORTS_DIR),
            config_path=args.config,
            pool=pool,
            hil_per_cpu=args.hil_per_cpu,
            episodes_per_task=args.episodes_per_task,
            report=not args.no_report,
            command="python -m policy_export.evaluation " + " ".join(argv if argv is not None else sys.argv[1:]),
        )
    except SweepError as exc:
        print(f"eval: {exc}\neval: the finished runs are cached; a rerun runs the rest", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`just fingerprint`: hashes of what the code does, to show that a change meant to keep behaviour (a refactor, a
speed-up) keeps it, here and at another revision side by side.

    python -m benchmarks.fingerprint [--parts lockstep,replay,world_model,weights] [--quick] [--against REV]
                                     [--out FILE.json]

Each part is a sha256 (its first 16 hex digits) over everything its runs put out, item by item:

* lockstep: seven lockstep runs over Zenoh (`python -m sim_bridge.hil`: every controller, the disturbances and
  motions, a 60-step loss, wind) and a run of the truth-fed bound (`python -m sim_bridge --bound`), the bytes of each
  run's episodes.csv;
* replay: 1,600 recorded full-simulator states through each controller, with and without a 20-step gap in the UAV
  states: every command's bytes, the clamped setpoint, the Kalman filters' state and covariance after each step and
  the policies' logits;
* world_model: the world model in the paper's layout and in kurl_plus's residual layout, training scenario, SRM,
  correction and detection models: observations, rewards, terminations, gimbal, UAV and target positions each step;
* weights: `python -m policy_export.train --preset tiny`: every checkpoint's tensors and the world-model files.

`--quick` flies shorter runs of each (and leaves the weights out unless --parts names them). `--against REV` computes
the same at REV, checked out in a temporary git worktree and run with this checkout's .venv and this file's hashing,
prints both and exits 1 when any item differs. The hashes are a same-machine proof: numpy's and OpenCV's kernels
depend on the CPU (README, "Time"), so compare them on one machine only.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

PARTS = ("lockstep", "replay", "world_model", "weights")
QUICK_PARTS = ("lockstep", "replay", "world_model")
# (label, module, flags): lockstep runs of the controllers, disturbances, motions, a long loss and wind, and the
# truth-fed bound (the simulator alone: the limit of the evaluation's tables)
_HIL = "sim_bridge.hil"
LOCKSTEP_RUNS = (
    ("k1", _HIL, ("--controller", "kalman", "--seed", "1")),
    ("kp2", _HIL, ("--controller", "kurl_plus", "--seed", "2", "--disturbance", "both")),
    ("p3", _HIL, ("--controller", "pid", "--seed", "3", "--motion", "s_curve")),
    ("ku4", _HIL, ("--controller", "kurl", "--seed", "4", "--disturbance", "vehicle")),
    ("b5", _HIL, ("--controller", "kurl_nosrm", "--seed", "5", "--loss-start", "100", "--loss-steps", "60")),
    ("k6", _HIL, ("--controller", "kalman", "--seed", "6", "--disturbance", "both", "--motion", "random")),
    (
        "kp7",
        _HIL,
        ("--controller", "kurl_plus", "--seed", "7", "--loss-start", "100", "--loss-steps", "60", "--wind", "15"),
    ),
    (
        "bound8",
        "sim_bridge",
        ("--bound", "--seed", "8", "--disturbance", "both", "--loss-start", "100", "--loss-steps", "20"),
    ),
)
REPLAY_CONTROLLERS = ("pid", "kalman", "kurl", "kurl_nosrm", "kurl_plus")
WORLD_MODEL_LAYOUTS = ("kurl-paper-v1", "kurl_plus-kalman-residual-v1")
# the worker runs this file with the tree under test first on sys.path (`-c` puts the working directory there)
_WORKER = "import runpy, sys; sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"


def _digest(h: hashlib._Hash) -> str:
    return h.hexdigest()[:16]


def lockstep_fingerprint(quick: bool) -> dict[str, str]:
    """episodes.csv of each of LOCKSTEP_RUNS, flown from the working directory's tree (`python -m` imports it first)."""
    episodes, steps = (1, 120) if quick else (3, None)
    out = {}
    with tempfile.TemporaryDirectory(prefix="kurl-fingerprint-") as tmp:
        for label, module, flags in LOCKSTEP_RUNS:
            run_dir = Path(tmp) / label
            cmd = [sys.executable, "-m", module, *flags, "--episodes", str(episodes), "--out", str(run_dir)]
            cmd += ["--quiet", "--no-tlog", "--gcs", "none"] if module == _HIL else ["--mavlink-out", "none"]
            if steps is not None:
                cmd += ["--steps", str(steps)]
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            if done.returncode != 0:
                raise RuntimeError(f"lockstep run {label} failed: {done.stderr.strip()[-2000:]}")
            out[label] = _digest(hashlib.sha256((run_dir / "episodes.csv").read_bytes()))
    return out


def replay_fingerprint(quick: bool) -> dict[str, str]:
    """Recorded full-simulator states through each controller, with and without a gap in the UAV states."""
    import numpy as np

    from benchmarks.runtime import recorded_payloads
    from firmware_sim.controllers import make_controller
    from firmware_sim.onboard import OnboardController
    from firmware_sim.settings import resolve_controller
    from kurl_msgs.config import load_config

    cfg = load_config()
    steps = 120 if quick else 400
    payloads, _ = recorded_payloads(steps, seeds=(3, 5, 11, 17))
    gap = range(60, 80) if quick else range(150, 170)
    out = {}
    for name in REPLAY_CONTROLLERS:
        for with_gap in (False, True):
            kind, model = resolve_controller(name, None)  # kurl, kurl_nosrm, kurl_plus: the onnx controller
            controller = make_controller(kind, cfg, model)
            onboard, h, now = OnboardController(cfg, controller), hashlib.sha256(), 0.0
            for i, (camera, uav) in enumerate(payloads):
                now += cfg.time.control_period_s
                if not (with_gap and i % steps in gap):
                    onboard.on_uav_state(uav)
                command = onboard.on_camera_state(camera, now=now)
                h.update(command.encode())
                h.update(repr(onboard.last_setpoint.tolist()).encode())
                onboard.after_command()
                estimator = controller.estimator  # the Kalman filters (a policy's fallback), None for pid
                for track in (estimator.ground, estimator.los) if estimator is not None else ():
                    if track.initialised:
                        h.update(np.asarray(track.state, float).tobytes())
                        h.update(np.asarray(track.cov, float).tobytes())
                logits = getattr(controller, "last_logits", None)
                if logits is not None:
                    h.update(np.asarray(logits).tobytes())
            out[f"{name}{' with a UAV-state gap' if with_gap else ''}"] = _digest(h)
    return out


def world_model_fingerprint(quick: bool) -> dict[str, str]:
    """The world model in the two layouts, as it trains (benchmarks.learning.training_models' learnt parts)."""
    import numpy as np

    from benchmarks.learning import training_models
    from kurl_msgs.config import load_config
    from kurl_msgs.layout import LAYOUTS
    from policy_export.world_model import WorldModel, training_scenario

    n, steps = (64, 60) if quick else (4096, 150)
    cfg = load_config()
    srm, correction, detection, _ = training_models(cfg)
    out = {}
    for name in WORLD_MODEL_LAYOUTS:
        layout = LAYOUTS[name]
        wm = WorldModel(n, cfg, training_scenario(), srm=srm, correction=correction, detection=detection, seed=0,
                        layout=layout)  # fmt: skip
        obs, _ = wm.reset(seed=0)
        h = hashlib.sha256(np.ascontiguousarray(obs).tobytes())
        rng = np.random.default_rng(1)
        for _ in range(steps):
            actions = np.stack([rng.integers(0, len(levels), n) for levels in layout.levels], axis=1)
            obs, reward, terminated, truncated, info = wm.step(actions)
            for a in (obs, reward, terminated, truncated, wm.gimbal, wm.uav_pos, wm.target_pos, info.get("final_obs")):
                if a is not None:
                    h.update(np.ascontiguousarray(a).tobytes())
        out[name] = _digest(h)
    return out


def weights_fingerprint(quick: bool) -> dict[str, str]:
    """Every tensor of `policy_export.train --preset tiny`'s checkpoints, and its world-model files (`quick` changes
    nothing: the tiny preset is the shortest chain)."""
    import numpy as np
    import torch

    def tensors(x: object, h: hashlib._Hash) -> None:
        if isinstance(x, torch.Tensor):
            h.update(x.detach().cpu().numpy().tobytes())
        elif isinstance(x, dict):  # the model's and the optimisers' states (the run's clock times are no tensors)
            for key in sorted(x, key=str):
                tensors(x[key], h)
        elif isinstance(x, (list, tuple)):
            for value in x:
                tensors(value, h)

    out = {}
    with tempfile.TemporaryDirectory(prefix="kurl-fingerprint-") as tmp:
        cmd = [sys.executable, "-m", "policy_export.train", "--preset", "tiny", "--out", tmp, "--quiet"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        if done.returncode != 0:
            raise RuntimeError(f"the tiny training chain failed: {done.stderr.strip()[-2000:]}")
        root = Path(tmp)
        for path in sorted(root.rglob("*.pt")):
            h = hashlib.sha256()
            tensors(torch.load(path, map_location="cpu", weights_only=False), h)
            out[str(path.relative_to(root))] = _digest(h)
        for path in sorted(root.glob("*.npz")):
            h = hashlib.sha256()
            with np.load(path, allow_pickle=False) as arrays:
                for key in sorted(arrays.files):
                    h.update(arrays[key].tobytes())
            out[path.name] = _digest(h)
    return out


_PART_FUNCTIONS = {
    "lockstep": lockstep_fingerprint,
    "replay": replay_fingerprint,
    "world_model": world_model_fingerprint,
    "weights": weights_fingerprint,
}


def fingerprint_tree(tree: Path, parts: tuple[str, ...], quick: bool) -> dict[str, dict[str, str]]:
    """{part: {item: hash}} of the code in `tree` (a checkout), computed in a process that imports that tree's
    packages before the installed ones."""
    with tempfile.TemporaryDirectory(prefix="kurl-fingerprint-") as tmp:
        result = Path(tmp) / "fingerprint.json"
        cmd = [sys.executable, "-c", _WORKER, __file__, "--worker", "--parts", ",".join(parts), "--out", str(result)]
        if quick:
            cmd.append("--quick")
        env = {**os.environ, "PYTHONPATH": str(tree)}
        done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=3600)
        if done.returncode != 0:
            raise RuntimeError(f"fingerprint of {tree} failed:\n{done.stdout[-2000:]}{done.stderr[-4000:]}")
        return json.loads(result.read_text())


def _parts(text: str) -> tuple[str, ...]:
    parts = tuple(p.strip() for p in text.split(",") if p.strip())
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        raise argparse.ArgumentTypeError(f"parts are {', '.join(PARTS)}; got {text!r}")
    return parts


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="just fingerprint", description=__doc__.split("\n\n")[0])
    p.add_argument("--parts", type=_parts, default=None, help=f"comma-separated, of {','.join(PARTS)} (default: all; "
                   f"with --quick: {','.join(QUICK_PARTS)})")  # fmt: skip
    p.add_argument("--quick", action="store_true", help="shorter runs of each part (a minute or two)")
    p.add_argument("--against", metavar="REV", default=None, help="also at this revision, side by side; exit 1 when "
                   "anything differs")  # fmt: skip
    p.add_argument("--out", type=Path, default=None, help="write the hashes here as JSON")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # one tree's parts, in this process
    return p


def _table(here: dict[str, dict[str, str]], there: dict[str, dict[str, str]] | None, revision: str | None) -> str:
    lines = []
    for part, items in here.items():
        lines.append(part)
        for item, digest in items.items():
            if there is None:
                lines.append(f"  {item:<42} {digest}")
            else:
                other = there.get(part, {}).get(item, "-")
                lines.append(f"  {item:<42} {digest}  {other}  {'same' if other == digest else 'DIFFERENT'}")
    if there is not None:
        lines.insert(0, f"{'':44} {'this tree':<17} {revision}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    parts = args.parts or (QUICK_PARTS if args.quick else PARTS)
    if args.worker:  # one tree's hashes, from the packages first on sys.path
        result = {part: _PART_FUNCTIONS[part](args.quick) for part in parts}
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        return 0
    from benchmarks.against import RevisionError, resolve_revision, revision_worktree
    from kurl_msgs.paths import REPO_ROOT
    from kurl_msgs.provenance import machine_description

    there, revision = None, None
    if args.against:
        try:
            revision = resolve_revision(args.against)
            with revision_worktree(revision) as tree:
                there = fingerprint_tree(tree, parts, args.quick)
        except RevisionError as exc:
            print(f"fingerprint: --against: {exc}", file=sys.stderr)
            return 2
    here = fingerprint_tree(REPO_ROOT, parts, args.quick)
    machine = machine_description()
    simd = "; ".join(f"{library} {levels}" for library, levels in machine["simd"].items())
    print(f"{machine['cpu']} ({simd}): the hashes hold on machines that agree on these")
    print(_table(here, there, revision))
    if args.out is not None:
        result = {"machine": machine, "here": here, "against": {revision: there} if there else None}
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 1 if there is not None and there != here else 0


if __name__ == "__main__":
    sys.exit(main())

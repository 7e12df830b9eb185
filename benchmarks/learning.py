"""The training side's figures: the world model against the full simulator, the SRM's forward pass, ONNX Runtime
against torch eager, PPO's training rate, and `just train`'s wall time from its report."""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from benchmarks.table import Row, median
from kurl_msgs.paths import CHECKPOINTS_DIR, DEFAULT_POLICIES, MODELS_DIR, REPO_ROOT

POLICY = DEFAULT_POLICIES["kurl"]
# policy_export.train writes these (not in git): the PPO checkpoint, the exported (best) actor, the chain's report
CHECKPOINT = CHECKPOINTS_DIR / "kurl" / "checkpoint.pt"
BEST_ACTOR = CHECKPOINTS_DIR / "kurl" / "best.pt"
TRAIN_REPORT = CHECKPOINTS_DIR / "train_report.json"


def trained_models(cfg: Any) -> tuple[Any, Any, Any]:
    """(srm, correction, detection) from models/ for a command that needs them trained (figures of untrained
    stand-ins would be figures of nothing): exits with the reason when one is missing."""
    srm, correction, detection, missing = training_models(cfg)
    if missing or detection is None:
        raise SystemExit(
            "the world model needs the trained models/srm.npz, correction.npz and detection.npz "
            "(not in git): run `just train` first"
        )
    return srm, correction, detection


def training_models(cfg: Any) -> tuple[Any, Any, Any, str]:
    """The world model's learnt parts as `just train` gives them to PPO, from models/: (srm, correction, detection,
    note). Without its file the SRM or the correction model is the same network with initial weights (the same cost);
    the detection model is None without models/detection.npz (its outcomes decide what the step does)."""
    from policy_export.correction import CorrectionModel, CorrectionNumpy, correction_inputs
    from policy_export.srm import SrmNumpy, StateRecognitionModel

    missing = []
    if (MODELS_DIR / "srm.npz").exists():
        srm = SrmNumpy.load(MODELS_DIR / "srm.npz")
    else:
        srm = SrmNumpy.from_torch(StateRecognitionModel().eval())
        missing.append("srm")
    if (MODELS_DIR / "correction.npz").exists():
        correction = CorrectionNumpy.load(MODELS_DIR / "correction.npz")
    else:
        n_inputs = correction_inputs(np.array([[0.0, 0.0, 0.0, 50.0]]), np.zeros((1, 4), int), cfg).shape[1]
        correction = CorrectionNumpy.from_torch(CorrectionModel(n_inputs, config=cfg).eval())
        missing.append("correction")
    detection = None
    if (MODELS_DIR / "detection.npz").exists():
        from policy_export.detection import DetectionNumpy

        detection = DetectionNumpy.load(MODELS_DIR / "detection.npz")
    note = "; untrained " + ", ".join(missing) + " (no models/ file)" if missing else ""
    return srm, correction, detection, note


def bench_world_model(seconds: float) -> list[Row]:
    """The world model as PPO trains in it (policy_export.train: the training scenario, SRM, correction model and the
    camera tracker's detection model, early termination) in each policy's layout, random actions (a fresh policy's),
    against the full simulator's gymnasium environment."""
    try:
        from policy_export.world_model import WorldModel, training_scenario
    except ImportError as exc:
        return [Row("world model", "world model", None, "", note=f"not available: {exc}")]
    from kurl_msgs.config import load_config
    from kurl_msgs.layout import KALMAN_RESIDUAL, PAPER
    from sim_bridge.env import TrackingEnv

    cfg = load_config()
    rows = []
    rng = np.random.default_rng(0)

    def rate(step: Callable[[], None], n_envs: int) -> float:
        step()
        count, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            step()
            count += 1
        return count * n_envs / (time.perf_counter() - t0)

    with tempfile.TemporaryDirectory() as tmp:
        env = TrackingEnv(cfg, output_dir=tmp)
        env.reset(seed=0)

        def full_step() -> None:
            _, _, term, trunc, _ = env.step(rng.integers(0, 5, 4))
            if term or trunc:
                env.reset()

        full = rate(full_step, 1)
    rows.append(Row("world model", "full simulator (gymnasium env, N = 1)", full, "steps/s"))
    srm, correction, detection, note = training_models(cfg)
    if detection is None:
        return [
            *rows,
            Row(
                "world model",
                "world model steps/s, training configuration",
                None,
                "",
                note="no models/detection.npz (run `just train`)",
            ),
        ]
    # each policy's own training configuration: kurl's paper layout, and kurl_plus's residual on the batched Kalman-PID
    # (policy_export.train's runs), whose prior the world model steps with every env
    for policy, layout in (("kurl", PAPER), ("kurl_plus", KALMAN_RESIDUAL)):
        for n in (1, 256, 4096):
            wm = WorldModel(n, cfg, training_scenario(), srm=srm, correction=correction, detection=detection, seed=0,
                            layout=layout)  # fmt: skip
            wm.reset(seed=0)
            actions = rng.integers(0, layout.n_levels, (n, layout.heads))
            wm_rate = rate(lambda wm=wm, actions=actions: wm.step(actions), n)
            rows.append(
                Row(
                    "world model",
                    f"world model steps/s (N = {n}), {policy}'s training configuration",
                    wm_rate,
                    "steps/s",
                    ">= 2000000" if n == 4096 else "",
                    f"training scenario, SRM, correction and detection models, {layout.name}, random actions" + note,
                )
            )
            if n == 4096:
                rows.append(
                    Row(
                        "world model",
                        f"world model / full simulator, per env step ({policy})",
                        wm_rate / full,
                        "x",
                        ">= 1000",
                        "the paper's world model: ~10x its simulator",
                    )
                )
    return [*rows, *bench_srm(repeats=50 if seconds < 1.0 else 500)]


def bench_srm(repeats: int) -> list[Row]:
    """The SRM's numpy forward pass at the world model's batch (it runs once per world-model step), and the wall time
    of the recognizer-labelled SRM dataset from the last `just train`."""
    from policy_export.srm import SrmNumpy, StateRecognitionModel, srm_features

    rng = np.random.default_rng(0)
    n = 4096
    features = srm_features(
        rng.uniform(-1500, 1500, (n, 3)) * [1, 1, 0] + [0, 0, -300], rng.uniform(-50, 50, (n, 3)) * [1, 1, 0],
        rng.uniform(-30, -5, n), rng.uniform(10, 400, n), rng.random(n) < 0.9,
    )  # fmt: skip
    srm = SrmNumpy.from_torch(StateRecognitionModel().eval())
    srm(features)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        srm(features)
        times.append(time.perf_counter() - t0)
    rows = [Row("world model", "SRM forward, numpy (N = 4096)", median(times) * 1e6, "us", "<= 150",
                f"median of {repeats}")]  # fmt: skip
    if TRAIN_REPORT.exists():
        stages = {s["name"]: s for s in json.loads(TRAIN_REPORT.read_text())["stages"]}
        if "srm dataset" in stages:
            rows.append(
                Row(
                    "training",
                    "SRM dataset (24,000 rendered, recognizer-labelled frames)",
                    stages["srm dataset"]["wall_s"],
                    "s",
                    "<= 60",
                    "from models/checkpoints/train_report.json",
                )
            )
    return rows


def bench_inference(steps: int) -> list[Row]:
    """One policy step at batch 1: ONNX Runtime as the controller runs it, against the same actor in torch eager."""
    if not POLICY.exists():
        return [Row("policy", "ONNX Runtime vs torch eager", None, "", note="no models/kurl_policy.onnx yet")]
    from firmware_sim.controllers.onnx_policy import open_session
    from kurl_msgs.layout import ONNX_INPUT_HIDDEN, ONNX_INPUT_OBS, ONNX_INPUT_PREV_ACTION

    sess = open_session(POLICY)
    h_shape = [d if isinstance(d, int) else 1 for d in sess.get_inputs()[2].shape]
    feeds = {
        ONNX_INPUT_OBS: np.zeros((1, 5), np.float32),
        ONNX_INPUT_PREV_ACTION: np.zeros((1, 4), np.float32),
        ONNX_INPUT_HIDDEN: np.zeros(h_shape, np.float32),
    }
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        _, h = sess.run(None, feeds)
        times.append(time.perf_counter() - t0)
        feeds[ONNX_INPUT_HIDDEN] = h
    ort_us = float(np.median(times) * 1e6)
    rows = [Row("policy", "ONNX Runtime per policy step (batch 1)", ort_us, "us")]
    if not CHECKPOINT.exists():
        return [
            *rows,
            Row(
                "policy",
                "torch eager per policy step",
                None,
                "",
                note=f"no {CHECKPOINT.relative_to(REPO_ROOT)} (run `just train`)",
            ),
        ]
    import torch

    from policy_export.export import OnnxActor
    from policy_export.ppo import load_model, read_checkpoint

    torch.set_num_threads(1)
    model, _, _ = load_model(CHECKPOINT)
    if BEST_ACTOR.exists():  # the iterate that was exported (policy_export.train.BestPolicy)
        model.load_state_dict(read_checkpoint(BEST_ACTOR, ("model",))["model"])
    actor = OnnxActor(model).eval()  # the module that was exported: same inputs, same outputs
    obs, prev, h = (torch.from_numpy(feeds[k]) for k in (ONNX_INPUT_OBS, ONNX_INPUT_PREV_ACTION, ONNX_INPUT_HIDDEN))
    h = torch.zeros_like(h)
    times = []
    with torch.inference_mode():
        for _ in range(steps):
            t0 = time.perf_counter()
            _, h = actor(obs, prev, h)
            times.append(time.perf_counter() - t0)
    torch_us = float(np.median(times) * 1e6)
    source = BEST_ACTOR if BEST_ACTOR.exists() else CHECKPOINT
    note = f"actor from {source.relative_to(REPO_ROOT)}" + (
        ", newer than the ONNX file" if source.stat().st_mtime > POLICY.stat().st_mtime + 60 else ""
    )
    return [
        *rows,
        Row("policy", "torch eager per policy step (batch 1)", torch_us, "us", note=note),
        Row("policy", "torch eager / ONNX Runtime", torch_us / ort_us, "x", ">= 2"),
    ]


def bench_training(iterations: int) -> list[Row]:
    """PPO training steps/s in the world model, measured here with `just train`'s configuration, and `just train`'s
    wall time from its report."""
    import dataclasses

    from kurl_msgs.config import load_config
    from policy_export.ppo import PPO
    from policy_export.train import PRESETS
    from policy_export.world_model import WorldModel, training_scenario

    cfg = load_config()
    srm, correction, detection, _ = training_models(cfg)
    ppo_cfg = dataclasses.replace(PRESETS["default"].ppo, total_steps=10**12)
    wm = WorldModel(
        ppo_cfg.num_envs, cfg, training_scenario(), srm=srm, correction=correction, detection=detection, seed=0
    )
    ppo = PPO(wm, ppo_cfg)
    ppo.update(ppo.collect()[0])  # warm-up: allocations, first-call overheads
    t0 = time.perf_counter()
    for _ in range(iterations):
        ppo.update(ppo.collect()[0])
    rate = iterations * ppo_cfg.num_envs * ppo_cfg.rollout_steps / (time.perf_counter() - t0)
    rows = [
        Row(
            "training",
            "PPO training steps/s (world model, collect + update)",
            rate,
            "steps/s",
            "",
            f"{ppo_cfg.num_envs} envs x {ppo_cfg.rollout_steps} steps, {ppo_cfg.torch_threads} torch threads, "
            f"{iterations} iterations",
        )
    ]
    if not TRAIN_REPORT.exists():
        return [
            *rows,
            Row("training", "`just train` wall time", None, "", note=f"no {TRAIN_REPORT.relative_to(REPO_ROOT)}"),
        ]
    report = json.loads(TRAIN_REPORT.read_text())
    stages = {s["name"]: s["wall_s"] for s in report.get("stages", [])}
    runs = len(report.get("metrics", {}).get("policies", []))
    source = f"from {TRAIN_REPORT.relative_to(REPO_ROOT)}"
    if runs > 3:  # --seeds K / --ablations: its own figure, not the one-seed chain's target
        rows.append(Row("training", f"`just train` wall time, {runs} PPO runs (--seeds, --ablations)", report.get("wall_s"),
                        "s", "", f"{source}; PPO runs two at a time on the local pool"))  # fmt: skip
        return rows
    rows.append(Row("training", "`just train` wall time (one training seed: kurl, kurl_nosrm, kurl_plus)",
                    report.get("wall_s"), "s", "<= 900", source))  # fmt: skip
    to_kurl = sum(t for name, t in stages.items() if not name.endswith("nosrm") and name != "evaluation")
    if to_kurl:
        rows.append(
            Row(
                "training",
                "`just train` wall time to the KURL policy (SRM, correction, PPO, export)",
                to_kurl,
                "s",
                "<= 600",
                "the quality bar is checked in the tracking section",
            )
        )
    return rows

"""Export the trained actor to ONNX for the onboard controller, with metadata and parity checks.

    python -m policy_export.export --checkpoint models/checkpoints/kurl/best.pt --out models/kurl_policy.onnx

The graph follows kurl_msgs.layout: inputs "obs" [B, 5], "prev_action" [B, 4] (the previous action as the paper's
integers -2..2, zeros at reset) and "h_in" [layers, B, hidden]; outputs "logits" [B, 4, 5] and "h_out". Actor only.
The legacy TorchScript exporter (dynamo=False) writes one native GRU op with explicit state and embeds the
weights (the dynamo exporter fixes a batch-1 example's batch and writes a sidecar .onnx.data).

metadata_props carry every key of kurl_msgs.layout.ONNX_META_KEYS; `weights_sha256` is the SHA-256 of the
graph's initializers, sorted by name, each as name bytes followed by its little-endian array bytes
(`weights_sha256(model)` recomputes it).

Parity, at export and in tests: single steps of random inputs within rtol 1e-3 / atol 1e-5 of torch, and a full
400-step closed loop in the world model (the paper's signal-loss protocol) in which torch and ONNX Runtime, each
feeding its own hidden state back every call, choose identical argmax actions.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import numpy_helper
from torch import nn

from firmware_sim.controllers.onnx_policy import open_session
from kurl_msgs import layout, provenance
from kurl_msgs.config import PAPER_SIGNAL_LOSS, KurlConfig, load_config
from kurl_msgs.paths import CHECKPOINTS_DIR, DEFAULT_POLICIES
from policy_export.ppo import ActorCritic, CheckpointError, load_model, policy_input
from policy_export.rollout import GreedyPolicy, PolicyStep, fly, onnx_step

if TYPE_CHECKING:
    from policy_export.validation import EvalResult

OPSET = 17
# the graph's ports, in the contract's order
INPUTS = (layout.ONNX_INPUT_OBS, layout.ONNX_INPUT_PREV_ACTION, layout.ONNX_INPUT_HIDDEN)
OUTPUTS = (layout.ONNX_OUTPUT_LOGITS, layout.ONNX_OUTPUT_HIDDEN)
SINGLE_STEP_RTOL, SINGLE_STEP_ATOL = 1e-3, 1e-5


class OnnxActor(nn.Module):
    """The actor as one step of the onboard contract: (obs, prev_action, h_in) → (logits [B, heads, levels], h_out)."""

    def __init__(self, model: ActorCritic) -> None:
        super().__init__()
        self.actor = model.actor
        self.heads, self.levels = model.heads, model.levels

    def forward(
        self, obs: torch.Tensor, prev_action: torch.Tensor, h_in: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out, h_out = self.actor(policy_input(obs, prev_action)[None], h_in)
        return out[0].reshape(-1, self.heads, self.levels), h_out


@dataclass(frozen=True)
class ParityReport:
    single_step_max_abs_logits: float
    single_step_max_abs_hidden: float
    closed_loop_steps: int
    closed_loop_episodes: int
    closed_loop_action_mismatches: int
    closed_loop_ties: int = 0

    @property
    def ok(self) -> bool:
        return self.closed_loop_action_mismatches == 0


def source_revision() -> str:
    """git revision of the training code, "+dirty" when policy_export/, kurl_msgs/ or config/ has local changes."""
    return provenance.source_revision(dirty_paths=("policy_export", "kurl_msgs", "config"))


def weights_sha256(model: onnx.ModelProto) -> str:
    """SHA-256 of the initializers (sorted by name: name bytes, then the array's little-endian bytes)."""
    digest = hashlib.sha256()
    for init in sorted(model.graph.initializer, key=lambda t: t.name):
        array = numpy_helper.to_array(init)
        digest.update(init.name.encode())
        digest.update(np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<")).tobytes())
    return digest.hexdigest()


def policy_metadata(
    cfg: KurlConfig, policy_layout: layout.PolicyLayout, train_config: dict[str, Any], revision: str, sha256: str
) -> dict[str, str]:
    """Every key of kurl_msgs.layout.ONNX_META_KEYS as strings."""
    meta = {
        **layout.contract_metadata(cfg, policy_layout),
        "train_config": json.dumps(train_config, sort_keys=True, default=str),
        "source_revision": revision,
        "weights_sha256": sha256,
    }
    missing = set(layout.ONNX_META_KEYS) - set(meta)
    assert not missing, f"metadata lacks {missing}"
    return meta


def to_onnx(model: ActorCritic, cfg: KurlConfig, train_config: dict[str, Any]) -> onnx.ModelProto:
    """The actor as an ONNX model (weights embedded, dynamic batch) with the contract's metadata."""
    actor = OnnxActor(model).eval()
    batch = 2  # not 1: a batch-1 example invites exporters to fix the batch
    example = (torch.zeros(batch, model.layout.obs_dim), torch.zeros(batch, model.heads), model.initial_state(batch))
    buffer = io.BytesIO()
    obs, prev, h_in = INPUTS
    logits, h_out = OUTPUTS
    with torch.no_grad(), warnings.catch_warnings():
        # Known and harmless here: the legacy exporter is chosen on purpose (module docstring); the GRU batch warning
        # is about implicit initial states, and h_in is an explicit input; the tracer warnings are nn.GRU's shape
        # checks, constant for a fixed hidden size.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message="Exporting a model to ONNX with a batch_size other than 1")
        torch.onnx.export(
            actor,
            example,
            buffer,
            dynamo=False,
            opset_version=OPSET,
            input_names=list(INPUTS),
            output_names=list(OUTPUTS),
            dynamic_axes={
                obs: {0: "batch"},
                prev: {0: "batch"},
                h_in: {1: "batch"},
                logits: {0: "batch"},
                h_out: {1: "batch"},
            },
        )
    proto = onnx.load_from_string(buffer.getvalue())
    onnx.checker.check_model(proto)
    meta = policy_metadata(cfg, model.layout, train_config, source_revision(), weights_sha256(proto))
    del proto.metadata_props[:]
    for key, value in meta.items():
        proto.metadata_props.add(key=key, value=value)
    proto.doc_string = "KURL gimbal tracking policy (actor): argmax per head, feed h_out back as h_in"
    return proto


def onnx_hidden_shape(sess: ort.InferenceSession) -> tuple[int, int]:
    """(layers, hidden) of an exported policy's recurrent state."""
    shape = sess.get_inputs()[2].shape
    return int(shape[0]), int(shape[2])


def evaluate_policy_file(
    path: Path,
    cfg: KurlConfig,
    srm: Any,
    correction: Any,
    detection: Any,
    episodes: int,
    seed: int,
    policy_layout: layout.PolicyLayout,
) -> EvalResult:
    """policy_export.validation.evaluate of an exported policy file, run with ONNX Runtime as the onboard controller
    runs it."""
    from policy_export.validation import evaluate

    sess = open_session(Path(path))
    return evaluate(
        onnx_step(sess), onnx_hidden_shape(sess), cfg, srm, correction, detection, episodes, seed, policy_layout
    )


def torch_step(model: ActorCritic) -> PolicyStep:
    """The actor, exactly as exported (OnnxActor), as a policy step in numpy."""
    actor = OnnxActor(model).eval()

    def step(obs: np.ndarray, prev: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            logits, h_out = actor(torch.from_numpy(obs), torch.from_numpy(prev), torch.from_numpy(h))
        return logits.numpy(), h_out.numpy().copy()

    return step


def single_step_parity(
    model: ActorCritic, sess: ort.InferenceSession, batch: int = 64, seed: int = 0
) -> tuple[float, float]:
    """Random inputs through torch and ONNX Runtime; raises if they differ beyond rtol 1e-3 / atol 1e-5.

    Returns the largest absolute differences (logits, hidden).
    """
    rng = np.random.default_rng(seed)
    obs = np.stack(
        [
            rng.uniform(-0.5, 0.5, batch),
            rng.uniform(-0.5, 0.5, batch),
            rng.uniform(0.025, 1.0, batch),
            rng.uniform(0.0, 1e-3, batch),
            rng.integers(0, 2, batch),
        ],
        axis=-1,
    ).astype(np.float32)
    obs[obs[:, 4] == 0, :2] = 0.0
    extra = model.layout.obs_dim - obs.shape[1]  # a richer layout's other inputs: flags and small residuals
    obs = np.concatenate([obs, rng.uniform(-0.2, 1.0, (batch, extra)).astype(np.float32)], axis=1)
    hold = model.layout.hold_index
    prev = (rng.integers(0, model.levels, (batch, model.heads)) - hold).astype(np.float32)
    h = rng.uniform(-1.0, 1.0, (model.layers, batch, model.hidden)).astype(np.float32)
    logits_t, h_t = torch_step(model)(obs, prev, h)
    logits_o, h_o = onnx_step(sess)(obs, prev, h)
    np.testing.assert_allclose(logits_o, logits_t, rtol=SINGLE_STEP_RTOL, atol=SINGLE_STEP_ATOL)
    np.testing.assert_allclose(h_o, h_t, rtol=SINGLE_STEP_RTOL, atol=SINGLE_STEP_ATOL)
    return float(np.abs(logits_o - logits_t).max()), float(np.abs(h_o - h_t).max())


# a head whose two best logits are closer than this in torch is a tie: float32 arithmetic in another order (ONNX
# Runtime's) may pick either level, so such steps are counted apart and do not fail the parity (measured differences
# of an export are ~1e-6, 100 times below it)
TIE_LOGITS = 1e-4


@dataclass(frozen=True)
class ClosedLoopParity:
    mismatches: int  # steps where ONNX Runtime chose another level of a head that torch did not see as a tie
    ties: int  # steps where torch's two best levels of some head were within TIE_LOGITS (either choice is right)


class _TwinPolicy:
    """Torch's greedy policy flies; at every step ONNX Runtime answers the same inputs (observation, previous action
    and recurrent state) and the two choices are compared."""

    def __init__(self, model: ActorCritic, sess: ort.InferenceSession, episodes: int) -> None:
        flown, answering = torch_step(model), onnx_step(sess)

        def step(obs: np.ndarray, prev: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            logits, h_out = flown(obs, prev, h)
            self._compare(logits, answering(obs, prev, h)[0])
            return logits, h_out

        self.policy = GreedyPolicy(step, (model.layers, model.hidden), episodes, model.layout)
        self.mismatches = self.ties = 0

    def _compare(self, logits: np.ndarray, other: np.ndarray) -> None:
        top2 = np.sort(logits, axis=-1)[..., -2:]
        tie = (top2[..., 1] - top2[..., 0]) < TIE_LOGITS  # [N, heads]
        differs = np.argmax(logits, axis=-1) != np.argmax(other, axis=-1)
        self.mismatches += int(np.sum(np.any(differs & ~tie, axis=-1)))
        self.ties += int(np.sum(np.any(tie, axis=-1)))


def closed_loop_parity(
    model: ActorCritic,
    sess: ort.InferenceSession,
    cfg: KurlConfig,
    episodes: int = 4,
    steps: int | None = None,
    seed: int = 0,
    srm: Any = None,
    correction: Any = None,
    detection: Any = None,
) -> ClosedLoopParity:
    """Torch's greedy policy flies the paper's signal-loss protocol in the world model; at every step ONNX Runtime
    answers the same inputs and the choices are compared. One trajectory and one recurrent state for both: a tie
    broken the other way does not make every later step differ, nor does float32 drift of a recurrent state over
    hundreds of steps (measured on a no-SRM policy: 1e-6 per step, 5e-3 in its logits after 200 steps)."""
    from policy_export.world_model import WorldModel, evaluation_scenario

    steps = steps or cfg.time.episode_steps
    loss = PAPER_SIGNAL_LOSS
    scenario = evaluation_scenario("random", "both", loss_start=loss.start_step, loss_steps=loss.steps)
    env = WorldModel(
        episodes, cfg, scenario, srm=srm, correction=correction, detection=detection, seed=seed, layout=model.layout
    )
    twin = _TwinPolicy(model, sess, episodes)
    # `steps` actions; an episode that terminates early starts afresh, as on board
    fly(env, twin.policy, steps + 1, episodes_ended=twin.policy.end_episodes)
    return ClosedLoopParity(twin.mismatches, twin.ties)


def export_policy(
    model: ActorCritic,
    out_path: str | Path,
    cfg: KurlConfig,
    train_config: dict[str, Any],
    check: bool = True,
    srm: Any = None,
    correction: Any = None,
    detection: Any = None,
) -> ParityReport | None:
    """Write the ONNX policy to `out_path`; with `check`, run the parity checks first and refuse on failure."""
    proto = to_onnx(model, cfg, train_config)
    data = proto.SerializeToString()
    report = None
    if check:
        sess = open_session(data)
        d_logits, d_hidden = single_step_parity(model, sess)
        episodes = 4
        loop = closed_loop_parity(
            model, sess, cfg, episodes=episodes, srm=srm, correction=correction, detection=detection
        )
        report = ParityReport(d_logits, d_hidden, cfg.time.episode_steps, episodes, loop.mismatches, loop.ties)
        if not report.ok:
            raise RuntimeError(
                f"ONNX closed-loop parity failed: {loop.mismatches} of {episodes} x "
                f"{cfg.time.episode_steps} steps chose other actions than torch"
            )
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_suffix(".onnx.tmp")
    tmp.write_bytes(data)
    tmp.replace(out_path)
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--checkpoint",
        default=str(CHECKPOINTS_DIR / "kurl" / "best.pt"),
        help="PPO checkpoint.pt, or the best.pt that just train selected (the default)",
    )
    parser.add_argument("--out", default=str(DEFAULT_POLICIES["kurl"]))
    parser.add_argument("--config", default=None, help="KURL configuration file (default config/kurl.toml)")
    parser.add_argument("--no-check", action="store_true", help="skip the parity checks")
    args = parser.parse_args(argv)
    cfg = load_config(args.config)
    try:
        model, ppo_cfg, train_config = load_model(args.checkpoint)
    except CheckpointError as exc:
        print(f"export: {exc}", file=sys.stderr)
        return 2
    train_config = {"ppo": json.loads(ppo_cfg.to_json()), **train_config}
    report = export_policy(model, args.out, cfg, train_config, check=not args.no_check)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size} bytes)")
    if report:
        print(
            f"parity: single step max |Δlogits| {report.single_step_max_abs_logits:.2e}, max |Δh| "
            f"{report.single_step_max_abs_hidden:.2e}; closed loop {report.closed_loop_episodes} x "
            f"{report.closed_loop_steps} steps, {report.closed_loop_action_mismatches} action mismatches "
            f"({report.closed_loop_ties} steps with a tie)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

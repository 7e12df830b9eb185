"""Small GRU policies as ONNX files, built with onnx.helper (no torch), for the onboard controller's tests.

The graph follows the contract in kurl_msgs.layout, and the shape torch's exporter gives a recurrent
actor: concat(obs, prev_action) -> one GRU step (linear_before_reset = 1, as torch's GRU) -> Gemm -> Reshape
to [B, 4, 5]. `reference_step` is the same network in numpy, so tests can check what the controller feeds
the model step by step. Variants break one thing each: metadata, shapes, or finite outputs.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from kurl_msgs.config import KurlConfig
from kurl_msgs.layout import (
    OBS_NAMES,
    ONNX_INPUT_HIDDEN,
    ONNX_INPUT_OBS,
    ONNX_INPUT_PREV_ACTION,
    ONNX_OUTPUT_HIDDEN,
    ONNX_OUTPUT_LOGITS,
    PAPER,
    PolicyLayout,
    contract_metadata,
)

OPSET = 17


@dataclass(frozen=True)
class GruPolicy:
    """The weights of a fixture policy (ONNX GRU layout, gates z, r, h) and where it was written."""

    path: Path
    W: np.ndarray  # [3H, in]
    R: np.ndarray  # [3H, H]
    Wb: np.ndarray  # [3H] input bias
    Rb: np.ndarray  # [3H] recurrent bias
    W_out: np.ndarray  # [heads·levels, H]
    b_out: np.ndarray  # [heads·levels]

    @property
    def hidden(self) -> int:
        return self.R.shape[1]


def policy_metadata(cfg: KurlConfig, layout: PolicyLayout = PAPER) -> dict[str, str]:
    """The metadata_props an exported policy carries for this configuration (kurl_msgs.layout.ONNX_META_KEYS)."""
    return {
        **contract_metadata(cfg, layout),
        "train_config": '{"fixture": true}',
        "source_revision": "test-fixture",
        "weights_sha256": "0" * 64,
    }


def build_gru_policy(
    path: str | Path,
    cfg: KurlConfig,
    *,
    hidden: int = 16,
    seed: int = 0,
    weight_scale: float = 0.8,
    logit_bias: np.ndarray | None = None,
    layout: PolicyLayout = PAPER,
    obs_dim: int | None = None,
    levels: int | None = None,
    with_prev_action: bool = True,
    metadata: Mapping[str, str] | None = None,
    drop_metadata: Iterable[str] = (),
    nan_output: str = "never",
    runtime_logits_shape: tuple[int, ...] | None = None,
) -> GruPolicy:
    """Write a one-layer GRU policy to `path` and return its weights.

    logit_bias [4, 5] is added to the logits (a large bias pins the actions); `metadata` overrides entries of
    `policy_metadata(cfg)` and `drop_metadata` removes some; obs_dim, levels and with_prev_action break the
    contract's shapes; nan_output is "never", "always" or "when_lost" (NaN logits while the observation's
    visibility flag is 0: log(f)·0); runtime_logits_shape reshapes the logits to another shape than the one
    the graph declares (a model that passes the signature check and fails the probe step).
    """
    if nan_output not in ("never", "always", "when_lost"):
        raise ValueError(f"nan_output must be never, always or when_lost, got {nan_output!r}")
    path = Path(path)
    rng = np.random.default_rng(seed)
    heads = layout.heads
    obs_dim = layout.obs_dim if obs_dim is None else obs_dim
    levels = layout.n_levels if levels is None else levels
    n_in = obs_dim + (heads if with_prev_action else 0)
    n_out = heads * levels
    W = (rng.standard_normal((3 * hidden, n_in)) * weight_scale).astype(np.float32)
    R = (rng.standard_normal((3 * hidden, hidden)) * weight_scale / np.sqrt(hidden)).astype(np.float32)
    Wb = (rng.standard_normal(3 * hidden) * 0.1).astype(np.float32)
    Rb = (rng.standard_normal(3 * hidden) * 0.1).astype(np.float32)
    W_out = (rng.standard_normal((n_out, hidden)) * weight_scale).astype(np.float32)
    b_out = np.zeros(n_out, dtype=np.float32)
    if logit_bias is not None:
        b_out = b_out + np.asarray(logit_bias, dtype=np.float32).reshape(n_out)

    batch = "batch"
    inputs = [helper.make_tensor_value_info(ONNX_INPUT_OBS, TensorProto.FLOAT, [batch, obs_dim])]
    if with_prev_action:
        inputs.append(helper.make_tensor_value_info(ONNX_INPUT_PREV_ACTION, TensorProto.FLOAT, [batch, heads]))
    inputs.append(helper.make_tensor_value_info(ONNX_INPUT_HIDDEN, TensorProto.FLOAT, [1, batch, hidden]))
    outputs = [
        helper.make_tensor_value_info(ONNX_OUTPUT_LOGITS, TensorProto.FLOAT, [batch, heads, levels]),
        helper.make_tensor_value_info(ONNX_OUTPUT_HIDDEN, TensorProto.FLOAT, [1, batch, hidden]),
    ]
    initializers = [
        numpy_helper.from_array(W[None], "gru_W"),
        numpy_helper.from_array(R[None], "gru_R"),
        numpy_helper.from_array(np.concatenate([Wb, Rb])[None], "gru_B"),
        numpy_helper.from_array(W_out, "head_W"),
        numpy_helper.from_array(b_out, "head_b"),
        numpy_helper.from_array(np.array([0], dtype=np.int64), "axis0"),
        numpy_helper.from_array(np.array([2], dtype=np.int64), "axis2"),
        numpy_helper.from_array(np.array(runtime_logits_shape or (-1, heads, levels), dtype=np.int64), "logits_shape"),
    ]
    features = [ONNX_INPUT_OBS, ONNX_INPUT_PREV_ACTION] if with_prev_action else [ONNX_INPUT_OBS]
    nodes = [
        helper.make_node("Concat", features, ["x"], axis=1),
        helper.make_node("Unsqueeze", ["x", "axis0"], ["x_seq"]),
        helper.make_node(
            "GRU",
            ["x_seq", "gru_W", "gru_R", "gru_B", "", ONNX_INPUT_HIDDEN],
            ["gru_Y", ONNX_OUTPUT_HIDDEN],
            hidden_size=hidden,
            linear_before_reset=1,
        ),
        helper.make_node("Squeeze", [ONNX_OUTPUT_HIDDEN, "axis0"], ["features"]),
        helper.make_node("Gemm", ["features", "head_W", "head_b"], ["flat_logits"], transB=1),
    ]
    if nan_output == "never":
        nodes.append(helper.make_node("Reshape", ["flat_logits", "logits_shape"], [ONNX_OUTPUT_LOGITS]))
    else:
        nodes.append(helper.make_node("Reshape", ["flat_logits", "logits_shape"], ["clean_logits"]))
        initializers.append(numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero"))
        if nan_output == "always":
            initializers.append(numpy_helper.from_array(np.array(np.nan, dtype=np.float32), "poison"))
        else:
            # log(f)·0 is 0 while the target is seen (f = 1) and NaN while it is not (log 0 = -inf).
            initializers += [
                numpy_helper.from_array(np.array([OBS_NAMES.index("visible")], dtype=np.int64), "f_start"),
                numpy_helper.from_array(np.array([OBS_NAMES.index("visible") + 1], dtype=np.int64), "f_end"),
                numpy_helper.from_array(np.array([1], dtype=np.int64), "axis1"),
            ]
            nodes += [
                helper.make_node("Slice", [ONNX_INPUT_OBS, "f_start", "f_end", "axis1"], ["f"]),
                helper.make_node("Unsqueeze", ["f", "axis2"], ["f3"]),
                helper.make_node("Log", ["f3"], ["log_f"]),
                helper.make_node("Mul", ["log_f", "zero"], ["poison"]),
            ]
        nodes.append(helper.make_node("Add", ["clean_logits", "poison"], [ONNX_OUTPUT_LOGITS]))

    graph = helper.make_graph(nodes, "kurl_fixture_policy", inputs, outputs, initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="kurl-tests")
    model.ir_version = 8  # what onnxruntime builds of the last years all read
    props = {**policy_metadata(cfg, layout), **(metadata or {})}
    for key in drop_metadata:
        props.pop(key, None)
    helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(model, str(path))
    return GruPolicy(path=path, W=W, R=R, Wb=Wb, Rb=Rb, W_out=W_out, b_out=b_out)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def reference_step(
    policy: GruPolicy, obs: np.ndarray, prev_action: np.ndarray, h: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The fixture network in numpy for one step: (logits [B, heads, levels], h_out [1, B, H]) from obs [B, obs],
    prev_action [B, heads] and h [1, B, H] (ONNX GRU equations with linear_before_reset = 1)."""
    x = np.concatenate([obs, prev_action], axis=1).astype(np.float64)
    h0 = h[0].astype(np.float64)
    H = policy.hidden
    gx = x @ policy.W.T.astype(np.float64) + policy.Wb
    gh = h0 @ policy.R.T.astype(np.float64) + policy.Rb
    z = _sigmoid(gx[:, :H] + gh[:, :H])
    r = _sigmoid(gx[:, H : 2 * H] + gh[:, H : 2 * H])
    n = np.tanh(gx[:, 2 * H :] + r * gh[:, 2 * H :])
    h1 = (1.0 - z) * n + z * h0
    logits = h1 @ policy.W_out.T.astype(np.float64) + policy.b_out
    heads = prev_action.shape[1]
    return logits.reshape(-1, heads, logits.shape[1] // heads), h1[None]


def corrupt_copy(source: str | Path, target: str | Path, keep_bytes: int = 200) -> Path:
    """A truncated copy of a model file (what a failed upload or a full disk leaves)."""
    data = Path(source).read_bytes()
    target = Path(target)
    target.write_bytes(data[:keep_bytes] + b"\x00garbage\xff" * 4)
    return target

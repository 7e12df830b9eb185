"""A trained policy (kurl, kurl_plus, ...), run with ONNX Runtime, with its recurrent state kept on board.

Contract (kurl_msgs.layout): the model's metadata names its PolicyLayout; inputs obs [B, layout.obs_dim],
prev_action [B, heads] (the previous action's level minus the holding level, zeros after a reset) and h_in
[layers, B, hidden]; outputs logits [B, heads, levels] and h_out. Each step builds exactly the layout's observation,
feeds h_out back as the next h_in, takes the argmax of every head (deterministic) and decodes it as the layout says:
the paper's increments on the MEASURED gimbal state ("the camera state at time t-1 is added with increments"), or
residuals on the Kalman-PID's setpoint (that controller then runs every step as the policy's prior). A model whose
layout this build does not know is refused at load.

Everything that can be wrong with a model file is found when it is loaded and raised as `ModelError`: a missing
or unreadable file, metadata that does not match this configuration, inputs or outputs of the wrong names,
types or shapes, and a model that fails on a probe step. At run time a non-finite output (or a failing run)
does not reach the gimbal: the Kalman controller, which observes every frame in the background, commands that
step instead, and the event is counted.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import onnxruntime as ort

from firmware_sim.controllers.base import Decision, centre_location_error, tracking_state
from firmware_sim.controllers.kalman import KalmanController
from firmware_sim.controllers.policy_view import PolicyView
from kurl_msgs.config import KurlConfig
from kurl_msgs.geometry import wrap_deg
from kurl_msgs.layout import (
    ACTION_HEADS,
    LEVEL_OFFSET,
    ONNX_INPUT_HIDDEN,
    ONNX_INPUT_OBS,
    ONNX_INPUT_PREV_ACTION,
    ONNX_META_KEYS,
    ONNX_NUMERIC_META_KEYS,
    ONNX_OUTPUT_HIDDEN,
    ONNX_OUTPUT_LOGITS,
    PAPER,
    PolicyLayout,
    contract_metadata,
    layout_of,
)
from kurl_msgs.wire import CameraState, ControllerId, UavState

_FLOAT = "tensor(float)"


class ModelError(RuntimeError):
    """A policy file that cannot be used by this build and configuration; the message says why."""


def metadata_mismatches(metadata: dict[str, str], cfg: KurlConfig) -> list[str]:
    """Every way `metadata` disagrees with this build and configuration; empty when it fits."""
    problems = [f"metadata key {key!r} is missing" for key in ONNX_META_KEYS if key not in metadata]
    try:
        layout = layout_of(metadata)
    except KeyError as exc:
        return [*problems, str(exc).strip("'\"")]
    for key, want in contract_metadata(cfg, layout).items():
        if key not in metadata:
            continue
        have = metadata[key]
        if key not in ONNX_NUMERIC_META_KEYS:
            ok = have == want
        else:
            try:
                ok = math.isclose(float(have), float(want), rel_tol=1e-9, abs_tol=1e-12)
            except ValueError:
                ok = False
        if not ok:
            problems.append(f"{key} is {have!r} in the model but {want!r} here")
    return problems


def _static(dim: object) -> int | None:
    """A dimension's size if the model fixes it, None when it is symbolic."""
    return dim if isinstance(dim, int) and dim > 0 else None


def _check_batch(name: str, dim: object, problems: list[str]) -> None:
    if _static(dim) not in (None, 1):
        problems.append(f"{name}: batch dimension is fixed at {dim}, the controller runs batch 1")


class GraphPort(NamedTuple):
    """One input or output of the graph as plain Python values."""

    name: str
    type: str
    shape: tuple[object, ...]  # ints, symbolic names (str) or None


def graph_ports(session: ort.InferenceSession) -> tuple[list[GraphPort], list[GraphPort]]:
    """The session's inputs and outputs, read once. A damaged file can carry names that are not UTF-8: reading them
    raises UnicodeDecodeError (found by the 100k-case fuzzing), so callers read them where they handle load errors."""

    def ports(args: list) -> list[GraphPort]:
        return [GraphPort(str(a.name), str(a.type), tuple(a.shape)) for a in args]

    return ports(session.get_inputs()), ports(session.get_outputs())


def io_mismatches(
    inputs: list[GraphPort], outputs: list[GraphPort], layout: PolicyLayout = PAPER
) -> tuple[list[str], tuple[int, int] | None]:
    """Check the graph's inputs and outputs (see graph_ports) against the contract of `layout`.

    Returns (problems, (layers, hidden) of the recurrent state, or None if it could not be determined).
    """
    problems: list[str] = []
    by_name_in = {a.name: a for a in inputs}
    by_name_out = {a.name: a for a in outputs}
    want_in = (ONNX_INPUT_OBS, ONNX_INPUT_PREV_ACTION, ONNX_INPUT_HIDDEN)
    missing = [n for n in want_in if n not in by_name_in]
    extra = [n for n in by_name_in if n not in want_in]
    if missing or extra:
        problems.append(f"inputs are {sorted(by_name_in)}, the contract wants {list(want_in)}")
    for name in (ONNX_OUTPUT_LOGITS, ONNX_OUTPUT_HIDDEN):
        if name not in by_name_out:
            problems.append(f"output {name!r} is missing (outputs: {sorted(by_name_out)})")
    for arg in [*inputs, *outputs]:
        if arg.name in (*want_in, ONNX_OUTPUT_LOGITS, ONNX_OUTPUT_HIDDEN) and arg.type != _FLOAT:
            problems.append(f"{arg.name}: type {arg.type}, the contract wants {_FLOAT}")

    def expect(arg, tail: tuple[int, ...]) -> None:
        shape = list(arg.shape)
        if len(shape) != 1 + len(tail):
            problems.append(f"{arg.name}: shape {shape}, the contract wants [batch, {', '.join(map(str, tail))}]")
            return
        _check_batch(arg.name, shape[0], problems)
        for dim, want in zip(shape[1:], tail):
            if _static(dim) is not None and dim != want:
                problems.append(f"{arg.name}: shape {shape}, the contract wants [batch, {', '.join(map(str, tail))}]")
                return

    if ONNX_INPUT_OBS in by_name_in:
        expect(by_name_in[ONNX_INPUT_OBS], (layout.obs_dim,))
    if ONNX_INPUT_PREV_ACTION in by_name_in:
        expect(by_name_in[ONNX_INPUT_PREV_ACTION], (layout.heads,))
    if ONNX_OUTPUT_LOGITS in by_name_out:
        expect(by_name_out[ONNX_OUTPUT_LOGITS], (layout.heads, layout.n_levels))

    hidden_shape = None
    if ONNX_INPUT_HIDDEN in by_name_in:
        shape = list(by_name_in[ONNX_INPUT_HIDDEN].shape)
        if len(shape) != 3 or _static(shape[0]) is None or _static(shape[2]) is None:
            problems.append(
                f"{ONNX_INPUT_HIDDEN}: shape {shape}, the contract wants [layers, batch, hidden] "
                "with layers and hidden fixed"
            )
        else:
            _check_batch(ONNX_INPUT_HIDDEN, shape[1], problems)
            hidden_shape = (shape[0], shape[2])
            if ONNX_OUTPUT_HIDDEN in by_name_out:
                out = list(by_name_out[ONNX_OUTPUT_HIDDEN].shape)
                pairs = ((out[0], shape[0]), (out[2], shape[2])) if len(out) == 3 else ()
                if len(out) != 3 or any(_static(o) not in (None, i) for o, i in pairs):
                    problems.append(f"{ONNX_OUTPUT_HIDDEN}: shape {out} does not match {ONNX_INPUT_HIDDEN} {shape}")
    return problems, hidden_shape


def open_session(model: Path | bytes) -> ort.InferenceSession:
    """A single-threaded, sequential CPU session of a model file (or its bytes): for a model this small, threads only
    add jitter. The one configuration every policy runs with, on board and in training's checks alike."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # errors only: ModelError carries the reason
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, sess_options=options, providers=["CPUExecutionProvider"])


def describe_session(session: ort.InferenceSession) -> str:
    """The session's provider and threading, in words (what latency figures were measured with)."""
    o = session.get_session_options()
    return (
        f"{', '.join(session.get_providers())}, {o.intra_op_num_threads} intra-op / {o.inter_op_num_threads} "
        f"inter-op thread, {o.execution_mode.name}, {o.graph_optimization_level.name}"
    )


def increments_as_actions(gimbal: np.ndarray, setpoint: np.ndarray, cfg: KurlConfig) -> np.ndarray:
    """A setpoint change expressed in the policy's action units (-2..2 per head), the inverse of
    kurl_msgs.layout.action_increment, rounded and clipped. Lets the policy's memory know where a fallback
    step moved the camera."""
    half = LEVEL_OFFSET
    delta = np.asarray(setpoint, dtype=np.float64) - gimbal
    delta[1] = wrap_deg(delta[1])
    units = np.empty(ACTION_HEADS)
    units[:3] = delta[:3] * gimbal[3] / cfg.action.alpha
    units[3] = delta[3] / cfg.action.beta
    return np.clip(np.round(units), -half, half)


class OnnxPolicyController:
    """The KURL policy on board, with the Kalman controller as its fallback for non-finite outputs."""

    controller_id = ControllerId.ONNX
    name = "onnx"

    @property
    def estimator(self) -> KalmanController:
        """The fallback's estimate: it watches every frame, so the failsafe can point with it."""
        self.view.catch_up()
        return self.fallback

    def __init__(self, cfg: KurlConfig, model_path: str | Path, fallback: KalmanController | None = None) -> None:
        self.cfg = cfg
        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise ModelError(f"policy file not found: {self.model_path}")
        try:
            self._session = open_session(self.model_path)
            # inside the try: metadata that is not UTF-8 raises UnicodeDecodeError here (found by tests/test_fuzz.py)
            self.metadata: dict[str, str] = dict(self._session.get_modelmeta().custom_metadata_map)
            inputs, outputs = graph_ports(self._session)
        except Exception as exc:  # onnxruntime raises its own types for unreadable, truncated or invalid files
            raise ModelError(f"cannot load policy {self.model_path}: {exc}") from exc
        problems = metadata_mismatches(self.metadata, cfg)
        if problems:
            raise ModelError(f"policy {self.model_path} does not fit this controller: " + "; ".join(problems))
        self.layout = layout_of(self.metadata)
        io_problems, hidden_shape = io_mismatches(inputs, outputs, self.layout)
        if io_problems:
            raise ModelError(f"policy {self.model_path} does not fit this controller: " + "; ".join(io_problems))
        assert hidden_shape is not None  # io_mismatches reports a problem whenever it cannot tell
        self.hidden_shape = (hidden_shape[0], 1, hidden_shape[1])
        self.fallback = fallback or KalmanController(cfg)
        self.fallbacks = 0  # steps commanded by the fallback, in total
        self.fallback_active = False  # the last step was commanded by the fallback
        self.last_fallback_reason = ""
        self.inference_time_s = 0.0  # wall time of the last sess.run (latency is measured, dynamics never are)
        self._hold = self.layout.hold_index  # the level index of "no change" per head
        heads, levels = self.layout.heads, self.layout.n_levels
        self.last_logits = np.zeros((heads, levels), dtype=np.float32)
        self.last_action = self._hold.copy()  # level indices of the last policy step
        self.view = PolicyView(cfg, self.layout, self.fallback)  # what the policy sees, and its action's setpoint
        self._probe()
        # The model reads and writes preallocated buffers (IOBinding): no feeds, no output arrays per step. Its outputs
        # go to one row [logits | h_out], so one finiteness check covers both, and there are two rows: a run reads the
        # recurrent state from the row of the last accepted run and writes the other, so a rejected output never
        # replaces the state.
        self._n_logits = heads * levels
        self._obs = np.zeros((1, self.layout.obs_dim), dtype=np.float32)
        self._prev_action = np.zeros((1, heads), dtype=np.float32)
        self._outputs = np.zeros((2, self._n_logits + math.prod(self.hidden_shape)), dtype=np.float32)
        self._bindings = [self._bind(row) for row in (0, 1)]
        self._logits = [self._outputs[row, : self._n_logits].reshape(heads, levels) for row in (0, 1)]  # views
        self._zeros = np.zeros(self._outputs.shape[1], dtype=np.float32)  # the finiteness check's other operand
        self._state_row = 0  # the row that holds the recurrent state

    @property
    def description(self) -> str:
        """The policy it flies: its layout (the model's metadata) and file."""
        return f"{self.layout.name} ({self.model_path.name})"

    @property
    def session_description(self) -> str:
        return f"{describe_session(self._session)}, inputs and outputs in preallocated buffers (IOBinding)"

    def _probe(self) -> None:
        """One step on zeros, to catch a model that loads but cannot run or returns other shapes."""
        heads, levels = self.layout.heads, self.layout.n_levels
        feeds = {ONNX_INPUT_OBS: np.zeros((1, self.layout.obs_dim), dtype=np.float32),
                 ONNX_INPUT_PREV_ACTION: np.zeros((1, heads), dtype=np.float32),
                 ONNX_INPUT_HIDDEN: np.zeros(self.hidden_shape, dtype=np.float32)}  # fmt: skip
        try:
            logits, h_out = self._session.run([ONNX_OUTPUT_LOGITS, ONNX_OUTPUT_HIDDEN], feeds)
        except Exception as exc:
            raise ModelError(f"policy {self.model_path} fails on a probe step: {exc}") from exc
        if logits.shape != (1, heads, levels) or h_out.shape != self.hidden_shape:
            raise ModelError(
                f"policy {self.model_path} returns logits {list(logits.shape)} and h_out {list(h_out.shape)}, "
                f"the contract wants [1, {heads}, {levels}] and {list(self.hidden_shape)}"
            )

    def _hidden(self, row: int) -> np.ndarray:
        """The recurrent state in output row `row`, as the model's h [layers, 1, hidden] (a view)."""
        return self._outputs[row, self._n_logits :].reshape(self.hidden_shape)

    def _bind(self, row: int) -> ort.IOBinding:
        """The binding of a run that writes output row `row`, reading the recurrent state from the other row."""
        binding = self._session.io_binding()
        binding.bind_cpu_input(ONNX_INPUT_OBS, self._obs)
        binding.bind_cpu_input(ONNX_INPUT_PREV_ACTION, self._prev_action)
        binding.bind_cpu_input(ONNX_INPUT_HIDDEN, self._hidden(1 - row))
        logits = self._outputs[row, : self._n_logits]
        binding.bind_output(ONNX_OUTPUT_LOGITS, "cpu", 0, np.float32, (1, self.layout.heads, self.layout.n_levels),
                            logits.ctypes.data)  # fmt: skip
        hidden = self._hidden(row)
        binding.bind_output(ONNX_OUTPUT_HIDDEN, "cpu", 0, np.float32, self.hidden_shape, hidden.ctypes.data)
        return binding

    def _run(self, observation: tuple[float, ...]) -> np.ndarray:
        """One model step on an observation row, the previous action and the recurrent state: the output row it wrote,
        [logits | h_out] flat (its state becomes the current one when the step accepts it)."""
        row = 1 - self._state_row
        self._obs[0] = observation
        start = time.perf_counter()
        try:
            self._session.run_with_iobinding(self._bindings[row])
        finally:
            self.inference_time_s = time.perf_counter() - start
        return self._outputs[row]

    def after_command(self) -> None:
        """Once the command is out: the fallback fuses this frame, so it is warm for the next one."""
        self.view.catch_up()

    def reset(self, camera_state: CameraState, uav_state: UavState | None) -> None:
        self._outputs[...] = 0.0
        self._prev_action[...] = 0.0
        self.last_action = self._hold.copy()
        self.fallback_active = False
        self.view.reset(camera_state, uav_state)

    def step(self, camera_state: CameraState, uav_state: UavState | None) -> Decision:
        c = camera_state
        # the fallback fuses the frame after the command has gone (after_command), where the policy does not read it
        frame = self.view.see(c, uav_state, fuse_later=True)
        try:
            outputs = self._run(frame.observation)
            # 0·x is 0 for every finite x and NaN for an infinity or a NaN: this dot product is finite exactly when
            # every output is (one call, a third of isfinite(...).all()'s cost; the @ operator's costs twice this)
            finite = math.isfinite(outputs.dot(self._zeros))
            reason = "" if finite else "non-finite policy output"
        except Exception as exc:  # a validated model should not fail at run time; if it does, keep pointing
            finite, reason = False, f"policy run failed: {exc}"
        if finite:
            self.fallback_active = False
            self._state_row = row = 1 - self._state_row  # its h_out is the next run's h_in
            self.last_logits = self._logits[row].copy()
            self.last_action = self.last_logits.argmax(axis=1)  # per head, the first of equal maxima
            action = tuple(self.last_action.tolist())
            self._prev_action[0] = self.last_action - self._hold
            setpoint = self.view.setpoint(action, frame)
            return Decision(np.array(setpoint), tracking_state(c), centre_location_error(c))
        # Fallback: the Kalman controller commands this step. The memory keeps its last finite state, and is
        # told the fallback's move in action units so it still knows where the camera went.
        self.fallbacks += 1
        self.last_fallback_reason = reason
        self.view.catch_up()  # the fallback commands on this frame: it fuses it first
        if not self.fallback_active:
            self.fallback.reset_pointing(c)
        self.fallback_active = True
        if frame.prior_setpoint is not None:  # the prior is the fallback's own command: the memory hears "no residual"
            self._prev_action[...] = 0.0
            return Decision(np.array(frame.prior_setpoint), tracking_state(c), centre_location_error(c))
        decision = self.fallback.command(c, uav_state)
        if self.layout.steps == "paper":
            self._prev_action[0] = increments_as_actions(c.gimbal, decision.setpoint, self.cfg)
        else:  # steps in fractions of the view: the memory is told "no step" (the camera state shows the move)
            self._prev_action[...] = 0.0
        return decision

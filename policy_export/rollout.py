"""Flying a controller through a batched environment, and the greedy recurrent policy as the onboard controller runs it.

`fly` is the one closed loop of the training side: training's quick evaluation, the export's closed-loop parity and
`just eval`'s world-model runs all go through it. `GreedyPolicy` is the one greedy policy: argmax per head, the hidden
state and the previous action (the paper's integers -2..2) fed back on every call, both zeroed where an episode ends.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, Protocol

import numpy as np

from kurl_msgs.layout import (
    ONNX_INPUT_HIDDEN,
    ONNX_INPUT_OBS,
    ONNX_INPUT_PREV_ACTION,
    ONNX_OUTPUT_HIDDEN,
    ONNX_OUTPUT_LOGITS,
    PAPER,
    PolicyLayout,
)

# (obs [N, obs], prev_action [N, heads], h [layers, N, hidden]) -> (logits [N, heads, levels], h_out), float32 numpy
PolicyStep = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
# (obs, info, step) -> action indices [N, heads]
Act = Callable[[np.ndarray, dict[str, Any], int], np.ndarray]
# (step, info): called with every observation's truth
Record = Callable[[int, dict[str, Any]], None]


class VectorEnv(Protocol):
    """The batched, same-step auto-resetting interface of policy_export.world_model.WorldModel."""

    num_envs: int
    single_action_space: Any  # MultiDiscrete over the layout's heads

    def reset(self) -> tuple[np.ndarray, dict[str, Any]]: ...

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]: ...


def onnx_step(session: Any) -> PolicyStep:
    """An ONNX Runtime session of an exported policy (kurl_msgs.layout's ports) as a batched policy step."""

    def step(obs: np.ndarray, prev: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        feeds = {ONNX_INPUT_OBS: obs, ONNX_INPUT_PREV_ACTION: prev, ONNX_INPUT_HIDDEN: h}
        logits, h_out = session.run([ONNX_OUTPUT_LOGITS, ONNX_OUTPUT_HIDDEN], feeds)
        return logits, h_out.copy()

    return step


class GreedyPolicy:
    """A recurrent policy flown greedily over `num_envs` environments, from zero hidden state and previous action."""

    def __init__(
        self, step: PolicyStep, hidden_shape: tuple[int, int], num_envs: int, layout: PolicyLayout = PAPER
    ) -> None:
        layers, hidden = hidden_shape
        self.step, self.layout = step, layout
        self.hold = layout.hold_index
        self.h = np.zeros((layers, num_envs, hidden), dtype=np.float32)
        self.prev = np.zeros((num_envs, layout.heads), dtype=np.float32)

    def __call__(self, obs: np.ndarray, info: dict[str, Any] | None = None, step: int = 0) -> np.ndarray:
        """Action indices [N, heads] for the observations [N, obs] (an `Act`: the info and step are not needed)."""
        logits, self.h = self.step(np.asarray(obs).astype(np.float32), self.prev, self.h)
        action = np.argmax(logits, axis=-1)
        self.prev = (action - self.hold).astype(np.float32)
        return action

    def end_episodes(self, done: np.ndarray) -> None:
        """Start the environments in `done` [N] bool afresh (their episodes ended and were reset)."""
        self.prev[done] = 0.0
        self.h[:, done] = 0.0


class InfoRecorder:
    """A `Record` that keeps info's `keys` per observation as float arrays [observations, N]."""

    def __init__(self, keys: Iterable[str], observations: int, num_envs: int) -> None:
        self.arrays = {key: np.zeros((observations, num_envs)) for key in keys}

    def __call__(self, step: int, info: dict[str, Any]) -> None:
        for key, values in self.arrays.items():
            values[step] = info[key]


def fly(
    env: VectorEnv,
    act: Act,
    observations: int,
    record: Record | None = None,
    episodes_ended: Callable[[np.ndarray], None] | None = None,
) -> np.ndarray:
    """Reset `env` and fly `act` for `observations` observations, i.e. `observations - 1` actions [.., N, 4].

    `record` sees every observation's truth (the reset's first). Where episodes end (the environment resets them in
    the same step) `episodes_ended(done)` is told; without it every episode must fly to the end, and one that ends
    early raises."""
    obs, info = env.reset()
    heads = env.single_action_space.shape[0]
    actions = np.zeros((observations - 1, env.num_envs, heads), dtype=np.int64)
    for t in range(observations):
        if record is not None:
            record(t, info)
        if t == observations - 1:
            break
        actions[t] = act(obs, info, t)
        obs, _, terminated, truncated, info = env.step(actions[t])
        done = terminated | truncated
        if done.any():
            if episodes_ended is None:
                raise RuntimeError("an episode ended early: fly without early termination and within the time limit")
            episodes_ended(done)
    return actions

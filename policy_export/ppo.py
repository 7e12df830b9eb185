"""Recurrent PPO for the KURL gimbal policy (paper §3.3), in one module.

Networks. Actor and critic are separate recurrent networks of the same shape (the paper's Figure 3):
    [obs (5), prev_action (4)] → fixed input scale → Linear(H) → tanh          layer 1
                               → GRU(H)            → Block                    layer 2
                               → Linear(H)          → Block                    layer 3
                               → Linear(20) viewed as [4 heads, 5 levels]      actor (softmax per head)
                               → Linear(1)                                     critic
where Block(x) = tanh(softplus(x)) is the paper's "softplus and tanh" block. The previous action (the paper's
integers -2..2, zeros at an episode start) is an input because the observation holds no gimbal angles: to carry
the target through a signal loss the memory has to integrate where its own (sampled) actions moved the camera.
The fixed input scale brings every input to order one (the pixel area is ~5e-4 of the image at 400x); it is a
buffer, so the exported ONNX graph applies it too.

Algorithm. Clipped PPO with GAE on batched rollouts of `num_envs` × `rollout_steps`, the joint log-probability
of the four heads in the ratio, Gumbel-max sampling (torch.distributions costs ~7x more per step), advantage
normalisation, gradient-norm clipping, separate Adam optimisers for actor and critic. Time-limit truncations
are bootstrapped with the critic's value of the final observation; early terminations are not.

Truncated BPTT. Every rollout is cut into chunks of at most `segment_len` steps that never cross an episode
boundary (a chunk starts at every episode start and every `segment_len` steps after it); each chunk starts from
the hidden state stored during the rollout (zero at an episode start) and runs through ONE fused nn.GRU call;
the short chunks before episode boundaries are padded and masked. A minibatch is `minibatch_segments` (256)
such chunks, i.e. up to 256 × `segment_len` steps.

Determinism. Given `PPOConfig.seed`, initialisation (torch.manual_seed), action sampling (a torch.Generator),
minibatch order (a numpy Generator) and the environment (its own numpy Generator) are seeded; with the thread
count fixed (torch.set_num_threads) the run is bit-reproducible on CPU.

`PPOConfig()` holds the paper's numbers (γ 0.99, λ 0.95, clip 0.2, Adam 1e-4 / 2e-4, minibatch 256); what
`just train` changes, and why, is in policy_export/train.py (PRESETS). Measured here, one seed each, N = 512:
  * learning rates 1e-3 / 1e-3 instead of 1e-4 / 2e-4: with the paper's, after 3M steps the policy still sat in
    the zoom-out optimum (11x, p 0.003); with 1e-3 it zooms in after ~1.2M steps and reaches the quality bar by
    ~5M. Decaying the rates linearly to 0 over 6M steps made it worse (world-model Ro 67 % instead of 0.5-13 %).
  * OBS_SCALES ×16 on x/w, y/h (×4: the target was kept in view in 65 % of the steps after 0.8M steps, ×16: 98 %
    after 0.5M): the offsets that matter at 400x are a few hundredths of the image.
  * torch_threads 1, not 2: on two shared cores a second torch thread gains ~10 % in the update when the other core
    is free and collapses to ~2 % of the speed when another process holds it (371 vs 17,700 steps/s measured);
    `just train` trains the ablation on the other core instead.
  * not in the paper, standard PPO practice: advantage normalisation, gradient-norm clipping 0.5, clipped value
    loss, bootstrapped time limits; no entropy bonus (as the paper).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the universal alias)

from kurl_msgs.layout import LAYOUTS, PAPER, PolicyLayout

# Scale of each layout's observation that makes each input of order one; the previous action (level index minus the
# holding one: -2..2) enters scaled by 0.5, and the critic also sees the signal-loss flag (_critic_obs).
OBS_SCALES = {  # per observation column (kurl_msgs.layout.OBS_COLUMNS)
    "x_over_w": 16.0, "y_over_h": 16.0, "zoom_over_zmax": 1.0, "area_over_wh": 2000.0, "visible": 1.0,
    # the tracker's state and frames since detection; the Kalman-PID's residual (fractions of the view, ln z)
    "tracker_tracking": 1.0, "tracker_coasting": 1.0, "tracker_searching": 1.0, "frames_since_detection": 1.0,
    "prior_pitch_over_hfov": 10.0, "prior_yaw_over_hfov": 10.0, "prior_log_zoom_ratio": 3.0, "prior_tracking": 1.0,
}  # fmt: skip
PREV_ACTION_SCALE = 0.5


def input_scale(layout: PolicyLayout, critic: bool = False) -> tuple[float, ...]:
    return (
        *(OBS_SCALES[name] for name in layout.obs_names),
        *([PREV_ACTION_SCALE] * layout.heads),
        *((1.0,) if critic else ()),
    )


@dataclass(frozen=True)
class PPOConfig:
    """Every hyperparameter of a training run (written into checkpoints and the exported model)."""

    seed: int = 0
    total_steps: int = 4_000_000  # environment steps
    num_envs: int = 512
    rollout_steps: int = 128  # steps per environment per iteration
    segment_len: int = 32  # truncated-BPTT length
    minibatch_segments: int = 256  # the paper's minibatch 256, counted in segments (chunks)
    epochs: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    lr_actor: float = 1e-4
    lr_critic: float = 2e-4
    lr_final_fraction: float = 1.0  # learning rates decay linearly to this fraction of their start (1: constant)
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    hidden: int = 64
    layers: int = 1
    layout: str = PAPER.name  # kurl_msgs.layout.LAYOUTS: what the policy observes and how its actions act
    roll_hold_logit: float = 0.0  # initial logit of the roll head's "hold" level (ActorCritic); 0: uniform
    hold_logit: float | tuple[float, ...] = 0.0  # initial logit of every head's "hold" level (or one per head): a
    # residual policy starts at its prior
    torch_threads: int = 1  # deviation from 2: see the module docstring
    checkpoint_every: int = 10  # iterations

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


def _critic_obs(obs: torch.Tensor, info: dict[str, Any], prefix: str = "") -> torch.Tensor:
    """[N, 6]: the unmasked observation and the loss flag from the env's info ("true_obs", "lost"); an env that
    does not report them gets the observation itself and no loss.

    With the previous action this is the critic's input [N, 10]. Privileged: the critic is not exported, and with the
    truth it can tell a loss in which the camera keeps the target from one in which it loses it, so the actor's
    actions during losses get low-variance advantages."""
    true_obs = info.get(prefix + "true_obs")
    lost = info.get(prefix + "lost")
    true_obs = obs if true_obs is None else torch.from_numpy(np.asarray(true_obs, dtype=np.float32))
    lost = torch.zeros(obs.shape[0]) if lost is None else torch.from_numpy(np.asarray(lost, dtype=np.float32))
    return torch.cat([true_obs, lost[:, None]], dim=-1)


class BatchedEnv(Protocol):
    """What PPO needs from an environment: the world model's batched, same-step auto-resetting interface.

    info may carry "true_obs" [N, 5] (the observation without a signal loss) and "lost" [N] for the privileged
    critic, and "final_true_obs"/"final_lost" with "final_obs" where episodes ended."""

    num_envs: int

    def reset(self, *, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]: ...

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]: ...


# --------------------------------------------------------------------------------------------------------------
# networks
# --------------------------------------------------------------------------------------------------------------
def block(x: torch.Tensor) -> torch.Tensor:
    """The paper's softplus/tanh block."""
    return torch.tanh(F.softplus(x))


def _init_linear(layer: nn.Linear, std: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.zeros_(layer.bias)
    return layer


class RecurrentNet(nn.Module):
    """Layer 1 (Linear+tanh), layer 2 (GRU+Block), layer 3 (Linear+Block), output layer; sequence-first."""

    def __init__(self, out_dim: int, hidden: int, layers: int, out_std: float, input_scale: tuple[float, ...]) -> None:
        super().__init__()
        self.register_buffer("input_scale", torch.tensor(input_scale, dtype=torch.float32))
        self.encoder = _init_linear(nn.Linear(len(input_scale), hidden), math.sqrt(2.0))
        self.gru = nn.GRU(hidden, hidden, num_layers=layers)
        self.fc = _init_linear(nn.Linear(hidden, hidden), math.sqrt(2.0))
        self.head = _init_linear(nn.Linear(hidden, out_dim), out_std)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [T, B, inputs], h [layers, B, H] → (out [T, B, out_dim], h_out [layers, B, H])."""
        z = torch.tanh(self.encoder(x * self.input_scale))
        y, h = self.gru(z, h)
        y = block(self.fc(block(y)))
        return self.head(y), h


class ActorCritic(nn.Module):
    """The actor (one softmax head per action axis, all from one fused Linear(H, heads·levels)) and the critic, each
    recurrent; the layout fixes their inputs and outputs."""

    def __init__(
        self,
        layout: PolicyLayout = PAPER,
        hidden: int = 64,
        layers: int = 1,
        roll_hold_logit: float = 0.0,
        hold_logit: float | tuple[float, ...] = 0.0,
    ) -> None:
        super().__init__()
        self.layout, self.hidden, self.layers = layout, hidden, layers
        self.heads, self.levels = layout.heads, layout.n_levels
        self.actor = RecurrentNet(
            self.heads * self.levels, hidden, layers, out_std=0.01, input_scale=input_scale(layout)
        )
        self.critic = RecurrentNet(1, hidden, layers, out_std=1.0, input_scale=input_scale(layout, critic=True))
        hold = layout.hold_index
        with torch.no_grad():
            # a residual policy starts at "no residual": at its prior, exploring around it (a logit per head, or one)
            per_head = tuple(hold_logit) if isinstance(hold_logit, tuple | list) else (hold_logit,) * self.heads
            for head, logit in enumerate(per_head):
                if logit:
                    self.actor.head.bias[head * self.levels + hold[head]] = logit
            if roll_hold_logit and "roll" in layout.action_axes:
                # A prior, not a constraint: rolling the image about the optical axis never helps the task (p and the
                # pixel offsets' length do not depend on it), but a near-uniform roll head random-walks the image
                # rotation, which the observation does not show. Start the roll head at "hold".
                roll = layout.action_axes.index("roll")
                self.actor.head.bias[roll * self.levels + hold[roll]] = roll_hold_logit

    def initial_state(self, batch: int) -> torch.Tensor:
        return torch.zeros(self.layers, batch, self.hidden)

    def logits(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [T, B, obs + heads] → (logits [T, B, heads, levels], h_out)."""
        out, h = self.actor(x, h)
        return out.view(*out.shape[:-1], self.heads, self.levels), h

    def value(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [T, B, obs + 1 + heads] (_critic_obs and the previous action) → (value [T, B], h_out)."""
        out, h = self.critic(x, h)
        return out.squeeze(-1), h


def policy_input(obs: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
    """Network input [..., obs + heads] from the observation and the previous action (level index minus the holding
    one: the paper's integers -2..2)."""
    return torch.cat([obs, prev_action], dim=-1)


def sample_gumbel(logits: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Action indices [..., 4] sampled per head by the Gumbel-max trick."""
    u = torch.rand(logits.shape, generator=generator).clamp_(min=1e-10, max=1.0 - 1e-7)
    return torch.argmax(logits - torch.log(-torch.log(u)), dim=-1)


def joint_log_prob(logits: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(log-probability of the four heads' actions together, joint entropy), both [...]."""
    logp_all = F.log_softmax(logits, dim=-1)
    logp = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1).sum(-1)
    entropy = -(logp_all.exp() * logp_all).sum(-1).sum(-1)
    return logp, entropy


# --------------------------------------------------------------------------------------------------------------
# rollouts
# --------------------------------------------------------------------------------------------------------------
@dataclass
class Rollout:
    """One iteration's experience, time-major [T, N, ...]; hidden states are the inputs of each step."""

    obs: torch.Tensor  # [T, N, 5]
    critic_obs: torch.Tensor  # [T, N, 6]: the unmasked observation and the loss flag (_critic_obs)
    prev_action: torch.Tensor  # [T, N, 4] float, the paper's integers
    actions: torch.Tensor  # [T, N, 4] int64 indices 0..4
    logp: torch.Tensor  # [T, N]
    values: torch.Tensor  # [T, N]
    rewards: torch.Tensor  # [T, N] (truncations already bootstrapped)
    dones: torch.Tensor  # [T, N] bool: the episode ended at this step
    episode_start: torch.Tensor  # [T, N] bool: the hidden state was reset before this step
    h_actor: torch.Tensor  # [T, layers, N, H]
    h_critic: torch.Tensor  # [T, layers, N, H]
    last_value: torch.Tensor  # [N] critic value after the last step
    advantages: torch.Tensor | None = None
    returns: torch.Tensor | None = None


def gae(
    rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_value: torch.Tensor, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over [T, N]; `dones` cuts the bootstrap. Returns (advantages, returns)."""
    steps = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    not_done = 1.0 - dones.float()
    running = torch.zeros_like(last_value)
    next_value = last_value
    for t in range(steps - 1, -1, -1):
        delta = rewards[t] + gamma * next_value * not_done[t] - values[t]
        running = delta + gamma * lam * not_done[t] * running
        adv[t] = running
        next_value = values[t]
    return adv, adv + values


def chunk_index(episode_start: np.ndarray, segment_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Cut each environment's [T] steps into chunks of at most `segment_len` that never cross an episode start.

    `episode_start` is [T, N]. A chunk starts at t = 0, at every episode start and every `segment_len` steps after
    one. Returns (index [C, segment_len] into the env-major flattening n·T + t, with -1 as padding; start [C] the
    flat index of each chunk's first step).
    """
    steps, envs = episode_start.shape
    t = np.arange(steps)[None, :]
    marks = episode_start.T.copy()
    marks[:, 0] = True
    last_start = np.maximum.accumulate(np.where(marks, t, 0), axis=1)
    flat = ((t - last_start) % segment_len == 0).reshape(-1)
    chunk_start = np.flatnonzero(flat)
    chunk_id = np.cumsum(flat) - 1
    position = np.arange(steps * envs) - chunk_start[chunk_id]
    index = np.full((chunk_start.size, segment_len), -1, dtype=np.int64)
    index[chunk_id, position] = np.arange(steps * envs)
    return index, chunk_start


@dataclass
class Minibatch:
    """Chunks as [L, B] sequences; `mask` is 0 on padding."""

    x: torch.Tensor  # [L, B, 9]
    x_critic: torch.Tensor  # [L, B, 10]
    h_actor: torch.Tensor  # [layers, B, H] at each chunk's start
    h_critic: torch.Tensor
    actions: torch.Tensor  # [L, B, 4]
    logp: torch.Tensor  # [L, B] at collection
    advantages: torch.Tensor  # normalised
    returns: torch.Tensor
    values: torch.Tensor  # at collection
    mask: torch.Tensor


class ChunkedRollout:
    """A rollout flattened env-major and cut into BPTT chunks (`chunk_index`), ready for minibatches."""

    def __init__(self, ro: Rollout, segment_len: int) -> None:
        assert ro.advantages is not None and ro.returns is not None
        T, n = ro.obs.shape[:2]
        index, chunk_start = chunk_index(ro.episode_start.numpy(), segment_len)
        self.chunks = index.shape[0]
        index_t = torch.from_numpy(index)
        self._mask = (index_t >= 0).float()
        self._index = index_t.clamp(min=0)
        self._start = torch.from_numpy(chunk_start)

        def flat(x: torch.Tensor) -> torch.Tensor:  # [T, N, ...] → [N·T, ...]
            return x.transpose(0, 1).reshape(T * n, *x.shape[2:])

        adv = (ro.advantages - ro.advantages.mean()) / (ro.advantages.std() + 1e-8)
        self._x = flat(policy_input(ro.obs, ro.prev_action))
        self._x_critic = flat(torch.cat([ro.critic_obs, ro.prev_action], dim=-1))
        self._actions, self._logp, self._adv = flat(ro.actions), flat(ro.logp), flat(adv)
        self._returns, self._values = flat(ro.returns), flat(ro.values)
        layers, hidden = ro.h_actor.shape[1], ro.h_actor.shape[3]
        self._h_actor = ro.h_actor.permute(2, 0, 1, 3).reshape(n * T, layers, hidden)
        self._h_critic = ro.h_critic.permute(2, 0, 1, 3).reshape(n * T, layers, hidden)

    def minibatch(self, chunk_ids: np.ndarray) -> Minibatch:
        sel = torch.from_numpy(np.asarray(chunk_ids))
        idx = self._index[sel].T  # [L, B]
        start = self._start[sel]
        return Minibatch(
            x=self._x[idx],
            x_critic=self._x_critic[idx],
            h_actor=self._h_actor[start].transpose(0, 1).contiguous(),
            h_critic=self._h_critic[start].transpose(0, 1).contiguous(),
            actions=self._actions[idx],
            logp=self._logp[idx],
            advantages=self._adv[idx],
            returns=self._returns[idx],
            values=self._values[idx],
            mask=self._mask[sel].T,
        )


def ppo_losses(model: ActorCritic, mb: Minibatch, cfg: PPOConfig) -> dict[str, torch.Tensor]:
    """Clipped surrogate, clipped value loss, entropy and diagnostics over one minibatch (masked means)."""
    logits, _ = model.logits(mb.x, mb.h_actor)
    value, _ = model.value(mb.x_critic, mb.h_critic)
    count = mb.mask.sum()

    def mean(x: torch.Tensor) -> torch.Tensor:
        return (x * mb.mask).sum() / count

    logp, entropy = joint_log_prob(logits, mb.actions)
    log_ratio = logp - mb.logp
    ratio = log_ratio.exp()
    surrogate = torch.min(ratio * mb.advantages, ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip) * mb.advantages)
    # the clipped value loss keeps the critic from chasing one noisy rollout
    v_clipped = mb.values + (value - mb.values).clamp(-cfg.clip, cfg.clip)
    v_loss = torch.max((value - mb.returns) ** 2, (v_clipped - mb.returns) ** 2)
    with torch.no_grad():
        approx_kl = mean((ratio - 1.0) - log_ratio)
        clip_fraction = mean(((ratio - 1.0).abs() > cfg.clip).float())
    return {
        "policy_loss": -mean(surrogate),
        "value_loss": 0.5 * mean(v_loss),
        "entropy": mean(entropy),
        "approx_kl": approx_kl,
        "clip_fraction": clip_fraction,
    }


# --------------------------------------------------------------------------------------------------------------
# the trainer
# --------------------------------------------------------------------------------------------------------------
@dataclass
class IterationStats:
    iteration: int
    steps: int
    wall_s: float
    steps_per_s: float
    reward_mean: float
    episode_return: float
    episode_length: float
    episodes: int
    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_fraction: float
    env: dict[str, float] = field(default_factory=dict)

    def row(self) -> dict[str, float]:
        d = {k: v for k, v in dataclasses.asdict(self).items() if k != "env"}
        d.update({f"env_{k}": v for k, v in self.env.items()})
        return d


ENV_INFO_KEYS = ("p", "visible", "zoom", "cle_px")


class PPO:
    """Recurrent PPO on a batched environment. `train()` runs to `cfg.total_steps`, with checkpoints and logs."""

    def __init__(
        self,
        env: BatchedEnv,
        cfg: PPOConfig,
        out_dir: str | Path | None = None,
        train_config: dict[str, Any] | None = None,
    ) -> None:
        if env.num_envs != cfg.num_envs:
            raise ValueError(f"env has {env.num_envs} environments, PPOConfig.num_envs is {cfg.num_envs}")
        if cfg.rollout_steps % cfg.segment_len:
            raise ValueError("rollout_steps must be a multiple of segment_len")
        torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        self.env, self.cfg = env, cfg
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.train_config = train_config or {}
        self.layout = LAYOUTS[cfg.layout]
        self.model = ActorCritic(self.layout, cfg.hidden, cfg.layers, cfg.roll_hold_logit, cfg.hold_logit)
        self._hold = torch.from_numpy(self.layout.hold_index)
        self.opt_actor = torch.optim.Adam(self.model.actor.parameters(), lr=cfg.lr_actor, eps=1e-5)
        self.opt_critic = torch.optim.Adam(self.model.critic.parameters(), lr=cfg.lr_critic, eps=1e-5)
        self.sample_gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.batch_rng = np.random.default_rng(cfg.seed + 2)
        self.iteration = 0
        self.global_step = 0
        self.history: list[IterationStats] = []
        self._env_seed = cfg.seed + 3
        self._started = False
        n = cfg.num_envs
        self._h_actor = self.model.initial_state(n)
        self._h_critic = self.model.initial_state(n)
        self._prev_action = torch.zeros(n, self.layout.heads)
        self._episode_start = torch.ones(n, dtype=torch.bool)
        self._ep_return = np.zeros(n)
        self._ep_length = np.zeros(n, dtype=np.int64)

    # -- acting --------------------------------------------------------------------------------------------------
    def _start_envs(self) -> None:
        obs, info = self.env.reset(seed=self._env_seed + self.iteration)
        self._obs = torch.from_numpy(np.asarray(obs, dtype=np.float32))
        self._critic_obs = _critic_obs(self._obs, info)
        n = self.cfg.num_envs
        self._h_actor.zero_()
        self._h_critic.zero_()
        self._prev_action.zero_()
        self._episode_start.fill_(True)
        self._ep_return[:] = 0.0
        self._ep_length[:] = 0
        self._started = True
        assert self._obs.shape == (n, self.layout.obs_dim), (
            f"observations {tuple(self._obs.shape)} for {self.layout.name}"
        )

    @torch.no_grad()
    def collect(self) -> tuple[Rollout, dict[str, float]]:
        """Run the policy for `rollout_steps` in every environment."""
        if not self._started:
            self._start_envs()
        cfg, model = self.cfg, self.model
        T, n, layers, hidden = cfg.rollout_steps, cfg.num_envs, cfg.layers, cfg.hidden
        dim, heads = self.layout.obs_dim, self.layout.heads
        ro = Rollout(
            obs=torch.zeros(T, n, dim),
            critic_obs=torch.zeros(T, n, dim + 1),
            prev_action=torch.zeros(T, n, heads),
            actions=torch.zeros(T, n, heads, dtype=torch.int64),
            logp=torch.zeros(T, n),
            values=torch.zeros(T, n),
            rewards=torch.zeros(T, n),
            dones=torch.zeros(T, n, dtype=torch.bool),
            episode_start=torch.zeros(T, n, dtype=torch.bool),
            h_actor=torch.zeros(T, layers, n, hidden),
            h_critic=torch.zeros(T, layers, n, hidden),
            last_value=torch.zeros(n),
        )
        finished_returns: list[float] = []
        finished_lengths: list[int] = []
        info_sums = dict.fromkeys(ENV_INFO_KEYS, 0.0)
        for t in range(T):
            x = policy_input(self._obs, self._prev_action)[None]
            x_critic = torch.cat([self._critic_obs, self._prev_action], dim=-1)[None]
            ro.obs[t], ro.critic_obs[t], ro.prev_action[t] = self._obs, self._critic_obs, self._prev_action
            ro.episode_start[t] = self._episode_start
            ro.h_actor[t], ro.h_critic[t] = self._h_actor, self._h_critic
            logits, self._h_actor = model.logits(x, self._h_actor)
            value, self._h_critic = model.value(x_critic, self._h_critic)
            action = sample_gumbel(logits[0], self.sample_gen)
            ro.actions[t] = action
            ro.logp[t] = joint_log_prob(logits[0], action)[0]
            ro.values[t] = value[0]
            obs, reward, terminated, truncated, info = self.env.step(action.numpy())
            done = np.logical_or(terminated, truncated)
            reward_t = torch.from_numpy(np.asarray(reward, dtype=np.float32))
            prev_action = (action - self._hold).float()
            if truncated.any():  # bootstrap the time limit with V(final observation)
                idx = torch.from_numpy(np.flatnonzero(truncated))
                final_obs = torch.from_numpy(np.asarray(info["final_obs"], dtype=np.float32))
                final = _critic_obs(final_obs, info, prefix="final_")[idx]
                x_final = torch.cat([final, prev_action[idx]], dim=-1)[None]
                v_final, _ = model.value(x_final, self._h_critic[:, idx])
                reward_t[idx] += cfg.gamma * v_final[0]
            ro.rewards[t] = reward_t
            done_t = torch.from_numpy(done)
            ro.dones[t] = done_t
            self._ep_return += reward
            self._ep_length += 1
            if done.any():
                finished_returns.extend(self._ep_return[done].tolist())
                finished_lengths.extend(self._ep_length[done].tolist())
                self._ep_return[done] = 0.0
                self._ep_length[done] = 0
                keep = (~done_t).float()
                self._h_actor *= keep[None, :, None]
                self._h_critic *= keep[None, :, None]
                prev_action *= keep[:, None]
            self._prev_action = prev_action
            self._episode_start = done_t
            self._obs = torch.from_numpy(np.asarray(obs, dtype=np.float32))
            self._critic_obs = _critic_obs(self._obs, info)
            for key in ENV_INFO_KEYS:
                if key in info:
                    info_sums[key] += float(np.mean(info[key]))
        x_critic = torch.cat([self._critic_obs, self._prev_action], dim=-1)[None]
        ro.last_value = model.value(x_critic, self._h_critic)[0][0]
        ro.advantages, ro.returns = gae(ro.rewards, ro.values, ro.dones, ro.last_value, cfg.gamma, cfg.gae_lambda)
        self.global_step += T * n
        stats = {
            "reward_mean": float(ro.rewards.mean()),
            "episode_return": float(np.mean(finished_returns)) if finished_returns else math.nan,
            "episode_length": float(np.mean(finished_lengths)) if finished_lengths else math.nan,
            "episodes": len(finished_returns),
        }
        stats.update({f"env/{k}": v / T for k, v in info_sums.items()})
        return ro, stats

    # -- learning ------------------------------------------------------------------------------------------------
    def _set_learning_rates(self) -> float:
        """Linear decay over the run (by global step) to `lr_final_fraction`; returns the current factor."""
        cfg = self.cfg
        progress = min(1.0, self.global_step / max(cfg.total_steps, 1))
        factor = 1.0 - (1.0 - cfg.lr_final_fraction) * progress
        for opt, lr in ((self.opt_actor, cfg.lr_actor), (self.opt_critic, cfg.lr_critic)):
            for group in opt.param_groups:
                group["lr"] = lr * factor
        return factor

    def update(self, ro: Rollout) -> dict[str, float]:
        """PPO epochs over the rollout's chunks; returns mean losses and diagnostics."""
        cfg, model = self.cfg, self.model
        self._set_learning_rates()
        data = ChunkedRollout(ro, cfg.segment_len)
        totals: dict[str, float] = {}
        batches = 0
        for _ in range(cfg.epochs):
            order = self.batch_rng.permutation(data.chunks)
            for lo in range(0, data.chunks, cfg.minibatch_segments):
                losses = ppo_losses(model, data.minibatch(order[lo : lo + cfg.minibatch_segments]), cfg)
                self.opt_actor.zero_grad(set_to_none=True)
                self.opt_critic.zero_grad(set_to_none=True)
                # actor and critic share no parameters: one backward pass fills both optimisers' gradients
                (losses["policy_loss"] - cfg.entropy_coef * losses["entropy"] + losses["value_loss"]).backward()
                nn.utils.clip_grad_norm_(model.actor.parameters(), cfg.max_grad_norm)
                nn.utils.clip_grad_norm_(model.critic.parameters(), cfg.max_grad_norm)
                self.opt_actor.step()
                self.opt_critic.step()
                for key, value in losses.items():
                    totals[key] = totals.get(key, 0.0) + float(value.detach())
                batches += 1
        return {k: v / max(batches, 1) for k, v in totals.items()}

    @torch.no_grad()
    def evaluate_losses(self, ro: Rollout) -> dict[str, float]:
        """The PPO losses of the current networks on a whole rollout (no update)."""
        data = ChunkedRollout(ro, self.cfg.segment_len)
        return {
            k: float(v) for k, v in ppo_losses(self.model, data.minibatch(np.arange(data.chunks)), self.cfg).items()
        }

    # -- the loop ------------------------------------------------------------------------------------------------
    def train(
        self, progress: bool = True, on_iteration: Callable[[IterationStats], None] | None = None
    ) -> list[IterationStats]:
        """Iterate collect → update until `total_steps`; log to CSV (and TensorBoard if installed), checkpoint."""
        cfg = self.cfg
        per_iter = cfg.num_envs * cfg.rollout_steps
        iterations = max(1, math.ceil(cfg.total_steps / per_iter))
        logger = _Logger(self.out_dir) if self.out_dir is not None else None
        bar = _progress_bar(progress)
        t_start = time.perf_counter() - (self.history[-1].wall_s if self.history else 0.0)
        try:
            task = bar.add_task("PPO", total=iterations, completed=self.iteration, info="") if bar else None
            while self.iteration < iterations:
                t0 = time.perf_counter()
                ro, roll_stats = self.collect()
                losses = self.update(ro)
                self.iteration += 1
                dt = time.perf_counter() - t0
                stats = IterationStats(
                    iteration=self.iteration,
                    steps=self.global_step,
                    wall_s=time.perf_counter() - t_start,
                    steps_per_s=per_iter / dt,
                    reward_mean=roll_stats["reward_mean"],
                    episode_return=roll_stats["episode_return"],
                    episode_length=roll_stats["episode_length"],
                    episodes=roll_stats["episodes"],
                    env={k[4:]: v for k, v in roll_stats.items() if k.startswith("env/")},
                    **losses,
                )
                self.history.append(stats)
                if logger:
                    logger.log(stats)
                if bar is not None and task is not None:
                    bar.update(
                        task,
                        advance=1,
                        info=(
                            f"r {stats.reward_mean:+.4f}  ep {stats.episode_return:+.2f}  p {stats.env.get('p', math.nan):.2f}"
                            f"  z {stats.env.get('zoom', math.nan):.0f}  {stats.steps_per_s / 1e3:.0f}k steps/s"
                        ),
                    )
                if on_iteration:
                    on_iteration(stats)
                if self.out_dir is not None and (
                    self.iteration % cfg.checkpoint_every == 0 or self.iteration == iterations
                ):
                    self.save(self.out_dir / "checkpoint.pt")
        finally:
            if bar is not None:
                bar.stop()
            if logger:
                logger.close()
        return self.history

    # -- checkpoints ---------------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Everything needed to resume (networks, optimisers, counters, RNG states, history) and to export."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {
            "ppo_config": dataclasses.asdict(self.cfg),
            "train_config": self.train_config,
            "model": self.model.state_dict(),
            "opt_actor": self.opt_actor.state_dict(),
            "opt_critic": self.opt_critic.state_dict(),
            "iteration": self.iteration,
            "global_step": self.global_step,
            "sample_gen": self.sample_gen.get_state(),
            "batch_rng": self.batch_rng.bit_generator.state,
            "history": [dataclasses.asdict(h) for h in self.history],
        }
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)  # atomic: a crash never leaves half a checkpoint

    def load(self, path: str | Path) -> None:
        """Resume from `save`. The environments start fresh episodes (seeded by the iteration count)."""
        state = read_checkpoint(path, ("ppo_config", "model", "opt_actor", "opt_critic", "iteration"))
        saved = PPOConfig(**state["ppo_config"])
        for name in ("hidden", "layers", "num_envs"):
            if getattr(saved, name) != getattr(self.cfg, name):
                raise ValueError(
                    f"checkpoint {path} has {name}={getattr(saved, name)}, this run {getattr(self.cfg, name)}"
                )
        self.model.load_state_dict(state["model"])
        self.opt_actor.load_state_dict(state["opt_actor"])
        self.opt_critic.load_state_dict(state["opt_critic"])
        self.iteration = state["iteration"]
        self.global_step = state["global_step"]
        self.sample_gen.set_state(state["sample_gen"])
        self.batch_rng.bit_generator.state = state["batch_rng"]
        self.history = [IterationStats(**h) for h in state["history"]]
        self._started = False


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (missing, unreadable, not a KURL checkpoint, other networks); says why."""


def read_checkpoint(path: str | Path, keys: tuple[str, ...] = ("ppo_config", "model")) -> dict[str, Any]:
    """What a checkpoint file (PPO.save, or a selected iterate's best.pt) holds, with `keys` checked present. Tensors
    and plain values only (weights_only): a file cannot run code when it is read."""
    try:
        state = torch.load(path, weights_only=True)
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint not found: {path}") from exc
    except (
        pickle.UnpicklingError
    ) as exc:  # torch's advice in this message (weights_only=False) is not for a foreign file
        raise CheckpointError(f"cannot read checkpoint {path}: not a PyTorch file of tensors and plain values") from exc
    except Exception as exc:  # torch raises its own and zipfile's errors for damaged files
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"cannot read checkpoint {path}: {reason}") from exc
    missing = [key for key in keys if not isinstance(state, dict) or key not in state]
    if missing:
        raise CheckpointError(f"{path} is not a KURL checkpoint: no {', '.join(missing)}")
    return state


def load_model(path: str | Path) -> tuple[ActorCritic, PPOConfig, dict[str, Any]]:
    """The trained networks of a checkpoint, with its PPO and training configuration; CheckpointError if unusable."""
    state = read_checkpoint(path)
    try:
        cfg = PPOConfig(**state["ppo_config"])
        model = ActorCritic(LAYOUTS[cfg.layout], cfg.hidden, cfg.layers)
        model.load_state_dict(state["model"])
    except (TypeError, KeyError, RuntimeError) as exc:  # another build's configuration, layout or networks
        raise CheckpointError(f"checkpoint {path} does not fit this build: {exc}") from exc
    model.eval()
    return model, cfg, state.get("train_config", {})


# --------------------------------------------------------------------------------------------------------------
# logging
# --------------------------------------------------------------------------------------------------------------
class _Logger:
    """Training curves: CSV always, TensorBoard event files when tensorboard is importable."""

    def __init__(self, out_dir: Path) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        self.path = out_dir / "train_log.csv"
        self._file = None
        self._writer: csv.DictWriter | None = None
        self._tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter  # optional dependency

            self._tb = SummaryWriter(str(out_dir / "tensorboard"))
        except ImportError:
            pass

    def log(self, stats: IterationStats) -> None:
        row = stats.row()
        if self._writer is None:
            new = not self.path.exists()
            self._file = self.path.open("a", newline="")
            self._writer = csv.DictWriter(self._file, fieldnames=list(row))
            if new:
                self._writer.writeheader()
        self._writer.writerow(row)
        self._file.flush()
        if self._tb is not None:
            for key, value in row.items():
                if key not in ("iteration", "steps"):
                    self._tb.add_scalar(key, value, stats.steps)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._tb is not None:
            self._tb.close()


def _progress_bar(enabled: bool):
    if not enabled:
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
    )
    bar.start()
    return bar

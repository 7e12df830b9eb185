"""Recurrent PPO: chunking, GAE, sampling and log-probabilities against hand computations; an update lowers its
loss on a fixed batch; seeded runs are bit-reproducible; checkpoints resume."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest
import torch

from kurl_msgs.config import load_config
from policy_export.ppo import (
    PPO,
    ActorCritic,
    CheckpointError,
    PPOConfig,
    chunk_index,
    gae,
    joint_log_prob,
    load_model,
    sample_gumbel,
)
from policy_export.world_model import WorldModel, training_scenario

CFG = load_config()
TINY = PPOConfig(
    seed=0,
    total_steps=2 * 8 * 32,
    num_envs=8,
    rollout_steps=32,
    segment_len=8,
    minibatch_segments=8,
    epochs=2,
    hidden=16,
    checkpoint_every=1,
)


def make_ppo(cfg: PPOConfig = TINY, out_dir=None, early_termination: bool = True) -> PPO:
    env = WorldModel(
        cfg.num_envs,
        CFG.with_overrides(time={"episode_steps": 40}),
        training_scenario(),
        seed=0,
        early_termination=early_termination,
    )
    return PPO(env, cfg, out_dir=out_dir)


def test_chunk_index_cuts_at_segment_length_and_episode_starts():
    # 2 envs × 7 steps, segments of 4; env 1 starts new episodes at t = 2 and t = 3
    starts = np.zeros((7, 2), dtype=bool)
    starts[2, 1] = starts[3, 1] = True
    index, chunk_start = chunk_index(starts, 4)
    # env-major flat index n·T + t: env 0 → [0..3], [4..6]; env 1 → [7, 8], [9], [10..13] (4 steps after t = 3)
    np.testing.assert_array_equal(
        index, [[0, 1, 2, 3], [4, 5, 6, -1], [7, 8, -1, -1], [9, -1, -1, -1], [10, 11, 12, 13]]
    )
    np.testing.assert_array_equal(chunk_start, [0, 4, 7, 9, 10])


def test_gae_matches_the_recursion_by_hand():
    gamma, lam = 0.9, 0.8
    rewards = torch.tensor([[1.0], [0.0], [2.0]])
    values = torch.tensor([[0.5], [0.2], [0.1]])
    dones = torch.tensor([[False], [True], [False]])
    last = torch.tensor([0.3])
    adv, ret = gae(rewards, values, dones, last, gamma, lam)
    d2 = 2.0 + gamma * 0.3 - 0.1
    d1 = 0.0 - 0.2  # episode ended at t = 1: no bootstrap
    d0 = 1.0 + gamma * 0.2 - 0.5
    want = [d0 + gamma * lam * d1, d1, d2]
    np.testing.assert_allclose(adv[:, 0].numpy(), want, rtol=1e-6)
    np.testing.assert_allclose(ret.numpy(), adv.numpy() + values.numpy(), rtol=1e-6)


def test_joint_log_prob_is_the_sum_over_heads():
    logits = torch.randn(7, 4, 5)
    actions = torch.randint(0, 5, (7, 4))
    logp, entropy = joint_log_prob(logits, actions)
    per_head = torch.log_softmax(logits, -1).gather(-1, actions[..., None])[..., 0]
    torch.testing.assert_close(logp, per_head.sum(-1))
    probs = torch.softmax(logits, -1)
    torch.testing.assert_close(entropy, -(probs * probs.log()).sum(-1).sum(-1))


def test_gumbel_max_samples_the_softmax():
    logits = torch.tensor([[[2.0, 1.0, 0.0, -1.0, -3.0]] * 4])  # one batch row, four heads
    gen = torch.Generator().manual_seed(0)
    draws = torch.stack([sample_gumbel(logits, gen) for _ in range(20000)])  # [S, 1, 4]
    freq = torch.bincount(draws[:, 0, 0], minlength=5).float() / draws.shape[0]
    torch.testing.assert_close(freq, torch.softmax(logits[0, 0], -1), atol=0.015, rtol=0)


def test_actor_heads_and_initial_policy():
    model = ActorCritic(hidden=16)
    x = torch.randn(3, 5, 9)
    logits, h = model.logits(x, model.initial_state(5))
    assert logits.shape == (3, 5, 4, 5) and h.shape == (1, 5, 16)
    value, _ = model.value(torch.randn(3, 5, 10), model.initial_state(5))
    assert value.shape == (3, 5)
    # small policy-head weights: the first policy is close to uniform on every head
    assert torch.softmax(logits, -1).sub(0.2).abs().max() < 0.05


def test_update_lowers_the_loss_on_a_fixed_batch():
    cfg = dataclasses.replace(TINY, epochs=8, lr_actor=1e-3, lr_critic=1e-3)
    ppo = make_ppo(cfg)
    ro, _ = ppo.collect()
    before = ppo.evaluate_losses(ro)
    ppo.update(ro)
    after = ppo.evaluate_losses(ro)
    assert after["policy_loss"] < before["policy_loss"] - 1e-3
    assert after["value_loss"] < before["value_loss"]
    assert after["approx_kl"] > 0  # the policy moved


def test_collect_stores_the_hidden_state_the_update_replays():
    ppo = make_ppo()
    with torch.no_grad():  # a non-trivial recurrent policy, so a replay with the wrong state would show
        for p in ppo.model.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    ro, _ = ppo.collect()
    ro, _ = ppo.collect()  # the second rollout starts mid-episode, from carried hidden states
    losses = ppo.evaluate_losses(ro)
    assert abs(losses["approx_kl"]) < 1e-6  # the replay reproduces every stored log-probability
    assert losses["clip_fraction"] == 0.0


def test_the_critic_sees_through_signal_losses():
    cfg = dataclasses.replace(TINY, rollout_steps=40)
    env = WorldModel(
        cfg.num_envs,
        CFG.with_overrides(time={"episode_steps": 40}),
        dataclasses.replace(training_scenario(), random_loss_prob=1.0, random_loss_start=(3, 10)),
        seed=0,
        early_termination=False,
    )
    ppo = PPO(env, cfg)
    ro, _ = ppo.collect()
    lost = ro.critic_obs[..., 5] > 0.5
    assert lost.any() and (~lost).any()
    torch.testing.assert_close(ro.critic_obs[..., :5][~lost], ro.obs[~lost])  # no loss: the same observation
    assert (ro.obs[..., 4][lost] == 0).all()  # the actor sees nothing ...
    assert ro.critic_obs[..., 4][lost].mean() > 0.5  # ... the critic mostly sees the target still in view


def test_training_is_reproducible_with_a_seed():
    def final_weights(seed: int) -> list[torch.Tensor]:
        ppo = make_ppo(dataclasses.replace(TINY, seed=seed))
        ppo.train(progress=False)
        return [p.detach().clone() for p in ppo.model.parameters()]

    a, b, c = final_weights(0), final_weights(0), final_weights(1)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not all(torch.equal(x, y) for x, y in zip(a, c))


def test_checkpoint_resume_and_training_log(tmp_path):
    ppo = make_ppo(out_dir=tmp_path)
    history = ppo.train(progress=False)
    assert len(history) == 2 and history[-1].steps == TINY.total_steps
    rows = list(csv.DictReader((tmp_path / "train_log.csv").open()))
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    assert {"reward_mean", "steps_per_s", "policy_loss", "env_p", "env_zoom"} <= set(rows[0])

    longer = dataclasses.replace(TINY, total_steps=3 * 8 * 32)
    resumed = make_ppo(longer, out_dir=tmp_path)
    resumed.load(tmp_path / "checkpoint.pt")
    assert resumed.iteration == 2 and resumed.global_step == TINY.total_steps
    for p, q in zip(resumed.model.parameters(), ppo.model.parameters()):
        assert torch.equal(p, q)
    resumed.train(progress=False)
    assert resumed.iteration == 3
    assert [int(r["iteration"]) for r in csv.DictReader((tmp_path / "train_log.csv").open())] == [1, 2, 3]
    model, cfg, _ = load_model(tmp_path / "checkpoint.pt")
    assert cfg == longer and model.hidden == 16


def test_resume_refuses_another_network_shape(tmp_path):
    ppo = make_ppo(out_dir=tmp_path)
    ppo.train(progress=False)
    other = make_ppo(dataclasses.replace(TINY, hidden=8))
    with pytest.raises(ValueError, match="hidden"):
        other.load(tmp_path / "checkpoint.pt")


def test_an_unusable_checkpoint_is_refused_with_the_reason(tmp_path):
    ppo = make_ppo(out_dir=tmp_path)
    ppo.train(progress=False)
    good = (tmp_path / "checkpoint.pt").read_bytes()
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    (tmp_path / "cut.pt").write_bytes(good[: len(good) // 2])
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    state["ppo_config"]["layout"] = "kurl-from-the-future-v9"
    torch.save(state, tmp_path / "future.pt")
    cases = {
        "missing.pt": "checkpoint not found",
        "text.pt": "not a PyTorch file",
        "cut.pt": "cannot read checkpoint",
        "foreign.pt": "not a KURL checkpoint: no ppo_config, model",
        "future.pt": "does not fit this build",
    }
    for name, reason in cases.items():
        with pytest.raises(CheckpointError, match=reason):
            load_model(tmp_path / name)
    with pytest.raises(CheckpointError, match="not a PyTorch file"):
        make_ppo().load(tmp_path / "text.pt")
    from policy_export.export import main as export_main

    assert export_main(["--checkpoint", str(tmp_path / "cut.pt"), "--out", str(tmp_path / "x.onnx")]) == 2
    assert not (tmp_path / "x.onnx").exists()


def test_time_limit_is_bootstrapped_with_the_value_of_the_final_observation():
    cfg = dataclasses.replace(TINY, rollout_steps=48, segment_len=8)
    ppo = make_ppo(cfg, early_termination=False)  # episodes of 40 steps: every env truncates at t = 39
    ro, _ = ppo.collect()
    assert ro.dones[39].all() and not ro.dones[:39].any()
    assert ro.episode_start[40].all() and ro.episode_start[0].all()
    assert ro.rewards[:39].abs().max() <= 0.1 + 1e-6  # the paper's reward: |r| <= 0.1
    # with the critic's bootstrap added the truncation step stands out
    with torch.no_grad():
        ppo.model.critic.head.bias.fill_(5.0)
    ro, _ = ppo.collect()
    truncated_at = torch.nonzero(ro.dones[:, 0])[:, 0]
    assert (ro.rewards[truncated_at, 0] > 1.0).all()  # r + γ·V(final) with V ≈ 5

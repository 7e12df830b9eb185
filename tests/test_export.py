"""ONNX export: the contract's inputs, outputs and metadata, single-step parity, a 400-step closed loop with
identical actions in torch and ONNX Runtime, and the onboard controller accepting the file."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from firmware_sim.controllers.onnx_policy import open_session
from kurl_msgs.config import load_config
from kurl_msgs.layout import (
    ONNX_INPUT_HIDDEN,
    ONNX_INPUT_OBS,
    ONNX_INPUT_PREV_ACTION,
    ONNX_META_KEYS,
    ONNX_OUTPUT_HIDDEN,
    ONNX_OUTPUT_LOGITS,
)
from policy_export.export import (
    closed_loop_parity,
    export_policy,
    main,
    single_step_parity,
    to_onnx,
    weights_sha256,
)
from policy_export.ppo import ActorCritic
from policy_export.validation import EvalResult, disjoint_from_evaluation, selection_score

CFG = load_config()


def trained_looking_model(seed: int = 0, hidden: int = 24) -> ActorCritic:
    """A network with weights far from the near-uniform initial policy, so parity is tested on real decisions."""
    torch.manual_seed(seed)
    model = ActorCritic(hidden=hidden)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.4)
    return model.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "policy.onnx"
    model = trained_looking_model()
    report = export_policy(model, path, CFG, {"ppo": {"hidden": 24}, "note": "test"})
    return model, path, report


def test_export_writes_one_self_contained_file(exported):
    _, path, report = exported
    assert path.is_file()
    assert not list(path.parent.glob("*.data"))  # weights embedded, no sidecar
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    assert [i.name for i in proto.graph.input] == [ONNX_INPUT_OBS, ONNX_INPUT_PREV_ACTION, ONNX_INPUT_HIDDEN]
    assert [o.name for o in proto.graph.output] == [ONNX_OUTPUT_LOGITS, ONNX_OUTPUT_HIDDEN]
    assert "GRU" in {n.op_type for n in proto.graph.node}  # one native recurrent op with explicit state
    assert report.ok and report.closed_loop_steps == 400


def test_metadata_has_every_contract_key(exported):
    _, path, _ = exported
    proto = onnx.load(str(path))
    meta = {p.key: p.value for p in proto.metadata_props}
    assert set(ONNX_META_KEYS) <= set(meta)
    assert meta["policy_layout"] == "kurl-paper-v1"
    assert meta["obs_names"] == "x_over_w,y_over_h,zoom_over_zmax,area_over_wh,visible"
    assert meta["action_axes"] == "pitch,yaw,roll,zoom"
    assert float(meta["alpha"]) == 50.0 and float(meta["beta"]) == 5.0
    assert float(meta["zoom_max"]) == 400.0 and float(meta["control_period_s"]) == 0.1
    assert json.loads(meta["train_config"])["note"] == "test"
    assert meta["weights_sha256"] == weights_sha256(proto) and len(meta["weights_sha256"]) == 64
    assert meta["source_revision"]


def test_weights_hash_changes_with_the_weights():
    a = to_onnx(trained_looking_model(0), CFG, {})
    b = to_onnx(trained_looking_model(1), CFG, {})
    assert weights_sha256(a) != weights_sha256(b)
    assert weights_sha256(a) == weights_sha256(to_onnx(trained_looking_model(0), CFG, {}))


def test_single_step_parity_and_dynamic_batch(exported):
    model, path, _ = exported
    sess = open_session(path)
    for batch in (1, 3, 64):
        d_logits, d_hidden = single_step_parity(model, sess, batch=batch, seed=batch)
        assert d_logits < 1e-4 and d_hidden < 1e-4


def test_closed_loop_400_steps_choose_identical_actions(exported):
    model, path, _ = exported
    sess = open_session(path)
    assert closed_loop_parity(model, sess, CFG, episodes=3, steps=400, seed=3).mismatches == 0


def test_closed_loop_parity_detects_a_different_policy(exported):
    _, path, _ = exported
    other = trained_looking_model(seed=5)
    assert closed_loop_parity(other, open_session(path), CFG, episodes=2, steps=50).mismatches > 0


def test_the_onboard_controller_accepts_the_export(exported):
    from firmware_sim.controllers.onnx_policy import OnnxPolicyController

    _, path, _ = exported
    controller = OnnxPolicyController(CFG, path)
    assert controller.hidden_shape == (1, 1, 24)
    assert controller.metadata["policy_layout"] == "kurl-paper-v1"


def test_export_cli_from_a_checkpoint(tmp_path, capsys):
    from policy_export.ppo import PPOConfig

    model = trained_looking_model(hidden=16)
    cfg = PPOConfig(hidden=16)
    ckpt = tmp_path / "checkpoint.pt"
    torch.save(
        {"ppo_config": json.loads(cfg.to_json()), "train_config": {"use_srm": True}, "model": model.state_dict()}, ckpt
    )
    out = tmp_path / "out.onnx"
    assert main(["--checkpoint", str(ckpt), "--out", str(out)]) == 0
    assert "0 action mismatches" in capsys.readouterr().out
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    train_config = json.loads(meta["train_config"])
    assert train_config["ppo"]["hidden"] == 16 and train_config["use_srm"] is True
    np.testing.assert_equal(len(meta["weights_sha256"]), 64)


def test_tiny_training_chain_end_to_end(tmp_path, capsys):
    from firmware_sim.controllers.onnx_policy import OnnxPolicyController
    from policy_export.train import PRESETS, Chain

    results = Chain(PRESETS["tiny"], tmp_path, seed=0, resume=False, progress=False).run()
    for name in (
        "srm.npz",
        "correction.npz",
        "detection.npz",
        "kurl_policy.onnx",
        "kurl_nosrm.onnx",
        "kurl_plus.onnx",
        "checkpoints/train_report.json",
        "checkpoints/kurl/checkpoint.pt",
        "checkpoints/kurl/train_log.csv",
        "checkpoints/nosrm/checkpoint.pt",
        "checkpoints/kurl_plus/best.pt",
    ):
        assert (tmp_path / name).is_file(), name
    assert set(results) == {"kurl", "kurl_nosrm", "kurl_plus"}
    for result in results.values():
        assert 0.0 <= result.ro_percent <= 100.0 and result.infov + result.outfov == result.episodes
        assert len(result.p_by_step) == 160
    report = json.loads((tmp_path / "checkpoints/train_report.json").read_text())
    assert {"srm", "correction", "detection"} <= set(report["metrics"])
    detection = report["metrics"]["detection"]
    assert {"constant", "zoom alone", "chosen"} <= set(detection["holdout"])
    assert [r["zoom"] for r in detection["rate_against_zoom"]][:2] == [10.0, 15.0]
    assert [(c["motion"], c["disturbance"]) for c in detection["closed_loop"]] == [
        ("random", "none"),
        ("random", "uav"),
    ]
    assert all(c["frames"] > 0 and 0.0 <= c["predicted"] <= 1.0 for c in detection["closed_loop"])
    assert report["metrics"]["srm"]["n_train"] + report["metrics"]["srm"]["n_holdout"] == 400
    kurl = {p.key: p.value for p in onnx.load(str(tmp_path / "kurl_policy.onnx")).metadata_props}
    nosrm = {p.key: p.value for p in onnx.load(str(tmp_path / "kurl_nosrm.onnx")).metadata_props}
    assert json.loads(kurl["train_config"])["use_srm"] is True
    assert json.loads(kurl["train_config"])["detection_model"] is True
    assert json.loads(nosrm["train_config"])["use_srm"] is False
    plus = {p.key: p.value for p in onnx.load(str(tmp_path / "kurl_plus.onnx")).metadata_props}
    assert plus["policy_layout"] == "kurl_plus-kalman-residual-v1"
    for meta in (kurl, nosrm, plus):  # trained and selected on seeds no evaluation protocol draws from
        config = json.loads(meta["train_config"])
        assert disjoint_from_evaluation([config["env_seed"], config["validation_seed"]])
    cfg160 = load_config().with_overrides(time={"episode_steps": 160})
    OnnxPolicyController(cfg160, tmp_path / "kurl_policy.onnx")
    assert OnnxPolicyController(cfg160, tmp_path / "kurl_plus.onnx").layout.prior == "kalman"
    # `just export` re-exports the selected actor from best.pt
    assert (
        main(["--checkpoint", str(tmp_path / "checkpoints/kurl/best.pt"), "--out", str(tmp_path / "again.onnx")]) == 0
    )
    again = {p.key: p.value for p in onnx.load(str(tmp_path / "again.onnx")).metadata_props}
    assert again["weights_sha256"] == kurl["weights_sha256"]

    # --resume reuses the finished stages and the finished PPO runs: nothing is trained again
    # (a damaged artefact, here a correction model cut short, is said and built again: the same bytes, same seed)
    log = (tmp_path / "checkpoints/kurl/train_log.csv").read_text()
    srm_bytes, correction_bytes = (tmp_path / "srm.npz").read_bytes(), (tmp_path / "correction.npz").read_bytes()
    (tmp_path / "correction.npz").write_bytes(correction_bytes[:100])
    Chain(PRESETS["tiny"], tmp_path, seed=0, resume=True, progress=False).run()
    assert (tmp_path / "checkpoints/kurl/train_log.csv").read_text() == log
    assert (tmp_path / "srm.npz").read_bytes() == srm_bytes
    assert (tmp_path / "correction.npz").read_bytes() == correction_bytes
    assert f"[correction] {tmp_path / 'correction.npz'} cannot be loaded" in capsys.readouterr().err


def test_selection_score_weighs_recognition_against_lost_frames():
    # in percent of frames each: half a point more of mean p outweighs a tenth of a point more lost frames, and the
    # score adds up its terms as its docstring says (Ro 2 + lost 0.5 + unrecognised 2 + step 10 / 20)
    def result(lost: float, p_mean: float) -> EvalResult:
        return EvalResult(episodes=10, ro_percent=2.0, infov=9, outfov=1, zoom_at_loss=300.0, lost_frames_percent=lost,
                          cle_px_median=3.0, cle_px_p90=9.0, p_mean=p_mean, p_start=0.5, p_step_reaching_0_9=10,
                          p_by_step=[0.5] * 10 + [0.99] * 390, zoom_by_step=[300.0] * 400)  # fmt: skip

    prior, learner = result(lost=0.5, p_mean=0.98), result(lost=0.6, p_mean=0.985)
    assert selection_score(prior) == pytest.approx(2.0 + 0.5 + 2.0 + 0.5)
    assert selection_score(learner) < selection_score(prior)


def test_seed_selection_scores_every_seed_on_the_same_episodes(tmp_path):
    # the same policy trained as two seeds must score the same: each run's own validation seeds differ (their
    # scores picked a seed by its episodes), the selection's do not
    from kurl_msgs.layout import KALMAN_RESIDUAL, PAPER
    from policy_export.train import PRESETS, Chain
    from tests.onnx_fixtures import build_gru_policy

    cfg = load_config()
    chain = Chain(PRESETS["tiny"], tmp_path, seed=0, seeds=2, progress=False)
    done = []
    for run, layout, seed_scores in (("kurl", PAPER, (9.0, 1.0)), ("kurl_plus", KALMAN_RESIDUAL, (1.0, 9.0))):
        for seed, own_score in enumerate(seed_scores):
            path = build_gru_policy(tmp_path / f"{run}{seed}.onnx", cfg, layout=layout, seed=3).path
            done.append({"run": run, "seed": seed, "onnx": str(path), "selection_score": own_score})
    picked = chain.select_seeds(done, None, None, None)
    for run in ("kurl", "kurl_plus"):
        scores = picked[run]["scores"]
        assert scores["0"] == scores["1"], scores  # one policy, one score
        assert picked[run]["seed"] == 0  # a tie goes to the first seed, whatever the runs' own validation said
    assert picked["kurl"]["own_validation_scores"] == {"0": 9.0, "1": 1.0}  # kept beside, for the record

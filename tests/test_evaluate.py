"""`just eval` (policy_export.evaluation) and its report (policy_export.report).

The end-to-end test runs the `--quick --episodes 2` path on two protocols in both backends, with torch-free fixture
policies standing in for the trained ones, and then reruns it from the cache. The unit tests check the world-model
adapter against the geometry, the classical controllers in the world model, the statistics and the cache.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kurl_msgs.config import load_config
from kurl_msgs.layout import KALMAN_RESIDUAL
from kurl_msgs.paths import REPO_ROOT
from kurl_msgs.wire import CameraState, UavState
from policy_export.evaluation import jobs, protocols, stats, training_speed
from policy_export.evaluation import world_model_backend as wmb
from policy_export.evaluation.model_files import ModelFiles
from policy_export.evaluation.records import EpisodeRecords
from policy_export.evaluation.results import build_results
from policy_export.report.figures import binned_curve
from sim_bridge.metrics import first_step_reaching
from sim_bridge.vec_env import SimulatorVecEnv
from tests.onnx_fixtures import build_gru_policy


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def policies(tmp_path_factory, cfg) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("policies")
    hold = np.zeros((4, 5))
    hold[:, 2] = 4.0  # pins every head at the paper's 0: a camera that never moves
    no_residual = np.zeros((3, 5))
    no_residual[:, 2] = 4.0  # every residual at 0: the Kalman-PID's own command
    return {
        "kurl": build_gru_policy(root / "kurl.onnx", cfg, seed=1).path,
        "kurl_nosrm": build_gru_policy(root / "hold.onnx", cfg, weight_scale=0.05, logit_bias=hold).path,
        "kurl_plus": build_gru_policy(
            root / "plus.onnx", cfg, weight_scale=0.05, logit_bias=no_residual, layout=KALMAN_RESIDUAL
        ).path,
    }


# -- the world-model backend ----------------------------------------------------------------------------------------
def test_pointing_error_is_zero_when_aimed_and_matches_the_image_offset(cfg):
    from policy_export.world_model import WorldModel, evaluation_scenario

    wm = WorldModel(4, cfg, evaluation_scenario("random", "none"), early_termination=False, seed=3)
    wm.reset()
    # the start state aims at the vehicle, as the simulator's
    assert np.all(wmb.world_model_pointing_error(wm) < 1e-3)
    wm.gimbal[:, 1] += 0.5  # half a degree of yaw error, at a depression of ~11.5°
    error = wmb.world_model_pointing_error(wm)
    assert np.allclose(error, 0.5 * np.cos(np.radians(wm.gimbal[:, 0])), rtol=0.02)


def test_messages_carry_the_tracker_report_and_withhold_it_during_a_loss(cfg):
    from policy_export.world_model import WorldModel, evaluation_scenario

    wm = WorldModel(
        3, cfg, evaluation_scenario("random", "none", loss_start=2, loss_steps=2), early_termination=False, seed=1
    )
    obs, info = wm.reset()
    hold = np.full((3, 4), wmb.HOLD_ACTION)
    for step in range(4):
        cameras, uavs = wmb.world_model_messages(wm, obs, info, step)
        for i, (c, u) in enumerate(zip(map(CameraState.decode, cameras), map(UavState.decode, uavs))):
            assert c.step_id == step and c.episode_start == (step == 0)
            assert c.zoom == pytest.approx(wm.gimbal[i, 3], rel=1e-6)
            assert u.alt_agl_m == pytest.approx(-wm.uav_pos[i, 2], abs=1e-3)
            assert np.hypot(u.vn_mps, u.ve_mps) == pytest.approx(wm.fleet.airspeed_mps[i], rel=1e-3)
            if step < 2:
                assert c.target_valid
                assert np.hypot(c.target_x_px, c.target_y_px) == pytest.approx(info["cle_px"][i], abs=1e-2)
            else:
                assert not c.target_valid and c.target_x_px == 0.0 and c.target_area_px == 0.0
        obs, _, _, _, info = wm.step(hold)


def test_classical_controllers_fly_the_world_model_through_the_firmware_loop(cfg):
    protocol = protocols.Protocol("stability/rectilinear/none", "stability", "rectilinear", "none")
    models = ModelFiles({}, None, None)
    pid = wmb.run_world_model("pid", protocol, 3, cfg, models, steps=80)
    kalman = wmb.run_world_model("kalman", protocol, 3, cfg, models, steps=80)
    assert pid.tracked.shape == (3, 80)
    # PID keeps the target centred at a fixed 50x; Kalman-PID zooms in as its track settles
    assert pid.tracked.all() and np.allclose(pid.zoom, cfg.camera.zoom_start)
    assert np.median(pid.pointing_error_deg[:, 20:]) < 0.05
    assert kalman.tracked.all() and np.all(kalman.zoom[:, -1] > 300)


def test_plant_gimbal_lags_the_setpoint(cfg):
    gimbal = wmb.PlantGimbal(1, cfg)
    gimbal.reset(np.array([[-10.0, 0.0, 0.0, 50.0]]))
    gimbal.setpoint = np.array([[-10.0, 1.0, 0.0, 50.0]])
    after = gimbal(gimbal.plant.state, np.zeros((1, 4), int))
    # first-order lag, τ = 0.06 s over a 0.1 s period: ~81 % of the step
    assert 0.7 < after[0, 1] < 0.9


def test_a_policy_that_holds_never_moves_the_camera(cfg, policies):
    protocol = protocols.ROBUSTNESS[0]
    models = ModelFiles(policies, None, None)
    held = wmb.run_world_model("kurl_nosrm", protocol, 2, cfg, models, steps=60)
    assert np.allclose(held.zoom, cfg.camera.zoom_start)


# -- statistics ------------------------------------------------------------------------------------------------------
def test_paired_wilcoxon_ties_shifts_and_missing_pairs():
    tied = stats.paired_wilcoxon([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], lower_is_better=True)
    assert tied["p_value"] == 1.0 and tied["kurl_better"] is None
    rng = np.random.default_rng(0)
    other = rng.uniform(5, 10, 30).tolist()
    kurl = [x - 1.0 + rng.normal(0, 0.1) for x in other]
    lower = stats.paired_wilcoxon(kurl, other, lower_is_better=True)
    assert lower["p_value"] < 1e-4 and lower["kurl_better"] is True and lower["n"] == 30
    assert stats.paired_wilcoxon(kurl, other, lower_is_better=False)["kurl_better"] is False
    gaps = stats.paired_wilcoxon([None, 1.0, 2.0], [3.0, None, 2.5], lower_is_better=True)
    assert gaps["n"] == 1
    assert stats.paired_wilcoxon([None], [None], lower_is_better=True)["p_value"] is None


def test_paired_wilcoxon_direction_is_the_rank_sums_not_the_mean():
    # 9 episodes a little better (+0.01 .. +0.09 of mean p), one collapse (-0.75): the mean says worse, the ranks
    # (1..9 against 10: W+ = 45, W- = 10) say better, and the p-value is the evidence for that side
    other = [0.9] * 10
    kurl = [0.9 + 0.01 * k for k in range(1, 10)] + [0.15]
    test = stats.paired_wilcoxon(kurl, other, lower_is_better=False)
    assert test["mean_diff"] == pytest.approx((0.45 - 0.75) / 10)
    assert (test["rank_sum_positive"], test["rank_sum_negative"]) == (45.0, 10.0)
    assert test["kurl_better"] is True
    assert test["p_value"] == pytest.approx(0.083984375)  # exact: P(min(W+, W-) <= 10) for n = 10, two-sided
    # the same pairs where lower is better: worse, by the same ranks
    assert stats.paired_wilcoxon(kurl, other, lower_is_better=True)["kurl_better"] is False
    # zero differences are left out of the ranks, as the test leaves them out; equal sums: no side
    even = stats.paired_wilcoxon([1.0, 3.0, 2.0, 5.0], [1.0, 2.0, 3.0, 5.0], lower_is_better=True)
    assert (even["rank_sum_positive"], even["rank_sum_negative"], even["kurl_better"]) == (1.5, 1.5, None)


def test_sim_to_sim_gap_is_relative_with_a_floor():
    assert stats.sim_to_sim_gap(0.9, 1.0)["rel"] == pytest.approx(0.1)
    assert stats.sim_to_sim_gap(0.0, 0.1, floor=1.0)["rel"] == pytest.approx(0.1)
    assert stats.sim_to_sim_gap(None, 1.0)["rel"] is None


def test_box_stats_and_curves():
    box = stats.box_stats(np.arange(101.0))
    assert (box["whislo"], box["q1"], box["med"], box["q3"], box["whishi"]) == (5, 25, 50, 75, 95)
    assert stats.box_stats(np.array([np.nan])) is None
    assert first_step_reaching([0.1, 0.5, 0.95, 0.99]) == 2
    assert first_step_reaching([0.1, 0.5]) is None
    centre, mean, std = binned_curve([{"wall_s": t, "reward_mean": -t} for t in np.linspace(0.1, 10, 50)], bins=5)
    assert len(centre) == 5 and np.all(np.diff(mean) < 0) and np.all(std > 0)


# -- plan and cache --------------------------------------------------------------------------------------------------
def test_plan_counts():
    full = protocols.make_plan()
    assert len(full.protocols) == 12 + len(protocols.ROBUSTNESS) + len(protocols.WITH_DISTRACTORS)
    paper = protocols.ROBUSTNESS[0]
    assert full.episodes_for("world_model", paper) == 50 and full.episodes_for("full_sim", paper) == 50
    assert full.episodes_for("world_model", full.protocols[0]) == 30
    assert full.episodes_for("full_sim", full.protocols[0]) == 30  # the paper's 30 per stability scenario
    assert full.episodes_for("full_sim", protocols.ROBUSTNESS[1]) == 30  # an extension
    # with 3 other vehicles: the stability scenario's 30, the paper's loss protocol's 50
    assert [full.episodes_for("full_sim", p) for p in protocols.WITH_DISTRACTORS] == [30, 50]
    assert [p.distractors for p in protocols.WITH_DISTRACTORS] == [3, 3]
    assert full.limit and full.seeds and full.ablations
    quick = protocols.make_plan(quick=True, episodes=2)
    assert {p.name for p in quick.protocols} == set(protocols.QUICK_PROTOCOLS)  # no distractor protocol
    assert set(quick.episodes.values()) == {2}
    with pytest.raises(ValueError):
        protocols.make_plan(methods=["aot"])


def test_protocols_are_selected_by_whole_name_components():
    def names(*prefixes: str) -> list[str]:
        return [p.name for p in protocols.make_plan(protocol_prefixes=prefixes).protocols]

    assert names("loss/paper") == ["loss/paper"]
    assert names("loss/paper+3vehicles") == ["loss/paper+3vehicles"]
    assert len(names("loss/")) == len(names("loss")) == 5
    assert names("stability/random") == [f"stability/random/{d}" for d in ("none", "vehicle", "uav", "both")] + [
        "stability/random/none+3vehicles"]  # fmt: skip
    with pytest.raises(ValueError):
        names("loss/pap")


def test_cache_reuses_only_an_identical_specification(tmp_path, cfg):
    plan = protocols.make_plan(episodes=2, methods=["pid"], backends=["world_model"], protocol_prefixes=["loss/paper"],
                               limit=False)  # fmt: skip
    models = ModelFiles({}, None, None)
    (job,), _ = jobs.make_jobs(plan, cfg, models)
    records = EpisodeRecords(
        np.arange(2),
        np.ones((2, 5), bool),
        np.ones((2, 5), bool),
        np.zeros((2, 5)),
        np.zeros((2, 5)),
        np.full((2, 5), 50.0),
        np.zeros((2, 5)),
        wall_s=1.0,
    )
    jobs.store(job, tmp_path, records)
    assert jobs.cached(job, tmp_path) is not None
    (other,), _ = jobs.make_jobs(
        protocols.make_plan(
            episodes=3, methods=["pid"], backends=["world_model"], protocol_prefixes=["loss/paper"], limit=False
        ),
        cfg,
        models,
    )
    assert other.path(tmp_path) == job.path(tmp_path) and jobs.cached(other, tmp_path) is None


def test_a_full_simulator_job_splits_into_runs_of_consecutive_episodes(cfg):
    from policy_export.evaluation.model_files import RunInputs

    plan = protocols.make_plan(episodes=5, methods=["pid"], protocol_prefixes=["loss/paper"], limit=False)
    wm_job, fs_job = jobs.make_jobs(plan, cfg, ModelFiles({}, None, None))[0]
    inputs = RunInputs(b"")
    whole = jobs.job_tasks(fs_job, inputs)
    assert [(t.label, t.args[2:4]) for t in whole] == [(fs_job.label, (0, 5))]
    split = jobs.job_tasks(fs_job, inputs, hil_per_cpu=2, episodes_per_task=2)
    assert [t.args[2:4] for t in split] == [(0, 2), (2, 2), (4, 1)]  # (first episode, episodes)
    assert all(t.cpus == 0.5 for t in split) and len({t.label for t in split}) == 3
    assert sum(t.cost for t in split) == pytest.approx(whole[0].cost)
    # a world-model job is one batch whatever the split: its episodes share one seed
    assert len(jobs.job_tasks(wm_job, inputs, episodes_per_task=2)) == 1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--episodes-per-task", "0"], "--episodes-per-task must be >= 1"),
        (["--hil-per-cpu", "0"], "--hil-per-cpu must be > 0"),
        (["--ray-address", "127.0.0.1:6379", "--workers", "2"], "a Ray cluster has its nodes' CPUs"),
        (["--ray", "--workers", "1.5"], "a whole number of CPUs"),
        (["--models-dir", "/nonexistent/models"], "is not a folder"),
    ],
)
def test_bad_pool_arguments_are_refused_before_anything_runs(argv, message, capsys):
    from policy_export.evaluation.__main__ import main

    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_damaged_model_files_are_refused_before_anything_runs(tmp_path, capsys):
    from policy_export.evaluation.__main__ import main

    models = tmp_path / "models"
    models.mkdir()
    (models / "srm.npz").write_bytes(b"PK\x03\x04" + bytes(200))  # a zip's start, and nothing after it
    (models / "kurl_plus.onnx").write_bytes(b"not a model")
    cache = tmp_path / "cache"
    argv = ["--quick", "--models-dir", str(models), "--cache", str(cache), "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"eval: {models / 'srm.npz'}: cannot be loaded (" in err
    assert f"eval: kurl_plus: cannot load policy {models / 'kurl_plus.onnx'}" in err
    assert not cache.exists() and not (tmp_path / "out").exists()


def test_simulator_vec_env_resets_finished_episodes_in_the_same_step(tmp_path, cfg):
    short = cfg.with_overrides(time={"episode_steps": 3})
    env = SimulatorVecEnv(2, short, work_dir=tmp_path, seed=0)
    try:
        obs, info = env.reset(seed=0)
        assert obs.shape == (2, 5) and np.all(info["p"] >= 0)
        hold = np.full((2, 4), wmb.HOLD_ACTION)
        for _ in range(2):
            _, _, terminated, truncated, info = env.step(hold)
            assert not (terminated | truncated).any()
        obs, reward, terminated, truncated, info = env.step(hold)
        assert truncated.all() and info["_final_obs"].all() and reward.shape == (2,)
        assert all(e.sim.truth.step == 0 for e in env.envs)  # already the next episode's first frame
    finally:
        env.close()


# -- end to end ------------------------------------------------------------------------------------------------------
def run_eval(argv: list[str]) -> subprocess.CompletedProcess:
    """`just eval` itself: the entry point in a process of its own."""
    return subprocess.run([sys.executable, "-m", "policy_export.evaluation", *argv], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=280)  # fmt: skip


@pytest.fixture()
def models_dir(tmp_path, cfg, policies) -> Path:
    """A models folder as `just train --seeds 2 --ablations` leaves it: seed 0 selected (its kurl_plus is the committed
    one's copy), seed 1 another policy, one ablation."""
    folder = tmp_path / "models"
    for seed in (0, 1):
        (folder / "seeds" / f"seed{seed}").mkdir(parents=True)
    shutil.copyfile(policies["kurl_plus"], folder / "seeds" / "seed0" / "kurl_plus.onnx")
    small = np.zeros((3, 5))
    small[:, 2] = 1.0  # a weaker pull to zero residuals: this one moves the camera off Kalman-PID's command
    build_gru_policy(folder / "seeds" / "seed1" / "kurl_plus.onnx", cfg, weight_scale=0.5, seed=7, logit_bias=small,
                     layout=KALMAN_RESIDUAL)  # fmt: skip
    (folder / "ablations").mkdir()
    build_gru_policy(folder / "ablations" / "kurl_plus-no_srm.onnx", cfg, weight_scale=0.5, seed=8, logit_bias=small,
                     layout=KALMAN_RESIDUAL)  # fmt: skip
    selection = {"kurl_plus": {"seed": 0, "rule": "lowest selection score on the validation seeds",
                               "scores": {"0": 1.0, "1": 2.0}}}  # fmt: skip
    (folder / "seeds" / "selection.json").write_text(json.dumps(selection))
    return folder


def test_quick_eval_runs_both_backends_reports_and_resumes(tmp_path, policies, models_dir):
    cache, out = tmp_path / "cache", tmp_path / "report"
    argv = [
        "--quick",
        "--episodes",
        "2",
        "--protocols",
        "loss/paper",
        "--train-budget",
        "0",  # test_training_speed_curves_and_figure covers it, without two more spawned processes
        "--hil-per-cpu",
        "4",  # every full-simulator run at once
        "--cache",
        str(cache),
        "--out",
        str(out),
        "--models-dir",
        str(models_dir),
        "--model",
        f"kurl={policies['kurl']}",
        "--model",
        f"kurl_nosrm={policies['kurl_nosrm']}",
        "--model",
        f"kurl_plus={policies['kurl_plus']}",
    ]
    first = run_eval(argv)
    assert first.returncode == 0, first.stdout + first.stderr
    # seed 0's kurl_plus is the committed file: it runs once, as kurl_plus, in each backend
    assert "2 more fly what one of them flies" in first.stdout
    results = json.loads((out / "results.json").read_text())
    for backend in protocols.BACKENDS:
        assert set(results["runs"][backend]["loss/paper"]) == set(protocols.METHODS)
        assert set(results["variants"][backend]["loss/paper"]) == {
            "kurl_plus@seed0", "kurl_plus@seed1", "ablation:kurl_plus-no_srm"}  # fmt: skip
        assert results["limit"][backend]["loss/paper"]["summary"]["zoom_mean"] > 300  # it zooms in at once
    # the numbers come from the per-step records: recompute Ro of one full-simulator run from its cached arrays
    records = EpisodeRecords.load(cache / "full_sim" / "loss-paper" / "kalman.npz")
    assert records.tracked.shape == (2, 400)
    ro = 100 * np.mean(~records.tracked[:, 120:])
    fs = results["runs"]["full_sim"]["loss/paper"]
    assert fs["kalman"]["summary"]["ro_percent"] == pytest.approx(ro)
    # the limit is the simulator alone, with the same seeds
    hil_log = (cache / "full_sim" / "loss-paper" / "limit" / "hil.log").read_text().splitlines()[0]
    assert " -m sim_bridge --bound " in hil_log and "firmware" not in hil_log
    limit = EpisodeRecords.load(cache / "full_sim" / "loss-paper" / "limit.npz")
    assert np.array_equal(limit.seeds, records.seeds)
    # physics the report must show: Kalman-PID zooms in and sees the target better than PID at its fixed 50x
    assert fs["kalman"]["summary"]["zoom_mean"] > 200 and fs["pid"]["summary"]["zoom_mean"] == pytest.approx(50.0)
    assert fs["kalman"]["summary"]["recognition_p_mean"] > fs["pid"]["summary"]["recognition_p_mean"]
    assert fs["kurl_nosrm"]["summary"]["zoom_mean"] == pytest.approx(50.0)  # the fixture that holds still
    assert {c["kind"] for c in results["checks"]} >= {"KURL's Ro total", "KURL beats kalman on ro_percent",
                                                      "KURL+ not significantly worse than kalman"}  # fmt: skip
    # the limit and the variants are never compared as methods
    assert set(results["wilcoxon"]["full_sim"]["loss/paper"]) == {"kurl_nosrm", "kurl_plus", "pid", "kalman"}
    assert set(results["gap"]["loss/paper"]) == set(protocols.METHODS)
    assert results["kurl_plus"]["full_sim"]["loss/paper"]["figures"]["ro_percent"]["limit"] == (
        results["limit"]["full_sim"]["loss/paper"]["summary"]["ro_percent"])  # fmt: skip
    assert results["training_speed"] is None
    # the seeds: seed 0 is the committed kurl_plus's copy, so its figures are kurl_plus's
    seeds = json.loads((out / "seeds.json").read_text())
    assert seeds == results["seeds"]
    entry = seeds["methods"]["kurl_plus"]
    assert entry["selection"]["seed"] == 0 and entry["committed_is_selected"] is True
    assert entry["seeds"]["0"]["full_sim"]["ro_percent"] == pytest.approx(fs["kurl_plus"]["summary"]["ro_percent"])
    ro_seeds = [entry["seeds"][k]["full_sim"]["ro_percent"] for k in ("0", "1")]
    assert entry["spread"]["full_sim"]["ro_percent"]["mean"] == pytest.approx(np.mean(ro_seeds))
    assert entry["spread"]["full_sim"]["ro_percent"]["n"] == 2
    # the report: every figure it links exists and is a PNG
    md = (out / "paper_comparison.md").read_text()
    figures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert {"fig7_p_over_time.png", "fig6_ro_full_sim.png", "zoom_over_time.png"} <= set(figures)
    for name in figures:
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    assert "Table 1" in md and "Where KURL loses" in md and "limit (truth-fed bound)" in md
    for heading in ("## Headline over training seeds", "## KURL+ against Kalman-PID against the limit",
                    "## Ablations of KURL+"):  # fmt: skip
        assert heading in md
    assert "seed 0 (selected)" in md and "kurl_plus-no_srm: no SRM term in the reward" in md
    # resume: everything is cached, nothing runs again
    rerun = run_eval([*argv, "--no-report"])
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert re.search(r"eval: (\d+) runs, \1 cached, 0 to run", rerun.stdout)
    again = json.loads((out / "results.json").read_text())
    assert again["runs"] == results["runs"] and again["checks"] == results["checks"]
    assert again["limit"] == results["limit"] and again["variants"] == results["variants"]


def test_training_speed_curves_and_figure(tmp_path):
    from policy_export.report.figures import plot_training_speed
    from policy_export.report.tables import training_section

    runs = {kind: training_speed.training_curve(kind, budget_s=0.2) for kind in ("world_model", "full_sim")}
    for kind, run in runs.items():
        assert run["curve"] and run["steps"] == run["curve"][-1]["steps"] > 0, kind
        assert run["num_envs"] == training_speed.TRAIN_SPEED_ENVS[kind]
        assert all(-0.1 - 1e-6 <= c["reward_mean"] <= 0.1 for c in run["curve"])  # r = m·r_k + n·r_v, m = n = 0.1
    # the world model's batched step outruns in-process JSBSim and rendered frames, even for one iteration
    assert runs["world_model"]["steps_per_s"] > 3 * runs["full_sim"]["steps_per_s"]
    results = {"training_speed": {"spec": {"budget_s": 0.2}, "runs": runs}}
    assert plot_training_speed(results, tmp_path / "fig8.png").read_bytes()[:4] == b"\x89PNG"
    assert "more environment steps per second in the world model" in "\n".join(training_section(results))


def test_rederived_statistics_are_those_of_the_evaluation(cfg, policies):
    from policy_export.evaluation.results import rederive_statistics

    plan = protocols.make_plan(episodes=3, methods=["kurl", "kurl_plus", "kalman"], backends=["world_model"],
                               protocol_prefixes=["stability/random/none", "loss/paper"], train_budget_s=0)  # fmt: skip
    models = ModelFiles({m: policies[m] for m in ("kurl", "kurl_plus")}, None, None)
    planned, notes = jobs.make_jobs(plan, cfg, models)
    records = {job: wmb.run_world_model(job.method, job.protocol, job.episodes, cfg, models) for job in planned}
    meta = {"command": "test", "created": "now", "revision": "x", "machine": {"cpus": 2}, "workers": 1,
            "wall_s_this_run": 0.0}  # fmt: skip
    results = json.loads(json.dumps(build_results(plan, planned, records, notes, None, meta)))
    again = rederive_statistics(results)
    assert set(again["meta"]) - set(results["meta"]) == {"statistics_rederived"}
    for key in ("wilcoxon", "gap", "kurl_plus", "checks", "runs", "limit", "protocols"):
        assert again[key] == results[key], key


def test_eval_time_section_sums_each_kind_of_run():
    from policy_export.report.tables import eval_time_section

    def run(episodes: int, wall_s: float) -> dict:
        return {"summary": {"episodes": episodes}, "wall_s": wall_s}

    results = {
        "meta": {"wall_s_this_run": 120.0, "workers": "local process pool, 2 CPUs"},
        "plan": {"methods": ["kalman", "kurl_plus"]},
        "runs": {
            "full_sim": {"a": {"kalman": run(10, 30.0), "kurl_plus": run(10, 20.0)}, "b": {"kalman": run(5, 10.0)}}
        },
        "limit": {"full_sim": {"a": run(10, 15.0)}},
        "variants": {"full_sim": {"a": {"kurl_plus@seed1": run(10, 25.0), "ablation:kurl_plus-no_srm": run(10, 5.0)}}},
    }
    lines = eval_time_section(results)
    assert "took 2.0 min of wall-clock time" in lines[2]
    table = [[cell.strip() for cell in line.split("|")[1:-1]] for line in lines if line.startswith("| full")]
    rows = {cells[1]: cells[2:] for cells in table}
    # runs, episodes, summed minutes, seconds per episode, share of the backend's 105 s
    assert rows["Kalman-PID"] == ["2", "15", "0.7", "2.67", "38 %"]
    assert rows["KURL+"] == ["1", "10", "0.3", "2.00", "19 %"]
    assert rows["limit (truth-fed bound)"] == ["1", "10", "0.2", "1.50", "14 %"]
    assert rows["training seeds"] == ["1", "10", "0.4", "2.50", "24 %"]
    assert rows["ablations"] == ["1", "10", "0.1", "0.50", "5 %"]
    assert rows["**all**"] == ["6", "55", "1.8", "1.91", "100 %"]


def test_stability_report_from_world_model_runs(tmp_path, cfg, policies):
    from policy_export.report.document import write_report

    plan = protocols.make_plan(
        episodes=2,
        methods=["kurl", "pid", "kalman"],
        backends=["world_model"],
        protocol_prefixes=["stability/random/none", "stability/s_curve/uav"],
        train_budget_s=0,
    )
    models = ModelFiles({"kurl": policies["kurl"]}, None, None)
    planned, notes = jobs.make_jobs(plan, cfg, models)
    # in this process (run_jobs would spawn workers; the end-to-end test covers that path)
    records = {job: wmb.run_world_model(job.method, job.protocol, job.episodes, cfg, models) for job in planned}
    results = build_results(
        plan,
        planned,
        records,
        notes,
        None,
        {
            "command": "test",
            "created": "now",
            "revision": "x",
            "machine": {"cpus": 2},
            "workers": 1,
            "wall_s_this_run": 0.0,
        },
    )
    assert set(results["wilcoxon"]["world_model"]["stability/random/none"]) == {"pid", "kalman"}
    md = write_report(results, tmp_path / "report").read_text()
    assert "## Stability (Fig. 5)" in md and "S-curve, uav" in md
    for name in ("fig5_cle_world_model.png", "fig5_pointing_world_model.png", "fig7_p_over_time.png"):
        assert (tmp_path / "report" / name).read_bytes()[:4] == b"\x89PNG"

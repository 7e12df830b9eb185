"""`just eval`'s limit, distractor protocols, KURL+ checks, training seeds and ablations (policy_export.evaluation and
policy_export.report): the truth-fed bound in the world model, the jobs a plan makes of them, the commands the full
simulator runs, the KURL+ comparison and its checks, the Student-t interval over seeds, and the report's sections. The
end-to-end run of all of them in both backends is tests/test_evaluate.py's quick evaluation."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from kurl_msgs.config import load_config
from kurl_msgs.layout import KALMAN_RESIDUAL
from policy_export.evaluation import jobs, protocols, stats
from policy_export.evaluation import world_model_backend as wmb
from policy_export.evaluation.full_sim_backend import hil_command
from policy_export.evaluation.model_files import ModelFiles
from policy_export.evaluation.plus_comparison import plus_comparison
from policy_export.evaluation.records import EpisodeRecords
from policy_export.evaluation.results import build_results
from policy_export.evaluation.seed_spread import seed_spread
from policy_export.evaluation.targets import (
    PLUS_BEATS_RO,
    PLUS_BEATS_SHORT,
    PLUS_NEAR_LIMIT,
    PLUS_NOT_WORSE,
    plus_checks,
    target_checks,
)
from policy_export.report.tables import table1_section
from policy_export.report.variant_tables import ablations_section, seeds_section
from tests.onnx_fixtures import build_gru_policy

PROTOCOLS = {p.name: p for p in protocols.all_protocols()}
META = {"command": "test", "created": "now", "revision": "x", "machine": {"cpus": 2}, "workers": 1,
        "wall_s_this_run": 0.0}  # fmt: skip


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def trained(tmp_path_factory, cfg) -> Path:
    """models/ as `just train --seeds 2 --ablations` leaves it (fixture policies): kurl_plus is seed 1's copy."""
    folder = tmp_path_factory.mktemp("models")
    zero = np.zeros((3, 5))
    zero[:, 2] = 4.0
    for seed in (0, 1):
        (folder / "seeds" / f"seed{seed}").mkdir(parents=True)
        build_gru_policy(folder / "seeds" / f"seed{seed}" / "kurl_plus.onnx", cfg, weight_scale=0.05, seed=seed,
                         logit_bias=zero, layout=KALMAN_RESIDUAL)  # fmt: skip
        build_gru_policy(folder / "seeds" / f"seed{seed}" / "kurl_policy.onnx", cfg, seed=seed)
    shutil.copyfile(folder / "seeds" / "seed1" / "kurl_plus.onnx", folder / "kurl_plus.onnx")
    (folder / "ablations").mkdir()
    build_gru_policy(folder / "ablations" / "kurl_plus-no_srm.onnx", cfg, weight_scale=0.05, seed=9, logit_bias=zero,
                     layout=KALMAN_RESIDUAL)  # fmt: skip
    (folder / "ablations" / "notes.txt").write_text("not a policy")
    (folder / "seeds" / "selection.json").write_text(json.dumps({"kurl_plus": {"seed": 1, "rule": "r", "scores": {}}}))
    return folder


# -- the truth-fed bound in the world model ----------------------------------------------------------------------------
def test_the_bound_points_at_the_true_centre_through_the_vibration_and_zooms_fully(cfg):
    protocol = protocols.Protocol("stability/random/uav", "stability", "random", "uav")
    models = ModelFiles({}, None, None)
    bound = wmb.run_world_model(protocols.LIMIT, protocol, 4, cfg, models, steps=80)
    pid = wmb.run_world_model("pid", protocol, 4, cfg, models, steps=80)
    # the camera shakes by up to ~0.8° (PID's pointing error); the bound takes the shake out and keeps its axis on the
    # vehicle's centre, half its 1.5 m height above the point the error is measured to: ~0.75 m at ~1.5 km, ~0.028°
    assert pid.pointing_error_deg[:, 5:].max() > 0.3
    assert np.all((bound.pointing_error_deg[:, 5:] > 0.02) & (bound.pointing_error_deg[:, 5:] < 0.035))
    # zoom at the plant's full rate to the longest focal length, and there it stays
    assert np.all(np.diff(bound.zoom, axis=1) >= -1e-9)
    assert bound.zoom[:, 1].max() < 100 and np.allclose(bound.zoom[:, -20:], cfg.camera.zoom_max)
    assert bound.tracked.all()


def test_the_bound_refuses_a_world_its_shadow_did_not_predict(cfg):
    from policy_export.world_model import WorldModel, evaluation_scenario

    plant = wmb.PlantGimbal(2, cfg)
    wm = WorldModel(2, cfg, evaluation_scenario("random", "vehicle"), correction=plant, early_termination=False, seed=5)
    driver = wmb.BoundDriver(cfg, wm, plant, seed=5)
    obs, info = wm.reset()
    for step in range(3):
        obs, _, _, _, info = wm.step(driver(obs, info, step))
    wm.target_pos[1, 0] += 0.5  # the world the bound reads is no longer the one it predicted
    with pytest.raises(RuntimeError, match="shadow world model left the evaluated one at step 3"):
        driver(obs, info, 3)


# -- jobs and commands -------------------------------------------------------------------------------------------------
def test_the_plan_makes_jobs_of_the_limit_the_seeds_the_ablations_and_the_distractor_protocols(cfg, trained):
    models = ModelFiles.discover(folder=trained)
    assert set(models.policies) == {"kurl_plus", "kurl@seed0", "kurl@seed1", "kurl_plus@seed0", "kurl_plus@seed1",
                                    "ablation:kurl_plus-no_srm"}  # fmt: skip
    assert models.selection == trained / "seeds" / "selection.json"
    planned, notes = jobs.make_jobs(protocols.make_plan(methods=["kurl_plus", "kalman"]), cfg, models)
    by = {(j.backend, j.method, j.protocol.name): j for j in planned}
    names = [p.name for p in protocols.all_protocols()]
    everyday = [n for n in names if not PROTOCOLS[n].distractors]
    for name in names:  # the limit everywhere the methods run; the distractor protocols in the full simulator only
        assert ("full_sim", "limit", name) in by and ("full_sim", "kalman", name) in by
        assert (("world_model", "limit", name) in by) == (name in everyday)
    assert any("full simulator only" in note for note in notes)
    for variant in ("kurl_plus@seed0", "kurl_plus@seed1", "ablation:kurl_plus-no_srm"):
        assert {n for b, m, n in by if (b, m) == ("world_model", variant)} == set(everyday)
        assert {n for b, m, n in by if (b, m) == ("full_sim", variant)} == set(protocols.VARIANT_FULL_SIM_PROTOCOLS)
    assert not any(m.startswith("kurl@") for _, m, _ in by)  # kurl is not planned: nor are its seeds
    # seed 1's file is the committed kurl_plus: one flight, two names; seed 0 flies its own
    paper = ("full_sim", "loss/paper")
    plus, seed1, seed0 = (by[(paper[0], m, paper[1])] for m in ("kurl_plus", "kurl_plus@seed1", "kurl_plus@seed0"))
    assert plus.flight == seed1.flight != seed0.flight
    assert by[("full_sim", "limit", "loss/paper")].flight != by[("full_sim", "kalman", "loss/paper")].flight
    # runs cached before distractors existed keep their specification; the file of an ablation has no colon
    assert "distractors" not in plus.spec["protocol"]
    assert by[("full_sim", "kalman", "loss/paper+3vehicles")].spec["protocol"]["distractors"] == 3
    assert ":" not in by[("world_model", "ablation:kurl_plus-no_srm", "loss/paper")].path(Path("/c")).name
    # switched off
    plain = protocols.make_plan(methods=["kurl_plus"], limit=False, seeds=False, ablations=False)
    assert {j.method for j in jobs.make_jobs(plain, cfg, models)[0]} == {"kurl_plus"}


def test_twins_run_once_and_a_cached_flight_serves_its_twin(tmp_path, cfg, trained):
    models = ModelFiles.discover(folder=trained)
    plan = protocols.make_plan(episodes=2, methods=["kurl_plus"], backends=["world_model"],
                               protocol_prefixes=["loss/paper"], limit=False, ablations=False)  # fmt: skip
    planned, _ = jobs.make_jobs(plan, cfg, models)
    plus = next(j for j in planned if j.method == "kurl_plus")
    records = wmb.run_world_model("kurl_plus", plus.protocol, 2, cfg, models, steps=400)
    jobs.store(plus, tmp_path, records)
    logged = []
    done = jobs.run_jobs(
        [j for j in planned if j.method != "kurl_plus@seed0"], tmp_path, None, models, log=logged.append
    )
    assert logged == ["eval: 2 runs, 2 cached, 0 to run (0 episodes)"]  # seed 1 took kurl_plus's records
    twin = next(j for j in done if j.method == "kurl_plus@seed1")
    assert np.array_equal(done[twin].tracked, records.tracked) and jobs.cached(twin, tmp_path) is not None


def test_full_simulator_commands(tmp_path):
    crowded = PROTOCOLS["loss/paper+3vehicles"]
    bound = hil_command(protocols.LIMIT, crowded, 3, tmp_path, None, seed=7)
    assert bound[1:4] == ["-m", "sim_bridge", "--bound"] and "--controller" not in bound
    text = " ".join(bound)
    assert "--distractors 3" in text and "--seed 7" in text and "--loss-start 100 --loss-steps 20" in text
    assert "--mavlink-out none" in text
    seed = hil_command("kurl_plus@seed2", PROTOCOLS["loss/paper"], 3, tmp_path, tmp_path / "p.onnx")
    assert seed[1:3] == ["-m", "sim_bridge.hil"] and " --controller onnx " in " ".join(seed)
    assert seed[seed.index("--model") + 1] == str(tmp_path / "p.onnx") and "--distractors" not in seed
    assert " --controller kalman " in " ".join(hil_command("kalman", crowded, 1, tmp_path, None))


# -- KURL+ against Kalman-PID against the limit ------------------------------------------------------------------------
def _run(per_episode: dict[str, list[float]]) -> dict:
    """A run of results.json from per-episode figures (its summary: their means)."""
    n = len(next(iter(per_episode.values())))
    return {"seeds": list(range(n)), "per_episode": per_episode,
            "summary": {k: float(np.mean(v)) for k, v in per_episode.items()}}  # fmt: skip


def _figures(p: float, lost: float = 1.0, pointing: float = 0.03, cle: float = 5.0, ro: float | None = None,
             shift: float = 0.0) -> dict[str, list[float]]:  # fmt: skip
    """Twelve episodes' figures around the given means; `shift` moves the pointing error."""
    wobble = np.linspace(-1, 1, 12)
    out = {
        "recognition_p_mean": list(p + 0.001 * wobble),
        "lost_frames_percent": list(lost + 0.1 * wobble),
        "pointing_error_deg_median": list(pointing + shift + 0.001 * wobble),
        "cle_px_median": list(cle + wobble),
    }
    if ro is not None:
        out["ro_percent"] = list(ro + 0.1 * wobble)
    return out  # fmt: skip


def test_kurl_plus_checks_against_kalman_and_the_limit():
    names = ("stability/random/none", "stability/s_curve/none", "stability/rectilinear/none", "loss/long60")
    runs = {"world_model": {
        # Kalman-PID 4 % short of the limit; KURL+ better on p, but 2 % short of the limit itself
        names[0]: {"kurl_plus": _run(_figures(0.97)), "kalman": _run(_figures(0.95))},
        # KURL+ within 0.5 % of the limit on p, significantly worse on pointing
        names[1]: {"kurl_plus": _run(_figures(0.988, shift=0.01)), "kalman": _run(_figures(0.988))},
        # no limit run
        names[2]: {"kurl_plus": _run(_figures(0.9)), "kalman": _run(_figures(0.9))},
        # KURL+ better on Ro
        names[3]: {"kurl_plus": _run(_figures(0.9, ro=5.0)), "kalman": _run(_figures(0.9, ro=9.0))},
    }}  # fmt: skip
    limit = {"world_model": {names[0]: _run(_figures(0.99)), names[1]: _run(_figures(0.99)),
                             names[3]: _run(_figures(0.91, ro=4.0))}}  # fmt: skip
    comparison = plus_comparison(runs, limit, [PROTOCOLS[n] for n in names])
    block = comparison["world_model"][names[0]]
    assert block["figures"]["recognition_p_mean"] == pytest.approx({"kurl_plus": 0.97, "kalman": 0.95, "limit": 0.99})
    assert block["wilcoxon"]["recognition_p_mean"]["kurl_plus_better"] is True
    assert "ro_percent" not in block["figures"] and "ro_percent" in comparison["world_model"][names[3]]["figures"]
    assert comparison["world_model"][names[2]]["figures"]["cle_px_median"]["limit"] is None
    checks = {(c["kind"], c["protocol"]): c for c in plus_checks(comparison)}
    # (a)
    assert checks[(PLUS_NOT_WORSE, names[0])]["met"] is True
    worse = checks[(PLUS_NOT_WORSE, names[1])]
    assert worse["met"] is False and worse["value"] < 0.05 and "pointing_error_deg_median" in worse["note"]
    # (b): only where Kalman-PID is short of the limit, and Ro on loss/long60
    assert checks[(PLUS_BEATS_SHORT, names[0])]["met"] is True
    assert (PLUS_BEATS_SHORT, names[1]) not in checks and (PLUS_BEATS_SHORT, names[2]) not in checks
    assert checks[(PLUS_BEATS_RO, names[3])]["met"] is True
    # (c): in % of the limit's mean p
    short = checks[(PLUS_NEAR_LIMIT, names[0])]
    assert short["met"] is False and short["value"] == pytest.approx(100 * (0.99 - 0.97) / 0.99)
    assert checks[(PLUS_NEAR_LIMIT, names[1])]["met"] is True
    assert checks[(PLUS_NEAR_LIMIT, names[2])]["met"] is None and (PLUS_NEAR_LIMIT, names[3]) not in checks
    # part of every target check; a results.json without the block has none of them
    kinds = {c["kind"] for c in target_checks({"runs": {}, "wilcoxon": {}, "gap": {}, "kurl_plus": comparison})}
    assert kinds == {PLUS_NOT_WORSE, PLUS_BEATS_SHORT, PLUS_BEATS_RO, PLUS_NEAR_LIMIT}
    assert target_checks({"runs": {}, "wilcoxon": {}, "gap": {}}) == []


def _records(tracked: np.ndarray, zoom: float = 50.0) -> EpisodeRecords:
    e, t = tracked.shape
    return EpisodeRecords(np.arange(e), tracked, tracked.copy(), np.where(tracked, 3.0, np.nan), np.full((e, t), 0.1),
                          np.full((e, t), zoom), np.where(tracked, 0.5, 0.0))  # fmt: skip


def test_the_loss_table_counts_outfov_and_never_reacquired_for_the_methods_and_the_limit(cfg):
    plan = protocols.make_plan(episodes=4, methods=["pid", "kalman"], backends=["world_model"],
                               protocol_prefixes=["loss/paper"])  # fmt: skip
    planned, notes = jobs.make_jobs(plan, cfg, ModelFiles({}, None, None))
    lost_after = np.ones((4, 400), bool)
    lost_after[:, 100:] = False
    lost_after[:2, 130:] = True  # re-acquired by two, never by the other two
    tracked = {"pid": lost_after, "kalman": np.ones((4, 400), bool), protocols.LIMIT: np.ones((4, 400), bool)}
    tracked["kalman"][:, 100:120] = False
    records = {j: _records(tracked[j.method]) for j in planned}
    results = build_results(plan, planned, records, notes, None, META)
    assert set(results["runs"]["world_model"]["loss/paper"]) == {"pid", "kalman"}  # the limit is apart
    assert results["limit"]["world_model"]["loss/paper"]["summary"]["never_reacquired_percent"] == 0.0
    assert protocols.LIMIT not in json.dumps([results["wilcoxon"], results["gap"], results["checks"]])
    table = "\n".join(table1_section(results))
    row = next(line for line in table.splitlines() if line.startswith("| never re-acquired"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:4] == ["50.0 % (2 of 4)", "0.0 % (0 of 4)", "0.0 % (0 of 4)"]  # pid, kalman, the limit
    outfov = next(line for line in table.splitlines() if line.startswith("| outFoV episodes"))
    assert "0 of 4" in outfov and "44 of 50" in outfov
    assert "limit (truth-fed bound) (ours)" in table


# -- training seeds and ablations --------------------------------------------------------------------------------------
def test_student_t_interval_of_the_mean():
    interval = stats.t_interval([1.0, 2.0, None, 3.0, 4.0, 5.0, math.nan])
    half = 2.7764451051977987 * math.sqrt(2.5) / math.sqrt(5)  # t(0.975, 4 dof) · s / √n
    assert interval["n"] == 5 and interval["mean"] == 3.0
    assert interval["ci"] == pytest.approx([3.0 - half, 3.0 + half])
    assert stats.t_interval([2.0]) == {"mean": 2.0, "ci": None, "n": 1}
    assert stats.t_interval([None]) == {"mean": None, "ci": None, "n": 0}


def _variant(ro: float, p: float, first: int | None) -> dict:
    return {"summary": {"ro_percent": ro, "ro_outfov_percent": None, "outfov": 0, "recognition_p_mean": p,
                        "lost_frames_percent": 1.0}, "first_step_p": first, "wall_s": 0.0}  # fmt: skip


def test_a_policy_exported_again_by_another_revision_is_the_same_policy(tmp_path):
    # The selected seed's file and models/'s differ in the metadata's source revision when `just train` ran at
    # another revision than the committed file's: the same graph and weights, so the same policy.
    import onnx

    from kurl_msgs.paths import DEFAULT_POLICIES
    from policy_export.evaluation.model_files import file_digest, policy_digest

    model = onnx.load(str(DEFAULT_POLICIES["kurl_plus"]))
    onnx.helper.set_model_props(model, {**{p.key: p.value for p in model.metadata_props}, "source_revision": "0" * 7})
    again = tmp_path / "again.onnx"
    onnx.save(model, str(again))
    assert file_digest(again) != file_digest(DEFAULT_POLICIES["kurl_plus"])
    assert policy_digest(again) == policy_digest(DEFAULT_POLICIES["kurl_plus"])
    assert policy_digest(DEFAULT_POLICIES["kurl"]) != policy_digest(DEFAULT_POLICIES["kurl_plus"])


def test_seed_spread_and_its_sections(cfg):
    plan = protocols.make_plan(methods=["kurl_plus"], protocol_prefixes=["loss/paper", "stability/random/none"])
    variants = {"world_model": {
        "loss/paper": {"kurl_plus@seed0": _variant(2.0, 0.9, None), "kurl_plus@seed1": _variant(4.0, 0.9, None),
                       "ablation:kurl_plus-no_prior": _variant(30.0, 0.5, None)},
        "stability/random/none": {"kurl_plus@seed0": _variant(0.0, 0.96, 30), "kurl_plus@seed1": _variant(0.0, 0.98, 40),
                                  "ablation:kurl_plus-no_prior": _variant(0.0, 0.4, None)},
    }}  # fmt: skip
    selection = {"kurl_plus": {"seed": 1, "rule": "lowest selection score", "scores": {"0": 3.0, "1": 2.0}}}
    digests = {"kurl_plus": "a", "kurl_plus@seed0": "b", "kurl_plus@seed1": "a"}
    spread = seed_spread(variants, plan, selection, digests)
    entry = spread["methods"]["kurl_plus"]
    assert entry["seeds"]["1"]["world_model"] == {"ro_percent": 4.0, "ro_outfov_percent": None, "outfov": 0,
                                                  "first_step_p": 40, "p_normal": 0.98, "lost_frames_normal": 1.0,
                                                  "p_stability": 0.98,
                                                  "lost_frames_stability": 1.0}  # fmt: skip
    ro = entry["spread"]["world_model"]["ro_percent"]
    assert ro["mean"] == 3.0 and ro["ci"] == pytest.approx(stats.t_interval([2.0, 4.0])["ci"])
    assert entry["spread"]["world_model"]["ro_outfov_percent"] == {"mean": None, "ci": None, "n": 0}
    assert entry["committed_is_selected"] is True and "Student t" in spread["interval"]
    plus = {"loss/paper": {"kurl_plus": {"summary": {"ro_percent": 2.5}}},
            "stability/random/none": {"kurl_plus": {"summary": {"recognition_p_mean": 0.97, "lost_frames_percent": 0.5},
                                                    "p_by_step": [0.1] * 20 + [0.95] * 380}}}  # fmt: skip
    results = {"seeds": spread, "runs": {"world_model": plus}, "limit": {}, "variants": variants,
               "plan": {"methods": ["kurl_plus"]}, "protocols": [
                   {"name": n, "family": PROTOCOLS[n].family, "distractors": 0}
                   for n in ("loss/paper", "stability/random/none")]}  # fmt: skip
    text = "\n".join(seeds_section(results))
    assert (
        "| Ro (%), loss/paper | 3.00 [" in text and "seed 1 (selected)" in text and "models/ holds its policy" in text
    )
    assert "| first step with mean p ≥ 0.9, stability/random/none | 35 [" in text
    ablations = "\n".join(ablations_section(results))
    assert "kurl_plus-no_prior: no Kalman-PID prior" in ablations
    assert "| KURL+ | 0.970 | 0.5 | 2.50 | – | 20 |" in ablations
    assert "| kurl_plus-no_prior | 0.400 | 1.0 | 30.00 | – | – |" in ablations
    # without seed or ablation files: each section says so
    empty = {**results, "seeds": seed_spread({}, plan, None, {}), "variants": {}}
    assert "No training seeds' policies were found" in "\n".join(seeds_section(empty))
    assert "No ablation policies were found" in "\n".join(ablations_section(empty))

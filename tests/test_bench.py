"""`just bench`'s table: a row says whether its value meets the target beside it."""

from __future__ import annotations

from benchmarks.table import Row, print_table


def test_rows_compare_their_value_with_the_target():
    assert Row("s", "rate", 2.5e6, "steps/s", ">= 2000000").met() == "yes"
    assert Row("s", "rate", 1.5e6, "steps/s", ">= 2000000").met() == "no"
    assert Row("s", "growth", 0.01, "%", "<= 5").met() == "yes"
    assert Row("s", "growth", 7.0, "%", "<= 5").met() == "no"
    assert Row("s", "not measured", None, "", ">= 1").met() == ""
    assert Row("s", "no target", 3.0, "").met() == ""
    assert Row("s", "a check", 1.0, "", "all 4", passed=False).met() == "no"


def test_the_table_prints_every_row_with_its_target(capsys):
    print_table([Row("soak", "controller resident memory growth", 0.061, "%", "<= 5", "60 -> 60 MiB")])
    out = capsys.readouterr().out
    assert "controller resident memory growth" in out and "<= 5" in out and "yes" in out


def test_tracking_rows_are_the_evaluations_own_checks():
    from benchmarks.tracking import check_rows
    from policy_export.evaluation.targets import TARGETS, target_checks

    def wilcoxon(p: float, better: bool) -> dict:
        return {"p_value": p, "n": 30, "median_diff": -1.0, "mean_diff": -1.0 if better else 1.0, "kurl_better": better}

    results = {
        "runs": {"full_sim": {"loss/paper": {"kurl": {"summary": {"ro_percent": 0.5, "ro_outfov_percent": 2.0,
                                                                  "outfov": 3}}}}},
        "wilcoxon": {"full_sim": {
            "loss/paper": {"kalman": {"ro_percent": wilcoxon(0.01, True), "recognition_p_mean": wilcoxon(0.2, True)}},
            "loss/long60": {"kalman": {"ro_percent": wilcoxon(0.01, False), "recognition_p_mean": wilcoxon(1e-3, True)}},
        }},
        "gap": {},
    }  # fmt: skip
    rows = {r.name: r for r in check_rows(target_checks(results), "source")}
    total = rows["KURL's Ro total, loss/paper"]
    assert (total.value, total.unit, total.met()) == (0.5, "%", "yes")
    assert total.target == f"<= {TARGETS['ro_total_percent']} %"
    assert rows["KURL's outFoV Ro, loss/paper"].met() == "no"  # 2.0 % against 1.5 %
    # several protocols: how many of them meet the check (worse with p 0.01 does not count)
    ro = rows["KURL beats kalman on ro_percent (better, Wilcoxon p < 0.05)"]
    assert (ro.value, ro.target, ro.met()) == (1, "all 2", "no")
    p = rows["KURL beats kalman on recognition_p_mean (better, Wilcoxon p < 0.05)"]
    assert (p.value, p.met()) == (1, "no")
    assert {r.section for r in rows.values()} == {"tracking (just eval, full simulator)"}


def test_against_a_revision_flies_it_and_this_tree_in_turn():
    """`just bench --against REV`: REV checked out in a temporary worktree, flown with this .venv, and this tree, the
    ratio of their lockstep real-time factors; the worktree is gone afterwards."""
    import subprocess

    from benchmarks.against import bench_against
    from kurl_msgs.paths import REPO_ROOT

    def worktrees() -> int:
        listed = subprocess.run(["git", "-C", str(REPO_ROOT), "worktree", "list"], capture_output=True, text=True)
        return len(listed.stdout.splitlines())

    before = worktrees()
    (row,) = bench_against("HEAD", controllers=("pid",), episodes=1, repeats=1, steps=30)
    assert row.name.startswith("lockstep real-time factor (pid), this tree / ") and row.value > 0
    assert "1 runs each, in turn, of 1 x 30 steps" in row.note
    assert worktrees() == before


def test_against_a_revision_that_is_none_is_a_clear_error(capsys):
    from benchmarks.__main__ import main

    assert main(["--quick", "--against", "no-such-revision-xyz"]) == 2
    assert "not a revision" in capsys.readouterr().err

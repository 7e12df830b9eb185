"""policy_export.sweep on the local process pool: results in task order, the costliest first, CPU requests that
decide how many run at once, progress from inside a task, and a failure that stops the sweep but loses nothing."""

from __future__ import annotations

import subprocess
import sys

import pytest

from kurl_msgs.paths import REPO_ROOT
from policy_export.sweep import SweepError, SweepPool, Task, run_tasks
from tests import sweep_helpers as helpers


def test_results_come_in_task_order_and_the_costliest_runs_first():
    tasks = [Task(f"square {x}", helpers.square, (x,), cost=x) for x in (3, 1, 4, 2)]
    finished = []
    results = run_tasks(tasks, SweepPool.local(cpus=1), on_result=lambda task, r: finished.append((task.label, r)))
    assert results == [9, 1, 16, 4]
    # one CPU, one task at a time: the order they finished in is the order they started in
    assert finished == [("square 4", 16), ("square 3", 9), ("square 2", 4), ("square 1", 1)]


def test_progress_reported_inside_a_task_reaches_the_caller():
    tasks = [Task("five", helpers.count_up, (5,)), Task("three", helpers.count_up, (3,))]
    counts: dict[str, int] = {}

    def on_progress(task: Task, n: int) -> None:
        counts[task.label] = counts.get(task.label, 0) + n

    assert run_tasks(tasks, SweepPool.local(cpus=2), on_progress=on_progress) == [5, 3]
    assert counts == {"five": 5, "three": 3}


def test_fractional_cpu_requests_run_side_by_side(tmp_path):
    # three tasks of 2/3 CPU fit two CPUs at once: each sees the other two arrive
    three = [Task(f"t{i}", helpers.meet, (str(tmp_path / "a"), f"t{i}", 3), cpus=2 / 3) for i in range(3)]
    (tmp_path / "a").mkdir()
    assert run_tasks(three, SweepPool.local(cpus=2)) == [True, True, True]
    # one-CPU and 2/3-CPU tasks mixed: three pool processes, but never more CPUs at once than the pool has
    (tmp_path / "b").mkdir()
    mixed = [Task(f"m{i}", helpers.hold, (str(tmp_path / "b"), f"m{i}", c, 2.0), cpus=c)
             for i, c in enumerate([1, 1, 2 / 3, 2 / 3])]  # fmt: skip
    assert all(peak <= 2 + 1e-9 for peak in run_tasks(mixed, SweepPool.local(cpus=2)))


def test_a_failed_task_stops_new_starts_and_keeps_what_finished():
    tasks = [Task("fine", helpers.square, (2,), cost=3), Task("broken", helpers.fail, ("bad input",), cost=2),
             Task("never started", helpers.square, (3,), cost=1)]  # fmt: skip
    finished = []
    with pytest.raises(SweepError) as err:
        run_tasks(tasks, SweepPool.local(cpus=1), on_result=lambda task, r: finished.append(task.label))
    assert finished == ["fine"]
    assert [(t.label, type(e)) for t, e in err.value.failures] == [("broken", ValueError)]
    assert "broken: ValueError: bad input" in str(err.value)


def test_no_tasks_and_bad_pools():
    assert run_tasks([], SweepPool.local()) == []
    with pytest.raises(ValueError):
        SweepPool.ray("127.0.0.1:6379", cpus=2)
    with pytest.raises(ValueError):
        SweepPool.ray(cpus=1.5)


def test_the_default_paths_never_import_ray():
    # the evaluation's entry point, the local pool and every other entry point run where Ray is not installed
    code = (
        "import sys\n"
        "import policy_export.evaluation.__main__, policy_export.train, sim_bridge.hil, firmware_sim.__main__\n"
        "from policy_export.sweep import SweepPool, Task, run_tasks\n"
        "from tests.sweep_helpers import square\n"
        "assert run_tasks([Task('x', square, (3,))], SweepPool.local(1)) == [9]\n"
        "print(sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"

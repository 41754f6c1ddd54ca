"""The hard per-start limit: a computation that cannot stop itself (Ipopt inside one MUMPS factorisation)
is killed at its deadline (myocal.runtime.parallel.call_with_deadline), and the stretch study goes on.

In a module of its own: the fork it needs is unsafe in a process with other threads, which the browser
tests of other modules leave behind until their module ends."""

import os
import time
from pathlib import Path

import numpy as np
import pytest

from myocal.runtime.parallel import DeadlineExceeded, WorkerError, call_with_deadline, can_enforce_deadline
from myocal.stretch.simulation import StretchModel
from myocal.stretch.trials import Trial

SHORT = 0.1


def test_a_call_returns_raises_or_is_killed_at_its_deadline():
    assert can_enforce_deadline()
    assert call_with_deadline(5.0, lambda x: 2 * x, 21) == 42
    big = call_with_deadline(5.0, lambda: np.arange(2_000_000.0))  # larger than a pipe's buffer
    assert big.shape == (2_000_000,) and big[-1] == 1_999_999.0
    with pytest.raises(ZeroDivisionError):
        call_with_deadline(5.0, lambda: 1 / 0)
    t0 = time.perf_counter()
    with pytest.raises(DeadlineExceeded, match="still running after 0.5 s"):
        call_with_deadline(0.5, time.sleep, 60)
    assert time.perf_counter() - t0 < 5
    with pytest.raises(WorkerError, match="exit code 3"):
        call_with_deadline(5.0, os._exit, 3)
    leftover = os.popen(f"ps --ppid {os.getpid()} -o pid= -o stat=").read().split()
    assert "Z" not in "".join(leftover[1::2])  # every child reaped, none left as a zombie


@pytest.mark.parametrize("workers", [1, 2])
def test_a_start_that_grinds_inside_an_iteration_is_killed_at_its_hard_limit_and_the_study_goes_on(
        monkeypatch, workers):
    """Ipopt checks its wall-time guard only between iterations; a start still inside one at
    HARD_LIMIT_FACTOR x the guard is killed, recorded as such (no cost, no iterations), and the study
    takes the next start as it would after any failed one."""
    import time as _time

    from myocal.stretch import study

    assert can_enforce_deadline(), "threads left in this process: the fork the limit needs is unsafe"
    def fake_fit(kind, trials, element=None, start=None, max_iter=1000, verbose=False, max_wall_time_s=None):
        seed = 0 if start is None else next(k for k in (1, 2) if start.parameters == study.seeded_start(
            kind, None, k).parameters)
        if seed == 1:
            _time.sleep(60)  # one endless MUMPS factorisation
        model = StretchModel(kind, {"max_isometric_force": 10.0 + seed}, SHORT, element)
        return model, {"success": True, "cost": 0.2 * (1 + 1e-6 * seed), "iterations": 10, "wall_time_s": 0.01,
                       "status": "Solve_Succeeded"}

    pooled = {"rms_N": 1.0, "rms_percent_of_peak": 5.0}
    monkeypatch.setattr(study, "fit", fake_fit)
    monkeypatch.setattr(study, "_scores", lambda model, cal, pred: ({"calibration_pooled": pooled,
                                                                     "prediction_pooled": None}, {}))
    trials = [Trial(name="t", path=Path("t.csv"), time_s=np.zeros(2), length_change_m=np.zeros(2),
                    force_N=np.ones(2), stim_on_s=0.0, stim_off_s=1.0)]
    t0 = _time.perf_counter()
    doc, _ = study.run_study(trials, [], models=(("dm", None),), starts={"dm": 3}, max_wall_time_s=0.4,
                             workers=workers)
    assert _time.perf_counter() - t0 < 30
    starts = doc["models"]["dm"]["starts"]
    killed = starts["list"][1]
    assert killed["status"] == study.KILLED and killed["cost"] is None and killed["iterations"] is None
    assert 0.4 * study.HARD_LIMIT_FACTOR <= killed["wall_time_s"] < 10
    assert [r["seed"] for r in starts["list"]] == [0, 1, 2] and (starts["converged"], starts["best_seed"]) == (2, 0)
    assert doc["models"]["dm"]["converged"] and doc["limits"]["hard_limit_s_per_start"] == 0.4 * study.HARD_LIMIT_FACTOR
    text = __import__("myocal.reports.stretch", fromlist=["study_markdown"]).study_markdown(
        {**doc, "calibration_trials": {"t": "t.csv"}, "prediction_trials": {}})
    assert f"| dm | 1 | {study.KILLED} | - |" in text and "killed at 0.6 s if still inside an iteration" in text




def test_the_random_starts_wall_time_is_their_iteration_limit_at_the_declared_pace():
    from myocal.isometric.solve import RANDOM_START_SLOW_FACTOR, random_start_wall_time

    assert RANDOM_START_SLOW_FACTOR >= 1  # a start at the declared pace reaches its iteration limit first
    assert random_start_wall_time(0.01, 300) == 8.0  # 2 x 3 s, rounded up to a power of two
    assert random_start_wall_time(0.05, 300) == 32.0 and random_start_wall_time(1e-6, 300) == 1.0
    assert random_start_wall_time(0.05, 300, limit_s=10.0) == 10.0  # the problem's own limit wins


@pytest.mark.parametrize("workers", [1, 2])
def test_a_random_isometric_start_that_outlasts_its_limit_is_killed_and_the_fit_goes_on(tmp_path, monkeypatch,
                                                                                         workers):
    # the random starts of the shipped fit killed after 1 ms (their wall-time limit 1 s, HARD_LIMIT_FACTOR
    # 1e-3; each needs some 0.2 s): each is recorded as killed, with no cost and no iterations, and the fit is
    # the range continuation's, as without them
    import json

    from myocal.isometric import solve as solve_module
    from myocal.isometric.problem import load_problem
    from myocal.isometric.resolution import resolve
    from myocal.reports.fit import write_fit
    from myocal.runtime.parallel import KILLED

    root = Path(__file__).resolve().parents[1]
    monkeypatch.setattr(solve_module, "random_start_wall_time", lambda pace, iterations, limit=None: 1.0)
    monkeypatch.setattr(solve_module, "HARD_LIMIT_FACTOR", 1e-3)
    result = solve_module.solve(resolve(load_problem(root / "problems" / "width_slack.toml")), verbose=False,
                                workers=workers)
    random = [s for s in result.starts if s.get("max_iter") is not None]
    assert len(random) == 6 and all(s["status"] == KILLED and s["cost"] is None and s["iterations"] is None
                                    for s in random)
    assert result.success and result.best_start == 7 and result.random_start_limits["max_wall_time"] == 1.0
    assert result.iterations == sum(s["iterations"] for s in result.starts if s["iterations"] is not None)
    write_fit(tmp_path / "fit", result, figures="none")
    doc = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert doc["random_start_limits"] == {"max_iter": 300, "max_wall_time": 1.0}
    assert f"| 1 | {KILLED} | - | - |" in (tmp_path / "fit" / "report.md").read_text()

"""What a person sees in the terminal (issue 16): a quiet fit by default, Ipopt's tables on request."""

import io
import os
import time
from pathlib import Path

import casadi as ca
import pytest

from myocal.runtime import progress as terminal
from myocal.cli import main

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = str(ROOT / "problems" / "width_slack.toml")


def test_fit_prints_a_few_lines_and_ends_with_where_the_results_are(tmp_path, capsys):
    out = tmp_path / "fit"
    assert main(["fit", PROBLEM, "--out", str(out), "--figures", "none"]) == 0
    captured = capsys.readouterr()
    lines = (captured.out + captured.err).splitlines()
    assert len(lines) < 30, lines
    assert "iter    objective" not in captured.out  # no Ipopt table
    last = captured.out.splitlines()[-1]  # warnings go to stderr
    assert last.startswith("converged") and str(out / "fit.json") in last


def test_fit_quiet_prints_only_warnings_and_the_summary(tmp_path, capsys):
    assert main(["fit", PROBLEM, "--out", str(tmp_path / "q"), "--figures", "none", "--quiet"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 1 and out[0].startswith("converged")


def test_fit_verbose_shows_ipopt_tables(tmp_path, capsys):
    code = main(["fit", PROBLEM, "--out", str(tmp_path / "v"), "--figures", "none", "--verbose",
                 "--ipopt", "max_iter=2"])
    assert code == 3  # two iterations do not converge: reported as such
    out = capsys.readouterr().out
    # 7 starts, then the range continuation: the extrapolating fit and its stages, each a table
    from myocal.isometric.solve import CONTINUATION_STAGES

    assert out.count("iter    objective") == 7 + 1 + CONTINUATION_STAGES and "--- start 8 of 8 ---" in out


def test_no_progress_bar_when_the_output_is_not_a_terminal(tmp_path, capsys):
    assert main(["fit", PROBLEM, "--out", str(tmp_path / "f"), "--figures", "none"]) == 0
    captured = capsys.readouterr()
    assert "\r" not in captured.out + captured.err and "start/s" not in captured.err


@pytest.fixture
def drawn_bars():
    """Progress bars drawn into a buffer, as they would be on a terminal."""
    buffer = io.StringIO()
    terminal.configure(force=True, file=buffer)
    yield buffer
    terminal.configure(force=False)


def test_fit_shows_its_starts_as_they_finish_with_the_best_cost(tmp_path, drawn_bars):
    assert main(["fit", PROBLEM, "--out", str(tmp_path / "f"), "--figures", "none"]) == 0
    shown = drawn_bars.getvalue()
    # the best cost so far (1.252 for the physiological fit of the shipped subjects), to its printed digits
    assert "starts" in shown and "8/8" in shown and "best=1.25" in shown


def test_quiet_draws_no_bar_even_on_a_terminal(tmp_path, drawn_bars):
    assert main(["fit", PROBLEM, "--out", str(tmp_path / "f"), "--figures", "none", "--quiet"]) == 0
    assert drawn_bars.getvalue() == ""


def test_ipopt_progress_ticks_once_per_iteration_with_the_cost(drawn_bars):
    x = ca.SX.sym("x", 2)
    nlp = {"x": x, "f": (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2, "g": x[0] + x[1]}
    with terminal.progress(100, "rosenbrock", "iteration") as bar:
        solver = ca.nlpsol("s", "ipopt", nlp, {"print_time": False, "ipopt.print_level": 0,
                                               **terminal.ipopt_progress(bar, 2, 1, 0)})
        solver(x0=[-1.2, 1], lbg=-10, ubg=10)
        ticks, postfix = bar.bar.n, bar.bar.postfix
    iterations = solver.stats()["iter_count"]
    assert ticks == iterations + 1  # the starting point is reported too
    assert postfix.startswith("cost=") and abs(float(postfix[5:])) < 1e-6  # the last: Rosenbrock's minimum, 0


def test_a_bar_starts_no_thread_so_solves_under_it_stay_parallel(drawn_bars):
    import threading

    from myocal.runtime import parallel

    before = threading.active_count()
    with terminal.progress(4, "starts") as bar:
        assert bar.shown
        bar.update(1)
        assert threading.active_count() == before and not parallel._serial()
        pids = parallel.parallel_map(lambda i: (time.sleep(0.2), os.getpid())[1], 4, workers=2)
    assert os.getpid() not in pids and len(set(pids)) == 2  # two worker processes, not a serial fallback


def test_only_the_outermost_loop_draws_a_bar(drawn_bars):
    with terminal.progress(3, "outer") as outer:
        with terminal.progress(5, "inner") as inner:
            assert outer.shown and not inner.shown
            inner.update(1)  # a no-op, not an error
    with terminal.progress(0, "nothing to do") as empty:
        assert not empty.shown

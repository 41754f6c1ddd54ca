"""What a person sees in the terminal (issue 16): a quiet fit by default, Ipopt's tables on request."""

from pathlib import Path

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
    assert out.count("iter    objective") == 8 and "--- start 8 of 8 ---" in out

"""The command line: help, outputs in the named folder, clear errors without tracebacks."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from myocal.cli import main

ROOT = Path(__file__).resolve().parents[1]


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "myocal.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_help_lists_subcommands():
    out = run("--help")
    assert out.returncode == 0
    for name in ("moments", "params"):
        assert name in out.stdout


def test_moments_writes_figures_and_report_into_the_named_folder(tmp_path, in_browser):
    out_dir = tmp_path / "out"
    before = set(os.listdir(tmp_path))
    code = main(["moments", "--subjects", str(ROOT / "subjects" / "anderson2007_male_18_25"),
                 "--out", str(out_dir), "--pee", "off", "--force-length", "parabola"])
    assert code == 0
    assert set(os.listdir(tmp_path)) - before == {"out"}
    for name in ("moments_published.png", "moments_theoretical.png", "hip_extension_map_published.png",
                 "hamstrings_hip_extension_map_theoretical.png", "predictions.csv", "summary.json", "report.md"):
        assert (out_dir / name).stat().st_size > 0
    summary = json.loads((out_dir / "summary.json").read_text())
    ham = summary["hamstrings_hip_extension_at_neutral_Nm"]
    assert ham["theoretical"] < 0.02 * ham["published"]
    assert summary["rms_Nm"]["published"]["anderson2007_male_18_25"]["all"] > 0
    seen = in_browser(out_dir / "report.html", "moments_report.png")
    assert {i["file"] for i in seen["images"]} == set(summary["figures"])
    header = (out_dir / "predictions.csv").read_text().splitlines()[0]
    assert header.endswith("measured_moment_Nm,predicted_moment_Nm")


def test_bad_subject_file_gives_one_line_error_and_exit_2(tmp_path):
    folder = tmp_path / "s1"
    folder.mkdir()
    (folder / "subject.toml").write_text('id = "s1"\nbody_mass_kg = 70\nheight_m = 1.75\nsource = "x"\n')
    (folder / "isometric.csv").write_text("task,hip_flexion_deg,knee_flexion_deg,ankle_dorsiflexion_deg,moment_Nm\n"
                                          "hip_flexion,0,0,0,abc\n")
    out = run("moments", "--subjects", str(folder), "--out", str(tmp_path / "o"))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert f"{folder / 'isometric.csv'}:2:5:" in out.stderr
    assert not (tmp_path / "o" / "report.md").exists()


def test_params_prints_the_table():
    out = run("params", "theoretical")
    assert out.returncode == 0
    assert "soleus" in out.stdout and "0.54" in out.stdout


@pytest.mark.parametrize("args", [["moments", "--params", "no_such_set"], ["moments", "--posture", "1,2"]])
def test_bad_arguments_fail_clearly(args, tmp_path):
    out = run(*args, "--out", str(tmp_path / "o"))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr


def test_loop_help_lists_the_candidate_effects():
    """`myocal loop --help` names what --candidates takes (the list is made only when the help is shown)."""
    from myocal.isometric.effects import CANDIDATES

    out = run("loop", "--help")
    assert out.returncode == 0, out.stderr
    listed = out.stdout.split("candidate effects (--candidates):")[1]
    assert all(name in listed for name in CANDIDATES) and len(CANDIDATES) >= 6

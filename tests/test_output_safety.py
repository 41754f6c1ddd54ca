"""Output folders: written as a unit, only where myocal may write, never over an input (issue 11, 2-3)."""

import json
import os
import shutil
from pathlib import Path

import pytest
from fitting import make_subjects, write_problem

from myocal.cli import main
from myocal.fileio import MARKER, check_output_folder, is_myocal_folder, result_folder

ROOT = Path(__file__).resolve().parents[1]
TRIAL = ROOT / "data" / "herzog_leonard2002" / "trial43_isometric_short_3mmps.csv"


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    root = tmp_path_factory.mktemp("safety")
    subjects = make_subjects(root / "subjects", noise_sd=0.5, n_subjects=1, points=5)
    return write_problem(root / "p.toml", "published", subjects)


def siblings(folder: Path) -> set:
    return {p.name for p in folder.parent.iterdir()}


def test_codegen_refuses_a_folder_that_is_not_myocal_s(tmp_path, capsys):
    project = tmp_path / "project"
    project.mkdir()
    (project / "Makefile").write_text("all:\n\techo mine\n")
    assert main(["codegen", "--out", str(project), "--no-build"]) == 2
    assert "not myocal results" in capsys.readouterr().err
    assert (project / "Makefile").read_text() == "all:\n\techo mine\n"
    assert siblings(project) == {"project"}


def test_stretch_predict_never_writes_over_its_trial_or_a_foreign_file(tmp_path, capsys):
    trial = tmp_path / "trial.csv"
    shutil.copy(TRIAL, trial)
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"model": "hill", "short_length_m": 0.0975, "parameters": {
        "max_isometric_force": 22.0, "optimal_fiber_length": 0.038, "fiber_width": 0.6, "tendon_slack_length": 0.06}}))
    before = trial.read_bytes()
    assert main(["stretch", "predict", "--params", str(params), "--trial", str(trial), "--out", str(trial)]) == 2
    assert trial.read_bytes() == before
    notes = tmp_path / "notes.csv"
    notes.write_text("my,own\n1,2\n")
    assert main(["stretch", "predict", "--params", str(params), "--trial", str(trial), "--out", str(notes)]) == 2
    assert notes.read_text() == "my,own\n1,2\n"
    assert "not a myocal prediction" in capsys.readouterr().err
    # an earlier prediction is replaced
    pred = tmp_path / "pred.csv"
    assert main(["stretch", "predict", "--params", str(params), "--trial", str(trial), "--out", str(pred)]) == 0
    assert main(["stretch", "predict", "--params", str(params), "--trial", str(trial), "--out", str(pred)]) == 0


def test_synth_does_not_add_to_a_folder_of_measured_subjects(tmp_path):
    shipped = tmp_path / "subjects"
    shutil.copytree(ROOT / "subjects", shipped)
    before = sorted(os.listdir(shipped))
    assert main(["synth", "--out", str(shipped), "--n-subjects", "1", "--points", "3"]) == 2
    assert sorted(os.listdir(shipped)) == before
    # its own output it replaces as a whole
    own = tmp_path / "synthetic"
    assert main(["synth", "--out", str(own), "--n-subjects", "3", "--points", "3"]) == 0
    assert main(["synth", "--out", str(own), "--n-subjects", "1", "--points", "3"]) == 0
    assert sorted(p.name for p in own.iterdir() if p.is_dir()) == ["synth00"]


def test_a_failing_rerun_keeps_the_earlier_fit_and_writes_its_failure_beside_it(problem, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["fit", str(problem), "--out", str(out), "--quiet", "--ipopt", "max_iter=1"]) == 3
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(os.listdir(tmp_path / "out.failed")) == sorted([MARKER, "failure.json"])
    assert "earlier results in" in capsys.readouterr().err
    assert siblings(out) == {"out", "out.failed"}
    # a later success into out removes the failure record, which no longer describes it
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 0
    assert siblings(out) == {"out"}


def test_a_failing_first_run_writes_only_failure_json(problem, tmp_path):
    out = tmp_path / "out"
    assert main(["fit", str(problem), "--out", str(out), "--quiet", "--ipopt", "max_iter=1"]) == 3
    assert sorted(os.listdir(out)) == sorted([MARKER, "failure.json"])
    assert siblings(out) == {"out"}


def test_a_crash_while_writing_leaves_the_earlier_result_set_whole(problem, tmp_path, monkeypatch):
    from myocal.reports import fit as fit_report

    out = tmp_path / "out"
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def crash(*args, **kwargs):
        raise ZeroDivisionError("while drawing")

    monkeypatch.setattr(fit_report, "_figures", crash)
    with pytest.raises(ZeroDivisionError):
        main(["fit", str(problem), "--out", str(out), "--quiet"])
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert siblings(out) == {"out"}
    with pytest.raises(ZeroDivisionError):
        main(["fit", str(problem), "--out", str(tmp_path / "new"), "--quiet"])
    assert not (tmp_path / "new").exists() and siblings(out) == {"out"}


def test_ctrl_c_is_one_line_and_exit_130(problem, tmp_path, monkeypatch, capsys):
    from myocal.isometric import identification

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(identification, "solve", interrupted)
    assert main(["fit", str(problem), "--out", str(tmp_path / "out"), "--quiet"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("myocal: interrupted")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["file", "under_a_file"])
def test_an_output_path_that_cannot_be_a_folder_fails_before_the_work(problem, tmp_path, monkeypatch, kind):
    from myocal.isometric import identification

    calls = []
    monkeypatch.setattr(identification, "solve", lambda *a, **k: calls.append(1))
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    out = blocker if kind == "file" else blocker / "sub"
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 2
    assert calls == [] and blocker.read_text() == "x"


def test_folders_of_earlier_versions_are_recognised_by_their_result_files(tmp_path):
    old = tmp_path / "old"
    old.mkdir()
    (old / "fit.json").write_text("{}")
    (old / "report.md").write_text("")
    assert is_myocal_folder(old)
    check_output_folder(old)
    with result_folder(old, "fit") as tmp:
        (tmp / "fit.json").write_text("{\"new\": true}")
    assert sorted(os.listdir(old)) == sorted([MARKER, "fit.json"])
    assert json.loads((old / MARKER).read_text())["kind"] == "fit"


def test_an_output_folder_may_not_contain_an_input(tmp_path):
    from myocal.errors import InputError

    (tmp_path / "data").mkdir()
    with pytest.raises(InputError, match="contains the input"):
        check_output_folder(tmp_path, [tmp_path / "data" / "trial.csv"])


# ---------------------------------------------------------------------------
# one writer per output folder (issue 29, item 4)
# ---------------------------------------------------------------------------

def _hold_lock(out: Path):
    """Another process that takes ``out``'s lock and keeps it until killed."""
    import subprocess
    import sys

    code = ("import sys, time; from myocal.fileio import acquire_output_lock; acquire_output_lock(sys.argv[1]); "
            "print('held', flush=True); time.sleep(120)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_run_into_a_folder_being_written_refuses_before_any_work(problem, tmp_path, capsys):
    from myocal.fileio import lock_path

    out = tmp_path / "out"
    holder = _hold_lock(out)
    try:
        assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "being written by another myocal run" in err and f"pid {holder.pid}" in err
        assert not out.exists()
    finally:
        holder.kill()
        holder.wait()
    # its owner died: the lock is stale and taken over; released at the end of the command
    assert lock_path(out).exists()
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 0
    assert (out / "fit.json").is_file() and not lock_path(out).exists()


def test_a_lock_of_another_host_is_respected_and_an_empty_old_one_is_not(problem, tmp_path, capsys):
    from myocal.fileio import lock_path

    out = tmp_path / "out"
    lock_path(out).write_text(json.dumps({"pid": 1, "host": "another-machine", "started": "now"}))
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 2
    assert "another-machine" in capsys.readouterr().err
    lock_path(out).write_text("")  # a kill while the lock was written, long ago
    os.utime(lock_path(out), (1e9, 1e9))
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 0


def test_a_symlinked_out_is_followed_and_kept(problem, tmp_path):
    target = tmp_path / "target"
    assert main(["fit", str(problem), "--out", str(target), "--quiet"]) == 0
    old = (target / "fit.json").read_bytes()
    link = tmp_path / "link"
    link.symlink_to(target, target_is_directory=True)
    assert main(["fit", str(problem), "--out", str(link), "--quiet", "--ipopt", "tol=1e-6"]) == 0
    assert link.is_symlink() and os.path.realpath(link) == str(target)
    assert (target / "fit.json").read_bytes() != old  # the new fit is in the target
    assert siblings(target) == {"target", "link"}


def test_temporary_folders_a_killed_run_left_are_removed_by_the_next_run(problem, tmp_path):
    out = tmp_path / "out"
    for name in (".out.k1ll3d_x.tmp", ".out.abcdefgh.old"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "report.md").write_text("half")
    (tmp_path / ".out.b.abcdefgh.tmp").mkdir()  # another folder's ("out.b"): not ours to remove
    assert main(["fit", str(problem), "--out", str(out), "--quiet"]) == 0
    assert siblings(out) == {"out", ".out.b.abcdefgh.tmp"}


def test_params_into_an_unwritable_folder_is_an_error_not_a_traceback(tmp_path, capsys):
    if os.geteuid() == 0:  # root writes anywhere: make the folder vanish under it instead
        target = tmp_path / "gone" / "leg.toml"
        (tmp_path / "gone").mkdir()
        from myocal import fileio

        real = fileio.tempfile.mkstemp

        def refuse(*a, **k):
            raise PermissionError(13, "Permission denied")

        fileio.tempfile.mkstemp = refuse
        try:
            assert main(["params", "published", "--out", str(target)]) == 2
        finally:
            fileio.tempfile.mkstemp = real
    else:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o500)
        target = folder / "leg.toml"
        assert main(["params", "published", "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert "cannot be written" in err and "Traceback" not in err

"""Subject files: the shipped subjects load; every kind of bad input fails clearly."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from myocal.errors import InputError
from myocal.body.leg import TASKS, Task
from myocal.isometric.subjects import ISOMETRIC_HEADER, load_subject, load_subjects, read_isometric_csv, write_isometric_csv

ROOT = Path(__file__).resolve().parents[1]
SUBJECTS = ROOT / "subjects"
HEADER = ",".join(ISOMETRIC_HEADER)


def test_four_shipped_subjects_with_six_tasks_each():
    subjects = load_subjects([SUBJECTS])
    assert len(subjects) == 4
    assert {(s.sex, s.age_group) for s in subjects} == {("male", "18-25"), ("female", "18-25"),
                                                         ("male", "55-65"), ("female", "55-65")}
    for s in subjects:
        assert set(s.data.task_set) == set(TASKS)
        assert "group-mean" in s.extra["data_kind"]
        assert "body_size" in s.assumptions and "angle_ranges_deg" in s.assumptions


def test_shipped_subjects_are_what_the_build_script_writes(tmp_path):
    subprocess.run([sys.executable, str(ROOT / "scripts" / "build_anderson2007_subjects.py"), "--out", str(tmp_path)],
                   check=True, capture_output=True)
    for folder in sorted(SUBJECTS.iterdir()):
        for name in ("subject.toml", "isometric.csv"):
            assert (tmp_path / folder.name / name).read_text() == (folder / name).read_text()


def test_anderson_peak_value_at_c3():
    # Anderson et al. 2007, young male knee extension: C1 0.163, C3 1.133 rad; at theta = C3
    # the active part is C1 m g h; the passive part B2 exp(k2 theta) = -6.25 exp(-4.521 C3).
    s = load_subject(SUBJECTS / "anderson2007_male_18_25")
    ke = s.data.select(Task.KNEE_EXTENSION)
    theta = np.radians(ke.angles_deg[:, 1])
    model = 0.163 * s.body_mass_kg * 9.81 * s.height_m * np.cos(1.258 * (theta - 1.133)) - 6.25 * np.exp(-4.521 * theta)
    np.testing.assert_allclose(ke.moment_Nm, model, atol=1e-5)


def write(tmp_path, text, name="isometric.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("text,line,fragment", [
    ("", None, "empty file"),
    (HEADER + "\n", 1, "no data rows"),
    ("task,hip_flexion_deg,knee_flexion_deg,moment_Nm\nhip_flexion,0,0,10\n", 1, "missing column(s) ankle_dorsiflexion_deg"),
    (HEADER + ",notes\nhip_flexion,0,0,0,10,x\n", 1, "unexpected column(s) notes"),
    (HEADER + "\nhip_flexion,0,0,0,10\nhip_rotation,0,0,0,10\n", 3, "unknown task 'hip_rotation'"),
    (HEADER + "\nhip_flexion,0,abc,0,10\n", 2, "expected a number, found 'abc'"),
    (HEADER + "\nhip_flexion,0,0,0,nan\n", 2, "expected a finite number"),
    (HEADER + "\nhip_flexion,0,0,0,inf\n", 2, "expected a finite number"),
    (HEADER + "\nhip_flexion,200,0,0,10\n", 2, "outside the physiological range"),
    (HEADER + "\nknee_flexion,0,-40,0,10\n", 2, "outside the physiological range"),
    (HEADER + "\nhip_flexion,0,0,0,10\nhip_flexion,0,0,0,12\n", 3, "duplicate point"),
    (HEADER + "\nhip_flexion,0,0,10\n", 2, "expected 5 fields, found 4"),
])
def test_bad_isometric_files_name_file_line_and_expectation(tmp_path, text, line, fragment):
    path = write(tmp_path, text)
    with pytest.raises(InputError) as info:
        read_isometric_csv(path)
    err = info.value
    assert err.path == str(path)
    assert err.line == line
    assert fragment in err.message
    assert str(path) in str(err)


def test_column_is_reported_for_a_bad_number(tmp_path):
    path = write(tmp_path, HEADER + "\nhip_flexion,0,0,x,10\n")
    with pytest.raises(InputError) as info:
        read_isometric_csv(path)
    assert (info.value.line, info.value.column) == (2, 4)
    assert f"{path}:2:4:" in str(info.value)


def test_round_trip(tmp_path):
    tasks = [Task.HIP_FLEXION, Task.ANKLE_PLANTARFLEXION]
    angles = np.array([[10.0, 0.0, 0.0], [0.0, 0.0, -12.5]])
    moments = np.array([101.25, 87.5])
    write_isometric_csv(tmp_path / "isometric.csv", tasks, angles, moments)
    data = read_isometric_csv(tmp_path / "isometric.csv")
    assert data.tasks == tuple(tasks)
    np.testing.assert_array_equal(data.angles_deg, angles)
    np.testing.assert_array_equal(data.moment_Nm, moments)
    assert data.lines == (2, 3)


def make_subject(tmp_path, sid="s1", toml=None):
    folder = tmp_path / sid
    folder.mkdir()
    (folder / "subject.toml").write_text(toml if toml is not None else
                                         f'id = "{sid}"\nbody_mass_kg = 70\nheight_m = 1.75\nsource = "test"\n')
    (folder / "isometric.csv").write_text(HEADER + "\nhip_flexion,0,0,0,100\n")
    return folder


@pytest.mark.parametrize("toml,fragment", [
    ('id = "s1"\nheight_m = 1.75\nsource = "x"\n', "missing required key 'body_mass_kg'"),
    ('id = "s1"\nbody_mass_kg = "heavy"\nheight_m = 1.75\nsource = "x"\n', "body_mass_kg must be a number"),
    ('id = "other"\nbody_mass_kg = 70\nheight_m = 1.75\nsource = "x"\n', "differs from the folder name"),
    ('id = "s1"\nbody_mass_kg = 70\nheight_m = 17.5\nsource = "x"\n', "outside 1.0..2.3 m"),
    ('id = "s1"\nbody_mass_kg = 70\nheight_m = 1.75\nsource = \n', "not valid TOML"),
])
def test_bad_subject_toml(tmp_path, toml, fragment):
    folder = make_subject(tmp_path, toml=toml)
    with pytest.raises(InputError, match="subject.toml") as info:
        load_subject(folder)
    assert fragment in str(info.value)


@pytest.mark.parametrize("sid", ["a|b", "x[l](javascript:1)", "<b>", "_leading", "tab\tid", "a*b"])
def test_subject_ids_that_would_break_tables_and_file_names_are_refused(tmp_path, sid):
    folder = make_subject(tmp_path, sid, toml=f'id = "{sid}"\nbody_mass_kg = 70\nheight_m = 1.75\nsource = "x"\n'
                          .replace("\t", "\\t"))
    with pytest.raises(InputError, match="expected letters, digits, spaces") as info:
        load_subject(folder)
    assert info.value.line == 1


def test_subject_ids_with_spaces_dots_and_dashes_load(tmp_path):
    for sid in ("P01 visit-2.b", "Müller_3"):
        assert load_subject(make_subject(tmp_path, sid)).id == sid


def test_subject_lists(tmp_path):
    make_subject(tmp_path, "a")
    make_subject(tmp_path, "b")
    assert [s.id for s in load_subjects([tmp_path])] == ["a", "b"]
    assert [s.id for s in load_subjects([tmp_path / "b"])] == ["b"]
    with pytest.raises(InputError, match="no such folder"):
        load_subjects([tmp_path / "missing"])


def test_folder_without_subjects(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="neither a subject folder"):
        load_subjects([tmp_path / "empty"])


def test_a_subject_folder_without_subject_toml_is_an_error_not_skipped(tmp_path):
    for sid in ("anderson2007_female_55_65", "anderson2007_male_18_25"):
        shutil.copytree(SUBJECTS / sid, tmp_path / sid)
    misnamed = tmp_path / "anderson2007_male_18_25"
    (misnamed / "subject.toml").rename(misnamed / "Subject.toml")
    with pytest.raises(InputError, match="found Subject.toml; the name is case-sensitive") as info:
        load_subjects([tmp_path])
    assert "anderson2007_male_18_25" in str(info.value)
    (tmp_path / "notes").mkdir()
    (misnamed / "Subject.toml").rename(misnamed / "subject.toml")
    with pytest.raises(InputError, match="notes/subject.toml: missing"):
        load_subjects([tmp_path])
    (tmp_path / "notes").rmdir()
    (tmp_path / ".cache").mkdir()  # hidden folders are not subjects
    assert len(load_subjects([tmp_path])) == 2


def test_excel_bom_underscored_numbers_and_toml_positions(tmp_path):
    sid = "anderson2007_female_55_65"
    shutil.copytree(SUBJECTS / sid, tmp_path / sid)
    csv_path = tmp_path / sid / "isometric.csv"
    csv_path.write_bytes(b"\xef\xbb\xbf" + csv_path.read_bytes())  # Excel's "CSV UTF-8"
    assert len(load_subject(tmp_path / sid).data) > 0
    lines = csv_path.read_text(encoding="utf-8-sig").splitlines()
    fields = lines[1].split(",")
    fields[4] = "1_129.55"
    lines[1] = ",".join(fields)
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="expected a number, found '1_129.55'") as info:
        load_subject(tmp_path / sid)
    assert (info.value.line, info.value.column) == (2, 5)
    toml_path = tmp_path / sid / "subject.toml"
    toml_path.write_text('id = "x"\nheight_m = = 1\n')
    with pytest.raises(InputError) as info:
        load_subject(tmp_path / sid)
    assert info.value.line == 2 and info.value.column is not None and "(at line" not in info.value.message


def test_copied_subject_loads(tmp_path):
    shutil.copytree(SUBJECTS / "anderson2007_female_55_65", tmp_path / "anderson2007_female_55_65")
    assert load_subject(tmp_path / "anderson2007_female_55_65").height_m == pytest.approx(1.62)


def test_a_misspelt_subject_key_is_warned_about(tmp_path):
    sid = "anderson2007_female_55_65"
    shutil.copytree(SUBJECTS / sid, tmp_path / sid)
    meta = tmp_path / sid / "subject.toml"
    meta.write_text(meta.read_text() + "\nhieght_cm = 162\n" if "[" not in meta.read_text() else
                    "hieght_cm = 162\n" + meta.read_text())
    (w,) = [w for w in load_subject(tmp_path / sid).warnings if w["code"] == "subject_key"]
    assert "did you mean 'height_m'" in w["message"]
    assert all(w["code"] != "subject_key" for w in load_subject(SUBJECTS / sid).warnings)

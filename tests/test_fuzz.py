"""Property-based tests of every loader and of CLI entry points (issue 11, fuzzing).

The property: a mutated or random input gives a valid result or an :class:`InputError` (CLI: exit 2
with a ``myocal: error:`` line); never another exception, never a traceback, never a partial output.
Examples are small and few, so the whole file stays within about a minute of ``make test``; set
``MYOCAL_FUZZ_EXAMPLES`` for a longer run (``make bench`` does).
"""

import json
import os
import shutil
import tempfile
from importlib import resources
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from myocal.cli import main
from myocal.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
SUBJECT = ROOT / "subjects" / "anderson2007_male_18_25"
TRIAL = ROOT / "data" / "herzog_leonard2002" / "trial43_isometric_short_3mmps.csv"
EXAMPLES = int(os.environ.get("MYOCAL_FUZZ_EXAMPLES", "100"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                             HealthCheck.function_scoped_fixture])

#: replacements a hostile file might contain
TOKENS = ["", "0", "-1", "1e12", "nan", "inf", "abc", "1_0", "\"x\"", "[", "]", "=", ",", "\n", "\ufeff", "\x00",
          "true", "-0", "1e-300", "9" * 40, "  ", "#", "[model]", "[[x]]"]


def mutate(text: str, data) -> str:
    """A few edits of ``text``: a span replaced by a token, a line dropped or repeated, or random bytes."""
    kind = data.draw(st.sampled_from(["replace", "drop_line", "repeat_line", "truncate", "random"]))
    if kind == "random":
        return data.draw(st.text(max_size=200))
    lines = text.splitlines()
    if kind in ("drop_line", "repeat_line") and lines:
        i = data.draw(st.integers(0, len(lines) - 1))
        lines = lines[:i] + lines[i + 1:] if kind == "drop_line" else lines[:i + 1] + lines[i:]
        return "\n".join(lines) + "\n"
    if kind == "truncate":
        return text[:data.draw(st.integers(0, len(text)))]
    for _ in range(data.draw(st.integers(1, 3))):
        if not text:
            break
        i = data.draw(st.integers(0, len(text) - 1))
        j = min(len(text), i + data.draw(st.integers(0, 12)))
        text = text[:i] + data.draw(st.sampled_from(TOKENS)) + text[j:]
    return text


def loads_or_refuses(load, path):
    try:
        load(path)
    except InputError as exc:
        assert str(exc).startswith(str(path)) or str(path) in str(exc), str(exc)


@FUZZ
@given(data=st.data())
def test_isometric_csv(data, tmp_path_factory):
    from myocal.isometric.subjects import load_subject

    folder = tmp_path_factory.mktemp("s") / SUBJECT.name
    shutil.copytree(SUBJECT, folder)
    target = data.draw(st.sampled_from(["isometric.csv", "subject.toml"]))
    (folder / target).write_text(mutate((folder / target).read_text(), data), encoding="utf-8", errors="replace")
    loads_or_refuses(load_subject, folder)


@FUZZ
@given(data=st.data())
def test_leg_files(data, tmp_path_factory):
    from myocal.body.leg import load_leg

    text = resources.files("myocal.body").joinpath("data/leg8_gait2dc.toml").read_text()
    path = tmp_path_factory.mktemp("leg") / "leg.toml"
    path.write_text(mutate(text, data), encoding="utf-8", errors="replace")
    loads_or_refuses(load_leg, path)


@FUZZ
@given(data=st.data())
def test_problem_files(data, tmp_path_factory):
    from myocal.isometric.problem import load_problem

    path = tmp_path_factory.mktemp("p") / "problem.toml"
    path.write_text(mutate((ROOT / "problems" / "width_slack.toml").read_text(), data), encoding="utf-8",
                    errors="replace")
    loads_or_refuses(load_problem, path)


@FUZZ
@given(data=st.data())
def test_trial_files(data, tmp_path_factory):
    from myocal.stretch import load_trial

    lines = TRIAL.read_text().splitlines()[:400]  # small: 4 s of the recording
    path = tmp_path_factory.mktemp("t") / "trial.csv"
    path.write_text(mutate("\n".join(lines) + "\n", data), encoding="utf-8", errors="replace")
    loads_or_refuses(lambda p: load_trial(p, 0.5, 3.0), path)


PARAMS = {"model": "hill", "effect": None, "short_length_m": 0.0975, "step_s": 0.005,
          "parameters": {"max_isometric_force": 22.0, "optimal_fiber_length": 0.038, "fiber_width": 0.6,
                         "tendon_slack_length": 0.06}}
JSON_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10, 10), st.floats(allow_nan=True),
                        st.text(max_size=5), st.lists(st.integers(), max_size=2), st.dictionaries(st.text(max_size=3),
                                                                                                  st.integers(), max_size=2))


@FUZZ
@given(key=st.sampled_from(["model", "effect", "short_length_m", "step_s", "parameters", "max_isometric_force",
                            "fiber_width", "activation_time"]), value=JSON_VALUES)
def test_params_json_values(key, value, tmp_path_factory):
    from myocal.reports.stretch import read_params

    doc = json.loads(json.dumps(PARAMS))
    (doc["parameters"] if key not in doc else doc)[key] = value
    path = tmp_path_factory.mktemp("params") / "params.json"
    path.write_text(json.dumps(doc))
    loads_or_refuses(read_params, path)


@FUZZ
@given(muscle=st.sampled_from(["soleus", "vasti", "nope"]),
       key=st.sampled_from(["width", "tendon_slack_length_m", "optimal_pennation_angle_rad", "x"]), value=JSON_VALUES)
def test_fit_json_values(muscle, key, value, tmp_path_factory):
    from myocal.reports.fit import leg_from_fit

    path = tmp_path_factory.mktemp("fit") / "fit.json"
    path.write_text(json.dumps({"success": True, "model": {"parameter_set": "published"},
                                "muscles": {muscle: {key: value}}}))
    loads_or_refuses(leg_from_fit, path)


@settings(max_examples=max(10, EXAMPLES // 4), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_cli_on_mutated_inputs_never_leaves_a_partial_folder(data, capsys):
    """``myocal params`` and ``codegen --no-build`` on mutated leg files: exit 0 or 2, nothing half-written."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        text = resources.files("myocal.body").joinpath("data/leg8_gait2dc.toml").read_text()
        leg = tmp / "leg.toml"
        leg.write_text(mutate(text, data), encoding="utf-8", errors="replace")
        assert main(["params", str(leg)]) in (0, 2)
        code = main(["codegen", "--params", str(leg), "--out", str(tmp / "c"), "--no-build"])
        err = capsys.readouterr().err
        assert code in (0, 2) and "Traceback" not in err
        assert (code == 0) == (tmp / "c").exists()
        assert sorted(p.name for p in tmp.iterdir() if p.name.startswith(".")) == []
        if code == 2:
            assert "myocal: error:" in err

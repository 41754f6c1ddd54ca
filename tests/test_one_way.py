"""One way to do each thing: one table of Ipopt defaults for every NLP, one strength-scale range for
bounds, priors and populations."""

import pytest

from myocal.body.parameter_sets import parameter_set
from myocal.errors import InputError
from myocal.isometric.identification import resolve
from myocal.isometric.population import load_population
from myocal.isometric.problem import STRENGTH_SCALE_LIMITS, load_problem, physical_limits
from myocal.numerics.ipopt import IPOPT_DEFAULTS, ipopt_defaults, ipopt_option_error

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("kind", ["isometric", "stretch", "stretch:hill", "stretch:dm"])
def test_every_kind_gets_options_ipopt_accepts_with_the_shared_row_under_them(kind):
    options = ipopt_defaults(kind)
    assert ipopt_option_error(options) is None
    assert {k: options[k] for k in IPOPT_DEFAULTS["all"]} == IPOPT_DEFAULTS["all"]


def test_a_family_row_refines_its_kind_and_a_family_without_one_gets_the_kind():
    assert ipopt_defaults("stretch:hill") == {**ipopt_defaults("stretch"), **IPOPT_DEFAULTS["stretch:hill"]}
    assert ipopt_defaults("stretch:dm") == ipopt_defaults("stretch")
    assert ipopt_defaults("isometric")["tol"] < ipopt_defaults("stretch")["tol"]
    with pytest.raises(KeyError, match="isometric, stretch"):
        ipopt_defaults("no_such_kind")


def test_the_defaults_are_a_fresh_dict_each_time():
    ipopt_defaults("isometric")["tol"] = 1.0
    assert ipopt_defaults("isometric")["tol"] == IPOPT_DEFAULTS["isometric"]["tol"] != 1.0


def test_one_strength_scale_range_for_bounds_priors_and_populations(tmp_path):
    low, high = STRENGTH_SCALE_LIMITS
    assert physical_limits("strength_scale") == STRENGTH_SCALE_LIMITS and 0 < low < 0.3 and 2 < high
    # the shipped problems' bounds are inside it
    text = (ROOT / "problems" / "width_slack.toml").read_text()
    assert f"lower = {low}" in text and f"upper = {high}" in text
    outside = 1.2 * high
    problem = tmp_path / "p.toml"
    problem.write_text(text.replace(f"upper = {high}", f"upper = {outside}").replace('"../subjects"', f'"{ROOT / "subjects"}"'))
    with pytest.raises(InputError, match=f"physical range {low:g}..{high:g} of strength_scale"):
        resolve(load_problem(problem))
    population = tmp_path / "pop.toml"
    for mean, refused in ((0.9 * high, False), (outside, True)):
        population.write_text(f"[parameters.strength_scale]\nmean = {mean}\nsd = 0.01\n")
        if refused:
            with pytest.raises(InputError, match="outside the physical range"):
                load_population(population, lambda n: parameter_set("published")[1])
        else:
            load_population(population, lambda n: parameter_set("published")[1])


def test_every_writer_records_the_command_it_is_given_not_the_process_argv(tmp_path):
    """main(argv) called from Python (here from pytest, whose sys.argv is pytest's) records its own argv."""
    import json

    from myocal.cli import main
    from myocal.fileio import process_command

    out = tmp_path / "moments"
    argv = ["moments", "--params", "published", "--out", str(out)]
    assert main(argv) == 0
    recorded = json.loads((out / "summary.json").read_text())["command"]
    assert recorded == "myocal " + " ".join(argv) != process_command()
    assert ("myocal " + " ".join(argv)) in (out / "report.html").read_text()


def test_one_table_renders_to_markdown_and_html_with_one_number_format(tmp_path):
    from myocal.reports.html import Summary, render
    from myocal.reports.tables import Table, fmt, json_number

    assert [fmt(None), fmt(float("nan")), fmt(float("inf")), fmt(1234.5678, ".4g"), fmt("text"), fmt(True)] == \
        ["-", "-", "-", "1235", "text", "True"]
    assert [json_number(None), json_number(float("nan")), json_number(2)] == [None, None, 2.0]
    table = Table("Estimates", ["parameter", "value"], [["fiber_width[soleus]", fmt(0.51234)], ["a|b", fmt(None)]],
                  note="from the test")
    lines = table.markdown(caption=True)
    assert lines[:4] == ["**Estimates**", "", "| parameter | value |", "|---|---|"]
    assert lines[4] == "| fiber_width[soleus] | 0.512 |" and lines[5] == "| a\\|b | - |" and lines[-1] == "from the test"
    page = render(tmp_path, Summary("t", "ok", tables=[table]), "\n".join(table.markdown()))
    assert page.count("fiber_width[soleus]") == 2 and page.count("0.512") == 2  # summary and report, one table


def test_the_titin_element_is_an_element_and_its_old_name_still_works_with_a_warning(tmp_path, capsys):
    import json
    import warnings

    from myocal.cli import main
    from myocal.muscle import titin
    from myocal.reports.stretch import read_params

    assert titin.MODEL.element == "titin"
    with pytest.warns(DeprecationWarning, match="now MuscleModel.element"):
        assert titin.MODEL.effect == "titin"
    legacy = tmp_path / "params.json"  # a params.json of myocal 0.2
    from myocal.stretch.calibration import default_parameters

    legacy.write_text(json.dumps({"model": "hill", "effect": "titin", "short_length_m": 0.1,
                                  "parameters": default_parameters("hill", "titin")}))
    model = read_params(legacy)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert model.element == "titin" and model.model is titin.MODEL
    # the command line: --effect is read as --element, with a warning naming the new option
    code = main(["stretch", "fit", "--model", "hill", "--effect", "titin", "--trials", str(tmp_path / "none.csv"),
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert "--effect is now --element" in err and "use --element titin" in err
    assert code == 2 and "none.csv" in err  # then the run goes on as with --element, to the missing trial


def test_every_markdown_table_of_a_report_is_a_table():
    # a hand-built row does not escape a '|' in a subject id or file name (tables.cell) and formats a
    # missing number by hand (a killed start's cost is None); every report builds its tables as Table
    from pathlib import Path

    import myocal.reports as reports

    hand_built = [f"{path.name}:{k + 1}" for path in sorted(Path(reports.__file__).parent.glob("*.py"))
                  if path.name != "tables.py"
                  for k, line in enumerate(path.read_text().splitlines()) if "|---" in line or "---|" in line]
    assert hand_built == []


def test_a_study_whose_every_start_was_killed_is_reported_not_a_crash():
    from myocal.reports.stretch import study_markdown
    from myocal.stretch.study import KILLED

    doc = {"calibration_trials": {"trial45": "trial45.csv"}, "prediction_trials": {}, "warnings": [], "limits": {},
           "models": {"dm": {"converged": False, "fit": {"status": KILLED, "iterations": None, "cost": None,
                                                          "wall_time_s": 271.0, "at_bound": []}}}}
    text = study_markdown(doc)
    assert f"| dm | {KILLED} | - | 271 | - | - |" in text
    assert "Not converged (no parameters, no predictions): dm." in text and "No model converged" in text

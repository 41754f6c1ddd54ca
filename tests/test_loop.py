"""The residual loop on generated data with planted (undeclared) effects.

Magnitudes and posture grids vary (the loop is judged on data from other generators too).
The fitted model frees widths and strength; SEE slack stays fixed, because with constant
moment arms a constant angle offset is exactly a change of every SEE slack length (see
test_angle_offset_is_absorbed_by_free_slack_lengths).
"""

import json
import re
import zlib
from pathlib import Path

import numpy as np
import pytest

from fitting import write_loop_problem
from myocal.cli import main
from myocal.body.leg import TASKS, ModelOptions, load_leg
from myocal.errors import InputError
from myocal.isometric.effects import CANDIDATES, planted_values
from myocal.isometric.identification import resolve, solve
from myocal.isometric.loop import run_loop, score_test
from myocal.isometric.problem import load_problem
from myocal.isometric.synth import SyntheticSubject, posture_grid, write_with_effects

#: the truth of these generated data: the published set, whose equilibria leave the physiological range on
#: synth's grid, so these tests of the loop's machinery fit the extrapolating model (tests/test_operating_range.py
#: has loops in the physiological range)
LEG = load_leg()
ROOT = Path(__file__).resolve().parents[1]
OPTIONS = ModelOptions(parallel_elastic=False)
GRIDS = {
    "coarse": lambda t: posture_grid(t, 5),
    "shifted": lambda t: posture_grid(t, 7, sweep_deg={"hip": (-10.0, 70.0), "knee": (10.0, 110.0),
                                                       "ankle": (-25.0, 20.0)},
                                      other_deg={"hip": {"knee_flexion_deg": (10.0, 70.0), "ankle_dorsiflexion_deg": (5.0,)},
                                                 "knee": {"hip_flexion_deg": (20.0, 80.0), "ankle_dorsiflexion_deg": (-5.0,)},
                                                 "ankle": {"hip_flexion_deg": (10.0,), "knee_flexion_deg": (5.0, 60.0)}}),
}


def make_data(folder, effects, grid="coarse", noise=2.0, seed=0):
    subjects = [SyntheticSubject("s1", 1.80, 75.0, 1.0, noise), SyntheticSubject("s2", 1.66, 60.0, 0.8, noise)]
    postures = {t: GRIDS[grid](t) for t in TASKS}
    planted = {name: planted_values(name, mag, LEG) for name, mag in effects.items()}
    write_with_effects(folder, LEG, subjects, OPTIONS, postures, planted, np.random.default_rng(seed))
    return folder


def write_problem(path, subjects, slack=False):
    return write_loop_problem(path, subjects, slack=slack)


CASES = [(name, mag, grid) for name in CANDIDATES for mag, grid in ((0.7, "coarse"), (1.5, "shifted"))]


@pytest.mark.slow
@pytest.mark.parametrize("name,magnitude,grid", CASES, ids=[f"{n}-{m}-{g}" for n, m, g in CASES])
def test_loop_adds_the_planted_effect_first(tmp_path, name, magnitude, grid):
    data = make_data(tmp_path / "subjects", {name: magnitude}, grid, seed=zlib.crc32(name.encode()) % 1000)
    result = run_loop(load_problem(write_problem(tmp_path / "p.toml", data)), max_steps=1, log=lambda *_: None)
    assert result.effects_added == [name], [(s["effect"], s["accepted"]) for s in result.steps]
    accepted = [s for s in result.steps if s["accepted"]][0]
    assert accepted["heldout_rms_after_Nm"] < accepted["heldout_rms_before_Nm"]


@pytest.mark.slow
@pytest.mark.parametrize("grid,seed", [("coarse", 3), ("shifted", 11)])
def test_noise_only_data_gets_no_effect(tmp_path, grid, seed):
    data = make_data(tmp_path / "subjects", {}, grid, seed=seed)
    result = run_loop(load_problem(write_problem(tmp_path / "p.toml", data)), log=lambda *_: None)
    assert result.effects_added == []
    assert result.final.rms_Nm() == pytest.approx(result.baseline.rms_Nm())


@pytest.mark.slow
def test_two_planted_effects_are_both_found(tmp_path, in_browser):
    data = make_data(tmp_path / "subjects", {"coactivation": 1.0, "moment_arm_variation": 1.0}, "coarse", seed=5)
    out = tmp_path / "out"
    code = main(["loop", str(write_problem(tmp_path / "p.toml", data)), "--out", str(out)])
    assert code == 0
    doc = json.loads((out / "loop.json").read_text())
    assert set(doc["effects_added"]) == {"coactivation", "moment_arm_variation"}
    assert doc["final"]["heldout_rms_Nm"] < doc["baseline"]["heldout_rms_Nm"]
    for key in ("effect", "accepted", "rms_before_Nm", "rms_after_Nm", "heldout_rms_before_Nm",
                "heldout_rms_after_Nm", "evidence"):
        assert all(key in s for s in doc["steps"])
    assert doc["baseline"]["rms_Nm"] > doc["final"]["rms_Nm"]
    assert "parameters" in doc["final"] and (out / "report.md").is_file()
    seen = in_browser(out / "report.html", "loop_report.png")
    assert {i["file"] for i in seen["images"]} == set(doc["figures"])
    assert {"residual_before.png", "residual_postures_after.png"} <= set(doc["figures"])


def test_angle_offset_is_absorbed_by_free_slack_lengths(tmp_path):
    # Lm = L0 - r (q + delta) = (L0 - r delta) - r q: with constant moment arms an angle offset
    # is exactly a shift of every muscle-tendon length, which free SEE slack lengths absorb.
    data = make_data(tmp_path / "subjects", {"angle_offset": 1.0}, "coarse", noise=1.0)
    fit = solve(resolve(load_problem(write_problem(tmp_path / "p.toml", data, slack=True))), verbose=False)
    assert fit.rms_Nm() < 1.3  # noise level: nothing left to explain
    from myocal.isometric.effects import make_effect

    test = score_test(fit, make_effect("angle_offset"))
    assert test["p_value"] > 1e-3
    # ... and the loop says why: the offset common to both subjects is aliased, joint by joint, with
    # the slack lengths of the muscles crossing that joint; only the subjects' differences are tested
    aliased = test["aliased"]
    assert len(aliased) == 3 and test["df"] == 3
    slack_of = {j: {f"tendon_slack_length[{m.name}]" for m in LEG.muscles if m.path.moment_arms[i] != 0}
                for i, j in enumerate(("hip", "knee", "ankle"))}
    for a in aliased:
        assert a["cosine"] > 0.999 and a["effect"] == "angle_offset" and "slack" in a["hint"]
        assert all(w.startswith("tendon_slack_length") for w in a["with"])
        # a common offset: both subjects' offsets of a joint with equal weight
        joints = {k.split("_")[0] for k in a["direction"]}
        subjects = {k.split("[")[1].rstrip("]") for k in a["direction"] if abs(a["direction"][k]) > 0.3}
        assert subjects == {"s1", "s2"}
        for j in joints:
            pair = [w for k, w in a["direction"].items() if k.startswith(j)]
            if len(pair) == 2:
                assert pair[0] == pytest.approx(pair[1], abs=0.05)
    assert set().union(*(a["with"] for a in aliased)) <= set().union(*slack_of.values())


@pytest.mark.slow
def test_offsets_that_differ_between_subjects_are_seen_but_not_accepted_with_free_slack_lengths(tmp_path):
    # a dynamometer re-aligned for every subject: the knee offsets differ between the subjects, which the
    # shared slack lengths cannot absorb, so the score test sees them; but the offsets' common part is
    # aliased with the slack lengths, so no offset of the refit has a finite interval (only differences
    # are determined): a refit whose parameters the data do not determine is not a finding, and the loop
    # says why instead of accepting it
    deg = np.pi / 180
    planted = {"angle_offset": {"knee_offset_rad[s1]": 9 * deg, "knee_offset_rad[s2]": -7 * deg,
                                "hip_offset_rad": 0.0, "ankle_offset_rad": 0.0}}
    subjects = [SyntheticSubject("s1", 1.80, 75.0, 1.0, 1.0), SyntheticSubject("s2", 1.66, 60.0, 0.8, 1.0)]
    folder = tmp_path / "subjects"
    write_with_effects(folder, LEG, subjects, OPTIONS, {t: GRIDS["coarse"](t) for t in TASKS}, planted,
                       np.random.default_rng(4))
    spec = load_problem(write_problem(tmp_path / "p.toml", folder, slack=True))
    fit = solve(resolve(spec), verbose=False)
    from myocal.isometric.effects import make_effect

    test = score_test(fit, make_effect("angle_offset"))
    assert test["p_value"] < 1e-6 and len(test["aliased"]) == 3
    result = run_loop(spec, max_steps=1, candidates=["angle_offset", "coactivation", "activation_deficit"],
                      log=lambda *_: None)
    assert result.effects_added == []
    assert [r["effect"] for r in result.rejected] == ["angle_offset"] and result.rejected[0]["round"] == 1
    assert "without a finite 95 % interval" in result.rejected[0]["reason"]
    assert "not identifiable" in result.rejected[0]["reason"]
    # without free slack lengths nothing is aliased: the same offsets are accepted, each determined
    spec = load_problem(write_problem(tmp_path / "fixed.toml", folder, slack=False))
    result = run_loop(spec, max_steps=1, candidates=["angle_offset", "coactivation"], log=lambda *_: None)
    assert result.effects_added == ["angle_offset"], result.rejected
    values = {e.parameter.label: e.value for e in result.final.estimates}
    assert values["angle_offset.knee_offset_rad[s1]"] == pytest.approx(9 * deg, abs=2 * deg)
    assert values["angle_offset.knee_offset_rad[s2]"] == pytest.approx(-7 * deg, abs=2 * deg)


def test_loop_rejects_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="no such folder"):
        run_loop(load_problem(write_problem(tmp_path / "p.toml", tmp_path / "none")), log=lambda *_: None)
    empty = tmp_path / "empty.toml"
    empty.write_text("[parameters.fiber_width]\nmuscles = [\"soleus\"]\n")
    with pytest.raises(InputError, match="no subjects"):
        run_loop(load_problem(empty), log=lambda *_: None)
    # a subject with one task only
    folder = tmp_path / "one" / "s1"
    folder.mkdir(parents=True)
    (folder / "subject.toml").write_text('id = "s1"\nbody_mass_kg = 70\nheight_m = 1.75\nsource = "test"\n')
    rows = ["task,hip_flexion_deg,knee_flexion_deg,ankle_dorsiflexion_deg,moment_Nm"]
    rows += [f"knee_extension,80,{k},0,{100 + k}" for k in range(0, 100, 10)]
    (folder / "isometric.csv").write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match="only the task knee_extension") as info:
        run_loop(load_problem(write_problem(tmp_path / "q.toml", tmp_path / "one")), log=lambda *_: None)
    assert "isometric.csv" in str(info.value)
    assert main(["loop", str(tmp_path / "q.toml"), "--out", str(tmp_path / "o")]) == 2


def _backward_one_at_a_time(baseline, current, current_cv, added):
    """The backward pass as defined: each added effect tested in turn against the current model, one
    refit and cross-validation after the other (the reference for the pass that runs them ahead)."""
    from myocal.isometric.loop import HELDOUT_ALPHA, _current_values, _refit_subset, cross_validate, \
        paired_improvement

    decisions = []
    for name in list(added):
        if len(added) < 2:
            break
        reduced = _refit_subset(baseline, [n for n in added if n != name], _current_values(current))
        if reduced is None or not reduced.success:
            decisions.append((name, "kept", None))
            continue
        reduced_cv = cross_validate(reduced)
        test = paired_improvement(reduced_cv, current_cv)
        removed = reduced_cv["converged"] and test["p_value"] >= HELDOUT_ALPHA
        decisions.append((name, "removed" if removed else "kept", (reduced.rms_Nm(), reduced_cv["rms_Nm"],
                                                                   test["t"], test["p_value"])))
        if removed:
            added.remove(name)
            current, current_cv = reduced, reduced_cv
    return decisions, current, current_cv


@pytest.mark.parametrize("workers", [2, 1])
def test_the_backward_pass_run_ahead_decides_as_one_test_after_the_other(tmp_path, workers):
    # two effects the data do not have and the one they do: the pass must remove an absent one,
    # after which the later tests are against the smaller model (their run-ahead refits are redone)
    from myocal.isometric.effects import make_effect
    from myocal.isometric.loop import _backward_pass, _current_values, _refit_subset, cross_validate
    from myocal.runtime.parallel import set_default_workers

    data = make_data(tmp_path / "subjects", {"coactivation": 1.0}, "coarse", seed=5)
    baseline = solve(resolve(load_problem(write_problem(tmp_path / "p.toml", data))), verbose=False)
    order = ["angle_offset", "coactivation", "activation_deficit"]
    full = _refit_subset(baseline, order, _current_values(baseline))
    assert full is not None and full.success
    full_cv = cross_validate(full)
    expected, expected_current, expected_cv = _backward_one_at_a_time(baseline, full, full_cv, list(order))
    assert any(d[1] == "removed" for d in expected[:-1]), expected  # a removal with tests after it
    # from nothing, as in a loop: the reference's NLPs are not there to be inherited by the workers
    baseline.ident.forget_extensions()

    added, steps = list(order), []
    previous = set_default_workers(workers)  # 1: no worker processes, so no refits ahead
    try:
        current, current_cv = _backward_pass(baseline, full, full_cv, added, steps, lambda *_: None)
    finally:
        set_default_workers(previous)
    got = [(s["effect"], "removed" if s["evidence"]["backward_pass"].startswith("removed") else "kept",
            None if s["rms_after_Nm"] is None else (s["rms_after_Nm"], s["heldout_rms_after_Nm"],
                                                    s["evidence"]["heldout_paired_t"],
                                                    s["evidence"]["heldout_p_value"]))
           for s in steps]
    assert got == expected
    assert added == [n for n, what, _ in expected if what != "removed"] + \
        [n for n in order if n not in {d[0] for d in expected}]
    np.testing.assert_array_equal(current.x, expected_current.x)
    assert current_cv["rms_Nm"] == expected_cv["rms_Nm"]
    # the model kept is whole again: it can be solved and reported like any fit
    assert {e.name for e in current.ident.effects} == set(added)
    again = solve(current.ident, verbose=False, x0=current.x)
    assert again.success and again.cost == pytest.approx(current.cost, rel=1e-9)
    assert make_effect("coactivation").name in added


def _decisions(result):
    return ([[(r["effect"], r["statistic"], r["p_value"]) for r in ranked] for ranked in result.rankings],
            [(s["effect"], s["accepted"], s["rms_after_Nm"], s["heldout_rms_after_Nm"]) for s in result.steps],
            result.effects_added, result.final.cost)


def test_the_loop_decides_alike_with_and_without_worker_processes(tmp_path):
    # the score test run ahead in this process (the lead candidate's) and the backward pass's refits run
    # ahead must not change a decision or a number: serial and parallel runs agree exactly, a repeated
    # candidate is one candidate, and the tests keep the candidates' order
    from myocal.runtime.parallel import set_default_workers

    data = make_data(tmp_path / "subjects", {"coactivation": 1.0}, "coarse", seed=5)
    spec = load_problem(write_problem(tmp_path / "p.toml", data))
    candidates = ["angle_offset", "coactivation", "activation_deficit"]
    runs = {}
    for workers, names in ((2, candidates), (1, candidates), (2, candidates + ["coactivation", "angle_offset"])):
        previous = set_default_workers(workers)
        try:
            runs[workers, len(names)] = _decisions(run_loop(spec, candidates=names, max_steps=2, log=lambda *_: None))
        finally:
            set_default_workers(previous)
    reference = runs[2, 3]
    assert "coactivation" in reference[2]
    assert runs[1, 3] == reference and runs[2, 5] == reference
    assert sorted(e for e, _, _ in reference[0][0]) == sorted(candidates)


def test_a_one_candidate_loop_on_the_shipped_subjects_rejects_offsets_at_their_bounds():
    # on the shipped subjects the physiological fit's refit with angle offsets puts offsets at their
    # 25 deg bounds (the loop of earlier versions accepted such a model): the loop records why it rejects it
    # and ends with the declared model
    from myocal.isometric.loop import LoopResult

    logged = []
    result: LoopResult = run_loop(load_problem(ROOT / "problems" / "width_slack.toml"), candidates=["angle_offset"],
                                  log=logged.append)
    assert result.effects_added == []
    assert [r["effect"] for r in result.rejected] == ["angle_offset"]
    assert re.search(r"angle_offset\.\w+_offset_rad\[\w+\] = -?0\.4363 at its (lower|upper) bound", result.rejected[0]["reason"])
    assert any("rejected: refitted" in line for line in logged)
    assert result.final is result.baseline and result.final.success
    # the refit's starts are in the record with their limits: the neutral one the problem's max_iter, the
    # drawn ones loop.REFIT_DRAWN_MAX_ITER, none past its limit
    from myocal.isometric.loop import EXTRA_STARTS, REFIT_DRAWN_MAX_ITER

    evidence = next(s for s in result.steps if s["effect"] == "angle_offset")["evidence"]
    starts = evidence["refit_starts"]
    assert [s["start"] for s in starts] == list(range(1 + EXTRA_STARTS)) and starts[0]["from"] == "neutral"
    assert starts[0]["max_iter"] == 300 and all(s["max_iter"] == REFIT_DRAWN_MAX_ITER for s in starts[1:]
                                                if s["cost"] is not None)
    assert all(s["iterations"] == s["max_iter"] for s in starts if s["status"] == "Maximum_Iterations_Exceeded")
    # the refit kept is the lowest converged start
    converged = [s for s in starts if s["status"] == "Solve_Succeeded"]
    assert starts[evidence["refit_best_start"]]["cost"] == min(s["cost"] for s in converged)
    # the report lists every aliased direction: two of one effect naming the same parameters with other
    # loadings are two directions
    from myocal.reports.loop import loop_dict, report

    doc = loop_dict(result)
    assert doc["rejected"] == result.rejected and "Rejected although" in report(doc)
    assert doc["final"]["constraints"]["active_fiber_length"] == [0.5, 1.8]
    assert all(0.5 - 1e-6 <= v[0] <= v[1] <= 1.8 + 1e-6 for v in doc["final"]["fiber_length_at_data"].values())
    base = {"effect": "optimal_length_scale", "cosine": 0.999, "with": ["fiber_width[soleus]"], "hint": "h", "round": 1}
    doc["aliased"] = [{**base, "direction": {"a_scale": 1.0, "b_scale": -0.07}},
                      {**base, "direction": {"b_scale": 1.0, "a_scale": 0.09}},
                      {**base, "direction": {"a_scale": 1.0, "b_scale": -0.07}}]  # the first again: listed once
    listed = [line for line in report(doc).splitlines() if line.startswith("- round 1, `optimal_length_scale`")]
    assert len(listed) == 2, listed


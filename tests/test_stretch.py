"""Stretch trials: loading, simulation of the Hill, Hill + titin and DM models, calibration, CLI."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from myocal.errors import InputError
from myocal.muscle.crossbridge import DMParameters
from myocal.muscle.hill import HillParameters
from myocal.muscle import hill, titin
from myocal.reports.stretch import write_study
from myocal.stretch import StretchModel, Trial, load_trial, simulate, simulate_dm, simulate_hill
from myocal.stretch.calibration import fit
from myocal.stretch.metrics import trial_errors

DATA = Path(__file__).resolve().parents[1] / "data" / "herzog_leonard2002"
HILL = HillParameters(22.0, 0.038, 0.6, 0.06, pee_slack_length=1.1, activation_time=0.03,
                      deactivation_time=0.06, max_contraction_velocity=10)
SHORT = 0.038 * 0.95 + 0.06 * 1.04


def ramp_trial(stretch_mm=0.0, speed_mm_s=1.0, duration=2.0, on=0.2, off=1.5, start=0.8, sample=0.01, name="ramp",
               exact=True):
    """A hold-ramp-hold trial; ``exact``: the length drives the models as given (no low-pass filter)."""
    t = np.arange(0, duration, sample)
    dl = np.clip((t - start) * speed_mm_s, 0, stretch_mm) * 1e-3
    return Trial(name, Path(f"{name}.csv"), t, dl, np.zeros(t.size), on, off, None if exact else 10.0)


def test_hill_simulation_of_an_isometric_trial_equals_the_isometric_equilibrium():
    from myocal.numerics.equilibrium import solve_isometric

    # 8 s: after deactivation a slack muscle relaxes to rest only through its damping against the
    # slack elements' 0.01 Fmax/m (time constant ~1.3 s here)
    trial = ramp_trial(duration=8.0)
    force = simulate_hill(trial, HILL, SHORT)
    eq = solve_isometric(hill.isometric_function(), [1.0], [SHORT], HILL.to_vector())
    assert force[np.searchsorted(trial.time_s, 1.45)] == pytest.approx(eq.force[0], rel=1e-6)
    rest = solve_isometric(hill.isometric_function(), [0.0], [SHORT], HILL.to_vector())
    assert force[0] == pytest.approx(rest.force[0], rel=1e-9)
    assert force[-1] == pytest.approx(rest.force[0], rel=1e-3, abs=1e-3)


def titin_vector(stiffness=1.0, release_time=2.0):
    return np.concatenate([HILL.to_vector(), [stiffness, release_time]])


def test_titin_element_is_unloaded_in_isometric_contractions_and_raises_force_after_a_stretch():
    hill_model, titin_model = hill.MODEL, titin.MODEL
    iso = ramp_trial(duration=3.0)
    f_titin = simulate(titin_model, titin_vector(), iso, SHORT)
    f_hill = simulate(hill_model, HILL.to_vector(), iso, SHORT)
    active = (iso.time_s > 0.3) & (iso.time_s < 1.5)  # the fibre shortens against the tendon: unloaded
    # (up to the smoothing of the velocity split, which lets S creep by ~VELOCITY_WIDTH/2 per second)
    np.testing.assert_allclose(f_titin[active], f_hill[active], rtol=1e-4)
    # while it deactivates the fibre lengthens back with a decaying activation: a trace of force
    np.testing.assert_allclose(f_titin, f_hill, atol=0.02 * HILL.max_isometric_force)
    # a 6 mm active stretch, then hold and deactivate at the long length
    stretch = ramp_trial(6.0, 6.0, duration=5.0, on=0.2, off=3.0, start=0.8)
    long_iso = Trial("long", Path("long.csv"), stretch.time_s, np.full(stretch.time_s.size, 6e-3),
                     np.zeros(stretch.time_s.size), 0.2, 3.0)
    t = stretch.time_s
    with_titin = simulate(titin_model, titin_vector(), stretch, SHORT)
    without = simulate(hill_model, HILL.to_vector(), stretch, SHORT)
    reference = simulate(hill_model, HILL.to_vector(), long_iso, SHORT)
    held = (t > 2.5) & (t < 2.95)  # active, after the stretch
    assert np.all(with_titin[held] > without[held] + 0.5)  # residual force enhancement, N
    np.testing.assert_allclose(without[held], reference[held], rtol=1e-3)  # Hill alone: no history
    passive = (t > 3.5) & (t < 4.0)  # after deactivation
    assert np.all(with_titin[passive] > reference[passive] + 0.2)
    # the element lets go with its release time: the extra passive force decays
    extra = with_titin - reference
    assert extra[np.searchsorted(t, 4.9)] < extra[np.searchsorted(t, 3.5)]


def overshoot(force, t, start, end):
    """Peak force during a stretch minus the force at its end, as a fraction of the force at its start."""
    during = (t >= start) & (t <= end)
    f_end = np.interp(end, t, force)
    return (np.max(force[during]) - f_end) / np.interp(start, t, force)


def test_dm_overshoots_a_fast_stretch_more_than_the_hill_model():
    # The seed paper's finding, as a number: in a fast stretch the DM force rises to a transient
    # peak (the bridges are stretched faster than they detach) and falls back while the stretch
    # continues at the same velocity; the Hill force is a function of the current velocity and
    # length (it falls a little only as the fibre passes onto the descending limb).
    # 6 mm at 30 mm/s (200 ms), then a slow one, 3 mm at 3 mm/s.  Measured: DM 0.69, Hill 0.021.
    dm = DMParameters(max_isometric_force=22.0, tendon_slack_length=0.06, pee_slack_length=1.1)
    fast = ramp_trial(6.0, 30.0, duration=1.6, on=0.2, off=1.5, start=1.0, sample=0.001)
    t = fast.time_s
    f_hill = simulate_hill(fast, HILL, SHORT, step=0.001)
    f_dm = simulate_dm(fast, dm, SHORT, step=0.001)
    o_hill, o_dm = overshoot(f_hill, t, 1.0, 1.2), overshoot(f_dm, t, 1.0, 1.2)
    assert o_hill < 0.05
    assert o_dm > 0.3 and o_dm > 10 * o_hill
    slow = ramp_trial(3.0, 3.0, duration=2.4, on=0.2, off=2.3, start=1.0, sample=0.005)
    assert overshoot(simulate_dm(slow, dm, SHORT), slow.time_s, 1.0, 2.0) < 0.01


def test_real_trials_load_with_stimulation_times():
    for name in ("trial43_isometric_short_3mmps.csv", "trial45_active_stretch_3mmps.csv",
                 "trial53_active_stretch_9mmps.csv"):
        trial = load_trial(DATA / name)
        assert 0.8 < trial.stim_on_s < 1.2
        assert 8.0 < trial.stim_off_s < 10.5
    with pytest.raises(InputError, match="no stimulation found"):
        load_trial(DATA / "trial49_passive_stretch_3mmps.csv")
    # trial 50's file holds further recordings after the first: only the first is kept
    assert load_trial(DATA / "trial50_active_stretch_3mmps.csv").time_s[-1] < 15.5


def test_length_filter_removes_sensor_noise_and_keeps_the_ramp():
    from myocal.stretch import filtered_length

    rng = np.random.default_rng(1)
    trial = ramp_trial(9.0, 3.0, duration=8.0, start=2.0, exact=False)
    clean = trial.length_change_m.copy()
    trial.length_change_m = clean + rng.normal(0, 0.04e-3, clean.size)  # the recordings' noise level
    smooth = filtered_length(trial)
    t = trial.time_s
    velocity = np.gradient(smooth, t)
    mid = (t > 2.5) & (t < 4.5)
    assert np.median(velocity[mid]) == pytest.approx(3e-3, rel=0.02)  # the stretch velocity survives
    assert np.std(np.gradient(trial.length_change_m, t)[t < 1.8]) > 2e-3  # raw: velocity noise ~ mm/s
    assert np.std(velocity[t < 1.8]) < 0.8e-3  # filtered
    assert np.max(np.abs(smooth - clean)[(t > 0.5) & (t < 7.5)]) < 0.1e-3
    trial.length_cutoff_hz = None
    np.testing.assert_array_equal(filtered_length(trial), trial.length_change_m)


def test_stimulation_detection_on_a_simulated_trial_is_within_a_few_samples(tmp_path):
    truth = StretchModel("hill", HILL.as_dict(), SHORT)
    trial = load_trial(write_trial_csv(tmp_path / "sim.csv", synthetic_trial(truth, 3.0, 3.0)))
    assert trial.stim_on_s == pytest.approx(0.2, abs=0.005)
    assert trial.stim_off_s == pytest.approx(2.2, abs=0.0101)  # one 100 Hz sample


def generated_trial(rng, model):
    """A constant-velocity stretch trial over the range a lab records: 100-2000 Hz, 1-50 mm/s stretches of
    2-12 mm starting during the plateau, stimulation from 0.5 to 3 s, 5-20 s long, the recordings' noise
    (force 0.1 N sd, length 0.04 mm sd; Herzog & Leonard 2002), activation and deactivation times drawn."""
    from myocal.stretch.trials import detect_stimulation

    fs = float(rng.choice([100, 250, 500, 1000, 2000]))
    on = rng.uniform(0.5, 3.0)
    speed, amplitude = float(np.exp(rng.uniform(0.0, np.log(50.0)))), rng.uniform(2.0, 12.0)
    start = on + rng.uniform(0.4, 1.5)
    off = start + amplitude / speed + rng.uniform(0.5, 2.0)
    t = np.arange(0.0, max(rng.uniform(5.0, 20.0), off + 1.5), 1 / fs)
    dl = np.clip((t - start) * speed, 0, amplitude) * 1e-3
    trial = Trial("generated", Path("generated.csv"), t, dl, np.zeros(t.size), on, off)
    tact = rng.uniform(0.01, 0.05)
    params = {**HILL.as_dict(), "activation_time": tact, "deactivation_time": rng.uniform(tact, 0.12)}
    truth = (StretchModel("hill", {**params, "titin_stiffness": 0.8, "titin_release_time": 1.5}, SHORT, "titin")
             if model == "hill+titin" else StretchModel("hill", params, SHORT))
    force = truth.simulate(trial) + rng.normal(0, 0.1, t.size)
    return detect_stimulation(t, force, "generated", dl + rng.normal(0, 0.04e-3, t.size)), (on, off)


@pytest.mark.slow
def test_stimulation_detection_generalises_over_the_range_a_lab_records():
    rng = np.random.default_rng(20261214)
    for k in range(60):
        (on, off), (true_on, true_off) = generated_trial(rng, "hill+titin" if k % 3 == 0 else "hill")
        assert on == pytest.approx(true_on, abs=0.010), k
        assert off == pytest.approx(true_off, abs=0.010), k


def transient_trial(rng, release=False):
    """A fast stretch (15-50 mm/s, 4-12 mm) early in a long stimulation (2.5-5 s after the stretch), with
    the force the stretch adds decaying after it (30-100 % of the plateau, time constant 10-40 ms: steeper
    than the deactivation, as in Herzog & Leonard's 27 mm/s trials); ``release``: the muscle is shortened
    back at the end of stimulation."""
    fs = float(rng.choice([100, 250, 500, 1000]))
    on = rng.uniform(0.5, 2.0)
    speed, amplitude = float(np.exp(rng.uniform(np.log(15.0), np.log(50.0)))), rng.uniform(4.0, 12.0)
    start = on + rng.uniform(0.3, 0.8)
    end = start + amplitude / speed
    off = end + rng.uniform(2.5, 5.0)
    t = np.arange(0.0, off + rng.uniform(1.5, 3.0), 1 / fs)
    dl = np.clip((t - start) * speed, 0, amplitude) * 1e-3
    if release:
        dl = np.where(t > off - 0.02, np.clip(amplitude - (t - off + 0.02) * speed, 0, amplitude) * 1e-3, dl)
    trial = Trial("transient", Path("transient.csv"), t, dl, np.zeros(t.size), on, off)
    tact = rng.uniform(0.01, 0.05)
    params = {**HILL.as_dict(), "activation_time": tact, "deactivation_time": rng.uniform(tact, 0.12)}
    force = StretchModel("hill", params, SHORT).simulate(trial)
    plateau = float(np.median(force[(t > on + 0.2) & (t < start)]))
    added, tau = rng.uniform(0.3, 1.0) * plateau, rng.uniform(0.01, 0.04)
    force = force + np.where(t < start, 0.0, np.where(t < end, added * (t - start) / (end - start),
                                                      added * np.exp(-(t - end) / tau)))
    return t, force + rng.normal(0, 0.1, t.size), dl + rng.normal(0, 0.04e-3, t.size), on, off


def test_the_force_drop_after_a_fast_stretch_is_not_taken_for_the_end_of_stimulation():
    """Issue 29: on 27 mm/s trials the detector took the decay after the stretch for the end of stimulation
    (2.70 s where it lasts to 7.5 s).  Today's detector finds the end within 10 ms on drawn trials of that
    kind (the earlier one, the steepest fall's, missed 10 of 12 of these by seconds)."""
    from myocal.stretch.trials import detect_stimulation

    rng = np.random.default_rng(29)
    for k in range(8):
        t, force, dl, on, off = transient_trial(rng)
        warnings = []
        found_on, found_off = detect_stimulation(t, force, "transient", dl, warnings)
        assert found_on == pytest.approx(on, abs=0.010), k
        assert found_off == pytest.approx(off, abs=0.010), k
        assert warnings == [], k


def test_an_end_of_stimulation_with_a_release_is_flagged_as_ambiguous():
    from myocal.stretch.trials import detect_stimulation

    t, force, dl, on, off = transient_trial(np.random.default_rng(5), release=True)
    warnings = []
    detect_stimulation(t, force, "transient", dl, warnings)
    assert [w["code"] for w in warnings] == ["stimulation_ambiguous"]
    assert "--stimulation" in warnings[0]["message"]


@pytest.mark.parametrize("text,fragment", [
    ("time_s,force_N\n0,1\n", "missing column(s) length_change_mm"),
    ("time_s,length_change_mm,force_N\n" + "".join(f"{t},0,1\n" for t in (0, 0.02, 0.01)) * 4, "time_s must increase"),
    ("time_s,length_change_mm,force_N\n0,0,nan\n", "expected a finite number"),
    ("time_s,length_change_mm,force_N\n" + "".join(f"{k / 100},0,1.0\n" for k in range(50)), "no stimulation found"),
])
def test_bad_trial_files(tmp_path, text, fragment):
    path = tmp_path / "trial.csv"
    path.write_text(text)
    with pytest.raises(InputError, match="trial.csv") as info:
        load_trial(path)
    assert fragment in str(info.value)


def synthetic_trial(model: StretchModel, stretch_mm=3.0, speed_mm_s=10.0, name="synthetic"):
    # filtered like a loaded trial, so that a CSV written from it simulates the same
    trial = ramp_trial(stretch_mm, speed_mm_s, duration=3.0, on=0.2, off=2.2, start=0.7, name=name, exact=False)
    trial.force_N = model.simulate(trial)
    return trial


@pytest.mark.slow
def test_hill_calibration_on_generated_trials_recovers_known_parameters():
    truth_params = HillParameters(24.0, 0.036, 0.7, 0.07, pee_slack_length=1.05, pee_stiffness=3.0,
                                  max_contraction_velocity=6.0, eccentric_force_max=1.6, activation_time=0.04,
                                  deactivation_time=0.08)
    truth = StretchModel("hill", truth_params.as_dict(), 0.07 * 1.03 + 0.036)
    trials = [synthetic_trial(truth), synthetic_trial(truth, 6.0, 30.0, "fast")]
    start_params = replace(truth_params, max_isometric_force=21.0, tendon_slack_length=0.075, fiber_width=0.6,
                           max_contraction_velocity=9.0, activation_time=0.03)
    start = StretchModel("hill", start_params.as_dict(), truth.short_length_m * 1.02)
    model, info = fit("hill", trials, start=start, free_names=["max_isometric_force", "fiber_width",
                                                               "max_contraction_velocity", "activation_time",
                                                               "deactivation_time"])
    assert info["status"] == "Solve_Succeeded"
    assert info["simulation_minus_fit_max_N"] < 1e-6  # the simulator reproduces what was fitted
    assert info["cost"] < 1e-10  # noise-free data from the same discrete model
    # the Hill family's own Ipopt option, recorded with the result
    assert info["ipopt_options"]["watchdog_shortened_iter_trigger"] == 3
    assert info["ipopt_options"]["max_iter"] == 500 and info["ipopt_options"]["tol"] == 1e-8
    for name in ("max_isometric_force", "fiber_width", "tendon_slack_length", "max_contraction_velocity",
                 "activation_time", "deactivation_time"):
        assert model.parameters[name] == pytest.approx(truth.parameters[name], rel=1e-3), name
    assert model.short_length_m == pytest.approx(truth.short_length_m, rel=1e-4)


@pytest.mark.slow
def test_titin_calibration_on_generated_trials_recovers_the_element():
    params = {**HILL.as_dict(), "titin_stiffness": 0.8, "titin_release_time": 1.5}
    truth = StretchModel("hill", params, SHORT, element="titin")
    trials = [synthetic_trial(truth, 6.0, 6.0), synthetic_trial(truth, 0.0, 1.0, "iso")]
    start = StretchModel("hill", {**params, "titin_stiffness": 0.3, "titin_release_time": 3.0,
                                  "max_isometric_force": 20.0}, SHORT, element="titin")
    model, info = fit("hill", trials, element="titin", start=start,
                      free_names=["max_isometric_force", "titin_stiffness", "titin_release_time"])
    assert info["status"] == "Solve_Succeeded"
    for name in ("max_isometric_force", "titin_stiffness", "titin_release_time"):
        assert model.parameters[name] == pytest.approx(params[name], rel=1e-3), name


def test_errors_per_phase_and_stretch_peak():
    trial = ramp_trial(3.0, 3.0, duration=4.0, on=0.2, off=3.0, start=1.0)
    trial.force_N = np.where(trial.stimulation(trial.time_s) > 0, 20.0, 1.0) + 1e3 * trial.length_change_m
    model = trial.force_N + np.where(trial.time_s > 3.1, 0.5, 0.0)  # wrong only after deactivation
    e = trial_errors(trial, model)
    assert e["phases"]["before_stretch"] == pytest.approx(0.0, abs=1e-12)
    assert e["phases"]["during_stretch"] == pytest.approx(0.0, abs=1e-12)
    assert e["phases"]["after_deactivation"] == pytest.approx(0.5)
    assert e["stretch_peak"]["measured_N"] == pytest.approx(23.0)


def test_stretch_cli_predict_writes_time_and_force(tmp_path):
    from myocal.cli import main

    params = tmp_path / "params.json"
    params.write_text(json.dumps({"model": "hill", "short_length_m": 0.0975, "parameters": HILL.as_dict()}))
    out = tmp_path / "pred.csv"
    trial_file = str(DATA / "trial43_isometric_short_3mmps.csv")
    assert main(["stretch", "predict", "--params", str(params), "--trial", trial_file, "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "time_s,force_N"
    assert len(lines) == 1 + 1500
    assert float(lines[1].split(",")[0]) == 0.0
    expected = simulate_hill(load_trial(trial_file), HILL, 0.0975)
    np.testing.assert_allclose([float(line.split(",")[1]) for line in lines[1:]], expected, rtol=1e-5, atol=1e-5)
    for bad in ("{}", json.dumps({"model": "hill", "short_length_m": 0.1, "parameters": {"fiber_width": 1}}),
                json.dumps({"model": "hill", "element": "titin", "short_length_m": 0.1, "parameters": HILL.as_dict()})):
        params.write_text(bad)
        assert main(["stretch", "predict", "--params", str(params), "--trial", trial_file, "--out",
                     str(tmp_path / "other.csv")]) == 2
    assert not (tmp_path / "other.csv").exists()


def write_trial_csv(path, trial):
    lines = ["time_s,length_change_mm,force_N"] + [f"{t:.4f},{d * 1e3:.6f},{f:.6f}" for t, d, f in
                                                   zip(trial.time_s, trial.length_change_m, trial.force_N)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.slow
def test_stretch_study_and_fit_cli_on_generated_trials(tmp_path, in_browser):
    from myocal.cli import main

    params = {**HILL.as_dict(), "titin_stiffness": 0.8, "titin_release_time": 1.5}
    truth = StretchModel("hill", params, SHORT, element="titin")
    files = [write_trial_csv(tmp_path / "slow.csv", synthetic_trial(truth, 3.0, 3.0)),
             write_trial_csv(tmp_path / "iso.csv", synthetic_trial(truth, 0.0, 1.0, "iso"))]
    fast = write_trial_csv(tmp_path / "fast.csv", synthetic_trial(truth, 3.0, 9.0, "fast"))
    # detected from the noise-free force, the onset would be ~50 ms late (threshold): give the times
    trials = [load_trial(f, 0.2, 2.2) for f in files]
    doc = write_study(trials, [load_trial(fast, 0.2, 2.2)], tmp_path / "study",
                    models=(("hill", None), ("hill", "titin")))
    assert doc["models"]["hill"]["converged"] and doc["models"]["hill+titin"]["converged"], {k: (m["fit"]["status"], m["fit"]["iterations"], m.get("starts", {}).get("list")) for k, m in doc["models"].items()}
    saved_study = json.loads((tmp_path / "study" / "study.json").read_text())
    assert saved_study["myocal_version"] and saved_study["command"]  # provenance, as in every result file
    element = doc["history_effect"]
    # the data contain the element: adding it must help on both sets, and nearly remove the error
    assert element["calibration"]["with_N"] < 0.5 * element["calibration"]["without_N"]
    assert element["prediction"]["with_N"] < 0.5 * element["prediction"]["without_N"]
    assert element["calibration"]["with_N"] < 0.05
    for name in ("study.json", "report.md", "calibration_stretches.png", "prediction_trials.png",
                 "hill/params.json", "hill_titin/params.json"):
        assert (tmp_path / "study" / name).is_file(), name
    seen = in_browser(tmp_path / "study" / "report.html", "stretch_study_report.png")
    assert {i["file"] for i in seen["images"]} >= {"calibration_stretches.png", "prediction_trials.png"}
    marker = json.loads((tmp_path / "study" / ".myocal").read_text())
    # the models are calibrated in parallel: their folders are committed in the order they finish
    assert marker["kind"] == "stretch-study" and sorted(marker["complete"]) == ["hill", "hill_titin", "study.json"]
    saved = json.loads((tmp_path / "study" / "hill_titin" / "params.json").read_text())
    assert saved["element"] == "titin" and saved["fit"]["success"]
    # a second study reuses the converged fits (same model, same calibration files) and reports the same
    again = write_study(trials, [load_trial(fast, 0.2, 2.2)], tmp_path / "study", reuse=True,
                      models=(("hill", None), ("hill", "titin")))
    assert all("reused_from" in m["fit"] for m in again["models"].values())
    assert again["history_effect"] == doc["history_effect"]
    # ... but not for other calibration trials
    other = write_study(trials[:1], [], tmp_path / "study", reuse=True, models=(("hill", None),), max_iter=1)
    assert "reused_from" not in other["models"]["hill"]["fit"]
    # the contract CLI: stretch fit --element, then predict with the written params.json
    out = tmp_path / "cli"
    assert main(["stretch", "fit", "--model", "hill", "--element", "titin", "--quiet", "--stimulation", "0.2", "2.2",
                 "--trials", *map(str, files), "--out", str(out)]) == 0
    assert (out / "params.json").is_file() and (out / "report.md").is_file() and (out / "trials.png").is_file()
    in_browser(out / "report.html", "stretch_fit_report.png")
    assert main(["stretch", "predict", "--params", str(out / "params.json"), "--trial", str(fast),
                 "--stimulation", "0.2", "2.2", "--out", str(tmp_path / "fast_pred.csv")]) == 0
    predicted = np.loadtxt(tmp_path / "fast_pred.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(predicted[:, 1], load_trial(fast, 0.2, 2.2).force_N, atol=0.01)
    # --start from the study's Hill calibration: the same optimum as the default start, from the base's
    hill_params = tmp_path / "study" / "hill" / "params.json"
    warm = tmp_path / "cli_warm"
    assert main(["stretch", "fit", "--model", "hill", "--element", "titin", "--quiet", "--stimulation", "0.2", "2.2",
                 "--trials", *map(str, files), "--start", str(hill_params), "--out", str(warm)]) == 0
    cold_fit = json.loads((out / "params.json").read_text())
    warm_fit = json.loads((warm / "params.json").read_text())
    assert warm_fit["fit"]["start_from"] == str(hill_params) and "start_from" not in cold_fit["fit"]
    # noise-free trials of a model with the element: from either start the fit is exact
    assert warm_fit["fit"]["cost"] < 1e-8 and cold_fit["fit"]["cost"] < 1e-8 and warm_fit["element"] == "titin"
    # a calibration of another model cannot start this one, and nothing is written
    assert main(["stretch", "fit", "--model", "dm", "--quiet", "--trials", *map(str, files), "--start", str(hill_params),
                 "--out", str(tmp_path / "cli_wrong")]) == 2
    assert not (tmp_path / "cli_wrong").exists()


@pytest.mark.slow
def test_dm_calibration_on_generated_trials_recovers_rate_constants():
    truth_params = DMParameters(max_isometric_force=24.0, f1=40.0, g1=10.0, g2=150.0, g3=40.0,
                                tendon_slack_length=0.06, pee_slack_length=1.1)
    truth = StretchModel("dm", truth_params.as_dict(), 0.06 * 1.02 + 0.038)
    trials = [synthetic_trial(truth, 3.0, 9.0), synthetic_trial(truth, 0.0, 1.0, "iso")]
    start = StretchModel("dm", {**truth_params.as_dict(), "max_isometric_force": 20.0, "f1": 30.0, "g1": 8.0,
                                "g3": 30.0}, truth.short_length_m)
    model, info = fit("dm", trials, start=start, free_names=["max_isometric_force", "f1", "g1", "g3"])
    assert info["status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert info["simulation_minus_fit_max_N"] < 1e-6
    assert "watchdog_shortened_iter_trigger" not in info["ipopt_options"]  # DM keeps Ipopt's default
    for name in ("max_isometric_force", "f1", "g1", "g3", "tendon_slack_length"):
        assert model.parameters[name] == pytest.approx(truth.parameters[name], rel=1e-3), name


def _fake_study(monkeypatch, titin_cost):
    """run_study with a stand-in calibration: each model's fit is recorded, Hill + titin's as the
    given cost from the Hill optimum (None: it raises) and 0.5 from the default start."""
    from myocal.stretch import study

    def fake_fit(kind, trials, element=None, start=None, max_iter=1000, verbose=False, max_wall_time_s=None):
        if element == "titin" and start is not None:
            # started from the Hill optimum, the titin parameters at their table starts
            assert start.parameters["max_isometric_force"] == 30.0 and start.parameters["titin_stiffness"] == 0.5
            if titin_cost is None:
                raise RuntimeError("the titin calibration failed")
            cost = titin_cost
        else:
            cost = {None: 1.0, "titin": 0.5}[element] if kind == "hill" else 0.9
        model = StretchModel(kind, {"max_isometric_force": 30.0}, SHORT, element)
        return model, {"success": True, "cost": cost, "status": "Solve_Succeeded", "iterations": 1, "wall_time_s": 0.0}

    monkeypatch.setattr(study, "fit", fake_fit)
    monkeypatch.setattr(study, "_scores", lambda model, cal, pred: ({"calibration_pooled": None, "prediction_pooled": None}, {}))
    trials = [Trial(name="t", path=Path("t.csv"), time_s=np.zeros(2), length_change_m=np.zeros(2),
                    force_N=np.ones(2), stim_on_s=0.0, stim_off_s=1.0)]
    announced = []
    run = lambda workers: study.run_study(trials, [], models=(("hill", "titin"), ("hill", None), ("dm", None)),  # noqa: E731
                                          on_fitted=lambda kind, element, model, info: announced.append((kind, element)),
                                          workers=workers)
    return run, announced


@pytest.mark.parametrize("workers", [1, 2])
def test_a_study_keeps_each_converged_model_even_when_a_later_one_fails(monkeypatch, workers):
    run, announced = _fake_study(monkeypatch, titin_cost=None)
    with pytest.raises(RuntimeError, match="titin calibration failed"):
        run(workers)
    # Hill's folder is written before Hill + titin (its family's next model) fails, and the other
    # family (DM) still runs to its end, whatever the number of workers
    assert sorted(announced) == [("dm", None), ("hill", None)]


@pytest.mark.parametrize("titin_cost, starts, kept", [(0.8, ["without the element's optimum"], 0.8),
                                                      (1.2, ["without the element's optimum", "default"], 0.5)])
def test_a_study_starts_an_effect_from_its_base_and_tries_the_default_if_that_ends_worse(
        monkeypatch, titin_cost, starts, kept):
    run, announced = _fake_study(monkeypatch, titin_cost)
    doc, _ = run(2)
    titin_fit = doc["models"]["hill+titin"]["fit"]
    assert [s["start"] for s in titin_fit["starts"]] == starts and titin_fit["cost"] == kept
    assert list(doc["models"]) == ["hill+titin", "hill", "dm"]  # the study's order, whatever finished first
    assert sorted(announced, key=str) == [("dm", None), ("hill", "titin"), ("hill", None)]


def test_the_error_table_keeps_one_cell_per_column_whatever_a_trial_file_is_called():
    """A trial is named after its file; a ``|`` or a line break in that name must not split or end the
    markdown table's row (noticed in an earlier review: the row got one column too many)."""
    import re

    from myocal.reports.stretch import error_table

    errors = {"rms_N": 1.0, "rms_percent_of_peak": 2.0, "phases": {}, "stretch_peak": None}
    lines = error_table({"hill|titin": {"trial|43\nx": errors, "plain": errors}})
    columns = [len(re.split(r"(?<!\\)\|", line)) for line in lines]
    assert len(lines) == 4 and len(set(columns)) == 1, lines
    assert "trial\\|43 x" in lines[2] and "hill\\|titin" in lines[2]


def test_seeded_starts_are_reproducible_inside_the_bounds_and_start_0_is_the_table():
    from myocal.muscle.model import model_for
    from myocal.stretch.calibration import START_SPREAD, free_table, seeded_start

    table = free_table(model_for("dm"))
    default = seeded_start("dm", None, 0)
    assert all(default.parameters[n] == v[0] for n, v in table.items())
    drawn = [seeded_start("dm", None, seed) for seed in (1, 2, 3)]
    assert seeded_start("dm", None, 2).parameters == drawn[1].parameters  # the same start on every run
    assert len({tuple(m.parameters.values()) for m in drawn}) == 3
    for m in drawn:
        for name, (start, lower, upper) in table.items():
            value = m.parameters[name]
            assert lower <= value <= upper and start / START_SPREAD <= value <= start * START_SPREAD, name
        assert m.short_length_m == pytest.approx(m.parameters["tendon_slack_length"] * 1.02
                                                 + m.parameters["optimal_fiber_length"] * 0.95)


def test_a_study_takes_the_best_converged_seeded_start_and_reports_the_spread_of_all(monkeypatch):
    """Seeded starts of a model: the lowest converged cost wins (a lower one that did not converge does not),
    every start is in ``models.<label>.starts`` with its errors, and the spread is over the converged ones."""
    from myocal.stretch import study

    costs = {0: (0.30, True), 1: (0.20, True), 2: (0.10, False), 3: (0.20 * (1 + 1e-6), True)}
    seen = []

    def fake_fit(kind, trials, element=None, start=None, max_iter=1000, verbose=False, max_wall_time_s=None):
        seed = 0 if start is None else next(k for k in (1, 2, 3, 4, 5) if start.parameters == study.seeded_start(
            kind, None, k).parameters)
        seen.append((seed, max_iter, max_wall_time_s))
        cost, ok = costs[seed]
        model = StretchModel(kind, {"max_isometric_force": 10.0 + seed}, SHORT, element)
        return model, {"success": ok, "cost": cost, "iterations": 10 * seed, "wall_time_s": 1.0,
                       "status": "Solve_Succeeded" if ok else "Maximum_Iterations_Exceeded"}

    def fake_scores(model, cal, pred):
        f = model.parameters["max_isometric_force"]
        pooled = lambda rms: {"rms_N": rms, "rms_percent_of_peak": 10 * rms}  # noqa: E731
        errors = {"rms_N": f / 10, "rms_percent_of_peak": f, "phases": {}, "stretch_peak": {"model_N": f, "measured_N": 1.0}}
        return ({"calibration_pooled": pooled(f / 10), "prediction_pooled": pooled(f / 5),
                 "calibration": {"t": errors}, "prediction": {}}, {"t": f})

    monkeypatch.setattr(study, "fit", fake_fit)
    monkeypatch.setattr(study, "_scores", fake_scores)
    # in this process, so that ``seen`` records every start (the hard limit has a test of its own)
    monkeypatch.setattr(study, "call_with_deadline", lambda limit, function: function())
    trials = [Trial(name="t", path=Path("t.csv"), time_s=np.zeros(2), length_change_m=np.zeros(2),
                    force_N=np.ones(2), stim_on_s=0.0, stim_off_s=1.0)]
    announced = []
    run = lambda workers: study.run_study(  # noqa: E731
        trials, [], models=(("dm", None),), starts={"dm": 4}, max_iter=77, max_wall_time_s=9.0, workers=workers,
        on_fitted=lambda kind, element, model, info: announced.append(model))
    doc, forces = run(1)
    assert sorted(seen) == [(k, 77, 9.0) for k in range(4)]  # every start, each with the stated limits
    parallel = run(2)[0]
    assert {**parallel, "wall_time_s": 0} == {**doc, "wall_time_s": 0}  # the same record from 2 workers
    announced.pop()
    entry = doc["models"]["dm"]
    assert entry["fit"]["start"] == "seed 1" and entry["fit"]["cost"] == 0.20  # not seed 2: not converged
    assert entry["parameters"]["max_isometric_force"] == 11.0 and forces["dm"] == {"t": 11.0}
    assert [m.parameters["max_isometric_force"] for m in announced] == [11.0]  # decided once, when all are in
    st = entry["starts"]
    assert (st["n"], st["converged"], st["best_seed"], st["at_best"]) == (4, 3, 1, 2)
    assert [r["seed"] for r in st["list"]] == [0, 1, 2, 3] and "calibration_rms_N" not in st["list"][2]
    assert st["spread"]["cost"] == [0.20, 0.30] and st["spread"]["calibration_rms_N"] == [1.0, 1.3]
    assert st["spread"]["stretch_peak_model_N"] == {"t": [10.0, 13.0]}
    assert doc["limits"] == {"max_iter_per_start": 77, "max_wall_time_s_per_start": 9.0,
                             "hard_limit_s_per_start": 9.0 * study.HARD_LIMIT_FACTOR, "starts": {"dm": 4},
                             "agreeing_starts": 2, "wave_starts": 2}
    # after the first two, the starts come in waves of two whatever the workers: seeds 2 and 3 together,
    # although seed 2 alone already agrees with seed 1; no fifth
    costs.update({2: (0.20, True), 3: (0.25, True), 4: (0.01, True)})
    seen.clear()
    waves = lambda workers: study.run_study(trials, [], models=(("dm", None),), starts={"dm": 5}, max_iter=77,  # noqa: E731
                                            max_wall_time_s=9.0, workers=workers)[0]["models"]["dm"]
    serial = waves(1)
    assert sorted(k for k, _, _ in seen) == [0, 1, 2, 3] and serial["starts"]["best_seed"] == 1
    assert {**waves(2), "fit": None} == {**serial, "fit": None}  # the same starts and record from 2 workers
    costs.update({2: (0.10, False), 3: (0.20 * (1 + 1e-6), True)})
    # two starts that agree end a model's starts: seeds 0 and 1 at one cost, no third
    costs.update({0: (0.20 * (1 + 1e-6), True), 1: (0.20, True)})
    seen.clear()
    agreed = run(1)[0]["models"]["dm"]
    assert sorted(seen) == [(0, 77, 9.0), (1, 77, 9.0)] and (agreed["starts"]["n"], agreed["starts"]["at_best"]) == (2, 2)
    # of two starts at one optimum the lower seed is the model, whichever cost is lower in its last digits
    assert agreed["fit"]["start"] == "default" and agreed["starts"]["best_seed"] == 0
    text = __import__("myocal.reports.stretch", fromlist=["study_markdown"]).study_markdown(
        {**doc, "calibration_trials": {"t": "t.csv"}, "prediction_trials": {}})
    assert "| dm | 1 (best) | Solve_Succeeded |" in text and "3 of 4 starts converged, 2 at the best cost" in text


def test_a_fit_reports_the_seeded_start_it_came_from_and_an_older_formulation_is_not_reused(tmp_path):
    from myocal.reports.stretch import _start_text, reusable
    from myocal.stretch.calibration import FORMULATION

    assert _start_text({"start": "seed 3"}).startswith("seed 3 of the study's seeded starts")
    assert _start_text({"start": "default"}).startswith("the default")
    trials = [Trial(name="t", path=Path("t.csv"), time_s=np.zeros(2), length_change_m=np.zeros(2),
                    force_N=np.ones(2), stim_on_s=0.0, stim_off_s=1.0)]
    from myocal import __version__
    doc = {"myocal_version": __version__, "model": "hill", "element": None, "short_length_m": SHORT,
           "parameters": HILL.as_dict(), "step_s": 0.005, "trials": {"t": "t.csv"},
           "fit": {"success": True, "formulation": FORMULATION}}
    (tmp_path / "params.json").write_text(json.dumps(doc))
    assert reusable(tmp_path, "hill", None, trials) is not None
    (tmp_path / "params.json").write_text(json.dumps({**doc, "fit": {"success": True}}))  # before formulation 2
    assert reusable(tmp_path, "hill", None, trials) is None

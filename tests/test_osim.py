"""OpenSim round trip (issue 14): the exported model's paths, curves and moments against myocal's.

OpenSim runs in a subprocess (:mod:`myocal.osim.worker`); these tests need the ``opensim``
package (the ``opensim`` extra, which ``make test`` installs) and are skipped with that reason
where it is missing.  Facts checked: the path polynomials reproduce myocal's muscle-tendon
lengths and moment arms to rounding; Thelen2003Muscle's active curve is myocal's Gaussian
exactly (KshapeActive = W^2), and the worker's Thelen curve formulas agree with the class's
own multipliers at equilibrium; the moments of the six tasks agree where every loaded fibre is
within the curves' domain (published parameters: measured 0.3-4 % of each task's peak, below
the first-order estimate from the mapping residuals); OpenSim 4.6 refuses DGF width scales
below 1, so narrower fitted curves end at that bound and export.json says so; an exported model
imported back gives the leg back; the real LaiUhlrich2022 model's varying moment arms are
reported as what the leg's constant arms lose.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from myocal import osim
from myocal.cli import main
from myocal.errors import BuildError

pytestmark = pytest.mark.skipif(not osim.available(), reason="the opensim package (OpenSim 4.6) is not installed: "
                                                             "pip install 'myocal[opensim]'")


@pytest.fixture(scope="module")
def thelen_export(tmp_path_factory):
    out = tmp_path_factory.mktemp("osim") / "thelen"
    assert main(["osim", "export", "--params", "published", "--muscle-model", "thelen", "--out", str(out)]) == 0
    return out


def test_paths_reproduce_myocal_lengths_and_moment_arms(thelen_export):
    from myocal.body.parameter_sets import parameter_set

    _, leg = parameter_set("published")
    doc = json.loads((thelen_export / "export.json").read_text())
    assert max(p["length_fit_max_abs_m"] for p in doc["paths"]) < 1e-9
    q = np.radians([[-20.0, 10.0, -25.0], [60.0, 90.0, 15.0], [100.0, 40.0, 0.0]])
    sample = osim.run("sample", {"model": str(thelen_export / "leg8.osim"), "muscles": list(leg.muscle_names),
                                 "coordinates": doc["coordinates"]["names"], "values": q.tolist()})
    lengths = leg.muscle_tendon_lengths(q)
    for i, m in enumerate(leg.muscles):
        got = sample["samples"][m.name]
        assert np.allclose(got["length_m"], lengths[:, i], atol=1e-12)
        assert np.allclose(got["moment_arm_m"], np.tile(m.path.moment_arms, (3, 1)), atol=1e-9)


def test_thelen_active_curve_is_the_gaussian_and_the_worker_formulas_are_the_class(thelen_export):
    doc = json.loads((thelen_export / "export.json").read_text())
    for m in doc["muscles"]:
        assert m["curve_parameters"]["KshapeActive"] == pytest.approx(m["myocal"]["fiber_width"] ** 2, rel=1e-12)
    # the class's own multipliers at equilibrated states against the worker's formulas
    script = r'''
import json, math, sys
import opensim as osim
sys.path.insert(0, sys.argv[1])
import worker
model = osim.Model(sys.argv[2]); state = model.initSystem()
m = osim.Thelen2003Muscle.safeDownCast(model.getMuscles().get("soleus"))
c = model.getCoordinateSet().get("ankle_dorsiflexion")
out = []
for q in (-0.4, 0.0, 0.3, 0.6):
    c.setValue(state, q); m.setActivation(state, 1.0); model.equilibrateMuscles(state); model.realizeDynamics(state)
    l, e = m.getNormalizedFiberLength(state), m.getTendonStrain(state)
    out.append([m.getActiveForceLengthMultiplier(state), math.exp(-(l - 1) ** 2 / m.get_KshapeActive()),
                m.getPassiveForceMultiplier(state),
                (math.exp(m.get_KshapePassive() * (l - 1) / m.get_FmaxMuscleStrain()) - 1) / (math.exp(m.get_KshapePassive()) - 1),
                m.getTendonForce(state) / m.getMaxIsometricForce(), worker._thelen_tendon(e, m.get_FmaxTendonStrain())])
print(json.dumps(out))
'''
    done = subprocess.run([sys.executable, "-c", script, str(osim.WORKER.parent), str(thelen_export / "leg8.osim")],
                          capture_output=True, text=True, timeout=300, check=True, cwd=thelen_export.parent)
    rows = np.array(json.loads(done.stdout.strip().splitlines()[-1]))
    assert np.allclose(rows[:, 0], rows[:, 1], rtol=1e-6, atol=1e-9)  # active
    passive = rows[:, 3] > 0
    assert np.allclose(rows[passive, 2], rows[passive, 3], rtol=1e-6, atol=1e-9)  # passive (above the optimum)
    assert np.allclose(rows[:, 4], rows[:, 5], rtol=1e-4, atol=1e-6)  # tendon


def test_moments_agree_within_the_curves_domain(thelen_export):
    assert main(["osim", "verify", str(thelen_export / "leg8.osim"), "--params", "published",
                 "--subjects", "subjects", "--out", str(thelen_export)]) == 0
    doc = json.loads((thelen_export / "osim_verify.json").read_text())
    assert doc["opensim_equilibrium_failures"] == 0 and doc["points"] > 50
    assert set(doc["tasks"]) == {"hip_flexion", "hip_extension", "knee_flexion", "knee_extension",
                                 "ankle_dorsiflexion", "ankle_plantarflexion"}
    for task, entry in doc["tasks"].items():
        # within the domain the difference is the mappings' (tendon curve shape, Thelen's passive curve)
        assert entry["max_diff_pct_of_peak_in_domain"] <= entry["expected_max_diff_pct_of_peak"], task
        assert entry["max_diff_pct_of_peak_in_domain"] < 5.0, task
    assert (thelen_export / "osim_verify.png").stat().st_size > 10000


@pytest.mark.parametrize("kind", ["dgf", "millard"])
def test_every_class_meets_the_bound_its_curve_mappings_set(kind, tmp_path):
    # measured (published): in-domain max differences DGF 3.1-23 %, Millard 1.0-3.5 % of each task's peak,
    # each below the first-order effect of its mapping residuals (export.json)
    out = tmp_path / kind
    assert main(["osim", "export", "--params", "published", "--muscle-model", kind, "--out", str(out)]) == 0
    assert main(["osim", "verify", str(out / "leg8.osim"), "--params", "published", "--subjects", "subjects",
                 "--out", str(out)]) == 0
    doc = json.loads((out / "osim_verify.json").read_text())
    for task, entry in doc["tasks"].items():
        assert entry["max_diff_pct_of_peak_in_domain"] <= entry["expected_max_diff_pct_of_peak"], (kind, task)


@pytest.mark.slow
def test_dgf_export_of_a_fit_for_a_subject_states_the_width_scale_bound(tmp_path):
    fit = tmp_path / "fit"
    assert main(["fit", "problems/width_slack.toml", "--out", str(fit), "--quiet"]) == 0
    out = tmp_path / "dgf"
    assert main(["osim", "export", "--params", str(fit / "fit.json"), "--subject", "anderson2007_male_18_25",
                 "--out", str(out)]) == 0
    doc = json.loads((out / "export.json").read_text())
    fitted = json.loads((fit / "fit.json").read_text())["subjects"]["anderson2007_male_18_25"]
    assert doc["height_m"] == pytest.approx(fitted["height_m"]) and doc["strength_scale"] == pytest.approx(
        fitted["strength_scale"])
    assert doc["muscles"][0]["class_properties"]["ignore_passive_fiber_force"] is True  # the fit has no PEE
    # the physiological fit's widths at 3.0 (and 0.2) leave DeGrooteFregly2016's width scale (1..5) at a bound:
    # the export says which, and the scale sits there
    at_bound = [m for m in doc["muscles"] if "active_force_width_scale" in
                m["active_force_length"]["residual_Fmax"]["at_bound"]]
    assert at_bound and all(min(abs(m["curve_parameters"]["active_force_width_scale"] - b) for b in (1.0, 5.0)) < 1e-3
                            for m in at_bound)


def test_import_of_an_exported_model_gives_the_leg_back(thelen_export, tmp_path):
    """Round trip: a model written by OpenSim itself (the Thelen export) read back into a leg TOML."""
    from myocal.body.leg import load_leg
    from myocal.body.parameter_sets import parameter_set

    _, leg = parameter_set("published")
    out = tmp_path / "back.toml"
    groups = [f"{m}={m}" for m in leg.muscle_names]
    assert main(["osim", "import", str(thelen_export / "leg8.osim"), "--muscles", *groups, "--coordinates",
                 "hip=hip_flexion", "knee=knee_flexion", "ankle=ankle_dorsiflexion", "--height-m", "1.8",
                 "--out", str(out)]) == 0
    back = load_leg(out)
    for a, b in zip(leg.muscles, back.muscles):
        assert b.path.muscle_tendon_length_neutral == pytest.approx(a.path.muscle_tendon_length_neutral, abs=1e-9)
        assert np.allclose(b.path.moment_arms, a.path.moment_arms, atol=1e-9)
        for name in ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length", "max_contraction_velocity"):
            assert getattr(b.parameters, name) == pytest.approx(getattr(a.parameters, name), rel=1e-9), (a.name, name)
        # Thelen's active curve is the Gaussian of width sqrt(KshapeActive): the width comes back
        assert b.parameters.fiber_width == pytest.approx(a.parameters.fiber_width, rel=1e-4), a.name
    report = json.loads(out.with_suffix(".import.json").read_text())
    assert all(m["path"]["length_fit_max_abs_m"] < 1e-9 for m in report["muscles"])
    # the round trip's moments: what comes back differs only by the tendon curve's mapping (Thelen's strain at
    # Fmax 0.0494 for myocal's 0.05) -- the passive curves are left out (PEE off), Thelen's is not myocal's
    from myocal.body.leg import TASKS, ModelOptions
    from myocal.isometric.moments import isometric_moments
    q = np.radians(np.array([[h, k, a] for h in (0.0, 60.0) for k in (10.0, 70.0) for a in (-15.0, 10.0)]))
    off = ModelOptions(parallel_elastic=False)
    for task in TASKS:
        before, after = isometric_moments(leg, task, q, off).moment_Nm, isometric_moments(back, task, q, off).moment_Nm
        assert np.max(np.abs(after - before)) < 0.01 * np.max(np.abs(before)), task.value


@pytest.mark.slow
def test_import_of_the_lai_uhlrich_model_reports_what_constant_moment_arms_lose(tmp_path):
    # LaiUhlrich2022 (data/opensim/README.md): the vastus lateralis arm is 4.3 cm at 30 deg and 1.9 cm at 90 deg
    out = tmp_path / "lai.toml"
    groups = ["iliopsoas=iliacus_r,psoas_r", "glutei=glmax1_r,glmax2_r,glmax3_r",
              "hamstrings=semimem_r,semiten_r,bflh_r", "rectus_femoris=recfem_r", "vasti=vasint_r,vaslat_r,vasmed_r",
              "gastrocnemius=gasmed_r,gaslat_r", "soleus=soleus_r", "tibialis_anterior=tibant_r"]
    assert main(["osim", "import", "data/opensim/LaiUhlrich2022.osim", "--muscles", *groups, "--height-m", "1.70",
                 "--out", str(out)]) == 0
    report = json.loads(out.with_suffix(".import.json").read_text())
    vasti = next(m for m in report["muscles"] if m["muscle"] == "vasti")
    low, high = vasti["path"]["sampled_moment_arm_range_m"]["knee"]  # myocal: knee extensors negative
    assert low < -0.035 and high > -0.022
    assert vasti["path"]["moment_arm_max_abs_error_m"]["knee"] > 0.008  # what the constant arm cannot follow
    assert vasti["path"]["moment_arms_m"]["hip"] == 0.0 and vasti["path"]["moment_arms_m"]["ankle"] == 0.0
    from myocal.body.leg import load_leg
    leg = load_leg(out)
    assert leg.muscles[leg.index("vasti")].parameters.max_isometric_force > 5000


def test_bad_requests_are_refused_clearly(tmp_path, capsys, monkeypatch):
    assert main(["osim", "export", "--params", "published", "--subject", "x", "--out", str(tmp_path / "a")]) == 2
    assert "needs --params FIT.json" in capsys.readouterr().err
    assert main(["osim", "verify", str(tmp_path / "missing.osim"), "--params", "published", "--subjects",
                 "subjects", "--out", str(tmp_path / "b")]) == 2
    assert "no such OpenSim model" in capsys.readouterr().err
    assert main(["osim", "import", "data/opensim/LaiUhlrich2022.osim", "--muscles", "vasti=nosuch_r",
                 "--height-m", "1.7", "--out", str(tmp_path / "c.toml")]) == 2
    assert "no muscle(s) nosuch_r" in capsys.readouterr().err
    assert main(["osim", "import", "data/opensim/LaiUhlrich2022.osim", "--muscles", "quads=vaslat_r",
                 "--height-m", "1.7", "--out", str(tmp_path / "c.toml")]) == 2
    assert "not a leg muscle" in capsys.readouterr().err
    # a verify must compare the leg that was exported: other parameters, or a model swapped under its
    # export.json, are refused
    out = tmp_path / "x"
    assert main(["osim", "export", "--params", "published", "--muscle-model", "thelen", "--out", str(out)]) == 0
    assert main(["osim", "verify", str(out / "leg8.osim"), "--params", "theoretical", "--subjects", "subjects",
                 "--out", str(out)]) == 2
    assert "is not what" in capsys.readouterr().err
    (out / "leg8.osim").write_text((out / "leg8.osim").read_text().replace("<KshapeActive>", "<KshapeActive> "))
    assert main(["osim", "verify", str(out / "leg8.osim"), "--params", "published", "--subjects", "subjects",
                 "--out", str(out)]) == 2
    assert "sha256 differs" in capsys.readouterr().err
    assert main(["osim", "import", str(out / "export.json"), "--muscles", "vasti=vasti", "--height-m", "1.8",
                 "--out", str(tmp_path / "d.toml")]) == 2
    assert "not an OpenSim model" in capsys.readouterr().err
    assert not (out / "opensim.log").exists() and not list(tmp_path.glob("**/opensim.log"))
    assert main(["osim", "import", "data/opensim/LaiUhlrich2022.osim", "--muscles", "vasti=vaslat_r", "--coordinates",
                 "hip=knee_angle_r", "--height-m", "1.7", "--out", str(tmp_path / "e.toml")]) == 2
    assert "one coordinate for two joints" in capsys.readouterr().err
    (tmp_path / "f.import.json").write_text('{"mine": 1}')
    assert main(["osim", "import", "data/opensim/LaiUhlrich2022.osim", "--muscles", "vasti=vaslat_r",
                 "--height-m", "1.7", "--out", str(tmp_path / "f.toml")]) == 2
    assert json.loads((tmp_path / "f.import.json").read_text()) == {"mine": 1}
    monkeypatch.setattr(osim, "available", lambda: False)
    with pytest.raises(BuildError, match="pip install 'myocal\\[opensim\\]'"):
        osim.run("sample", {})


@pytest.mark.slow
def test_anatomical_paths_from_the_lai_uhlrich_model_go_round_trip(tmp_path):
    """--path-order 3: the muscle-tendon lengths as cubics of the joint angles (item 4 of the issue); the
    vasti arm falls with knee flexion as the model's does, the export holds the cubic exactly, and the
    moments agree within the bound of the curve mappings."""
    groups = ["iliopsoas=iliacus_r,psoas_r", "glutei=glmax1_r,glmax2_r,glmax3_r",
              "hamstrings=semimem_r,semiten_r,bflh_r", "rectus_femoris=recfem_r", "vasti=vasint_r,vaslat_r,vasmed_r",
              "gastrocnemius=gasmed_r,gaslat_r", "soleus=soleus_r", "tibialis_anterior=tibant_r"]
    reports = {}
    for order in (1, 3):
        out = tmp_path / f"lai{order}.toml"
        assert main(["osim", "import", "data/opensim/LaiUhlrich2022.osim", "--muscles", *groups, "--height-m", "1.70",
                     "--path-order", str(order), "--out", str(out)]) == 0
        reports[order] = {m["muscle"]: m["path"] for m in json.loads(out.with_suffix(".import.json").read_text())
                          ["muscles"]}
    for muscle in reports[1]:
        assert reports[3][muscle]["length_fit_max_abs_m"] < reports[1][muscle]["length_fit_max_abs_m"], muscle
    from myocal.body.leg import load_leg
    leg = load_leg(tmp_path / "lai3.toml")
    vasti = leg.muscles[leg.index("vasti")].path
    arms = vasti.arms(np.radians([[0.0, 30.0, 0.0], [0.0, 90.0, 0.0]]))[:, 1]  # knee extensor: negative
    assert arms[0] < -0.03 and arms[1] > -0.03 and arms[1] - arms[0] > 0.01
    out = tmp_path / "exp"
    assert main(["osim", "export", "--params", str(tmp_path / "lai3.toml"), "--muscle-model", "thelen",
                 "--out", str(out)]) == 0
    doc = json.loads((out / "export.json").read_text())
    assert doc["height_m"] == 1.70 and all(p["length_fit_max_abs_m"] < 1e-9 for p in doc["paths"])
    assert main(["osim", "verify", str(out / "leg8.osim"), "--params", str(tmp_path / "lai3.toml"),
                 "--subjects", "subjects", "--out", str(out)]) == 0
    verify = json.loads((out / "osim_verify.json").read_text())
    for task, entry in verify["tasks"].items():
        assert entry["max_diff_pct_of_peak_in_domain"] <= entry["expected_max_diff_pct_of_peak"], task


def test_the_shipped_fit_meets_the_bound_where_its_fibres_exist(tmp_path):
    # the shipped width_slack fit puts loaded fibres at negative lengths (fiber_length_outside_range):
    # there OpenSim's classes cannot follow; where every loaded fibre is within the domain the
    # difference stays below the mappings' bound (measured: hip flexion 1.3 %, knee flexion 0.6 %,
    # knee extension 0.9 %; hip extension and both ankle tasks have no such posture)
    fit = tmp_path / "fit"
    assert main(["fit", "problems/width_slack.toml", "--out", str(fit), "--quiet", "--figures", "none"]) == 0
    out = tmp_path / "osim"
    assert main(["osim", "export", "--params", str(fit / "fit.json"), "--muscle-model", "thelen", "--out",
                 str(out)]) == 0
    assert main(["osim", "verify", str(out / "leg8.osim"), "--params", str(fit / "fit.json"), "--out", str(out)]) == 0
    doc = json.loads((out / "osim_verify.json").read_text())
    inside = {t: e for t, e in doc["tasks"].items() if e["max_diff_pct_of_peak_in_domain"] is not None}
    assert {"hip_flexion", "knee_flexion", "knee_extension"} <= set(inside)
    for task, entry in inside.items():
        assert entry["max_diff_pct_of_peak_in_domain"] <= entry["expected_max_diff_pct_of_peak"], task

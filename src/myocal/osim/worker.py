"""The OpenSim side of myocal's OpenSim interface: run as a script, in its own process.

OpenSim's Python wheel (4.6) and CasADi cannot share a process, so nothing here imports myocal
or CasADi: ``python worker.py REQUEST.json RESPONSE.json`` reads one request, does it with the
``opensim`` package, and writes the response (written to a temporary file, then renamed).  The
requests (``"command"``):

``build``      write a planar leg model (pelvis fixed to the ground; hip, knee and ankle pin joints
               in myocal's conventions) with the given muscles: each muscle's path a
               ``FunctionBasedPath`` whose length is a ``MultivariatePolynomialFunction`` of the
               three coordinates, its coefficients fitted (least squares) to myocal's lengths on a
               grid of postures; every curve parameter the class exposes is set as requested.
``curves``     the classes' normalised curves at given normalised lengths, with given curve
               parameters (to fit them to myocal's curves).
``fit_curves`` the curve parameters of a class closest (least squares) to myocal's curves.
``moments``    the muscles' tendon forces and moment arms at given postures and activations after
               ``Model.equilibrateMuscles``, and which points failed.
``sample``     path lengths and moment arms of named muscles over a grid of coordinate values.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import traceback

import numpy as np

COORDINATES = ("hip_flexion", "knee_flexion", "ankle_dorsiflexion")
JOINT_NAMES = ("hip", "knee", "ankle")
CLASSES = {"dgf": "DeGrooteFregly2016Muscle", "millard": "Millard2012EquilibriumMuscle",
           "thelen": "Thelen2003Muscle"}


class RequestError(ValueError):
    """The request names something the model does not have (reported to the caller as bad input)."""


def _osim():
    import opensim  # noqa: PLC0415 - the heavy import belongs to the commands that need it
    # OpenSim logs to opensim.log in the folder of the model it parses: never into a user's folder
    opensim.Logger.removeFileSink()
    return opensim


def _load(osim, path):
    """The model of ``path``, or a RequestError saying it is not one."""
    try:
        return osim.Model(path)
    except Exception as exc:  # noqa: BLE001 - OpenSim raises RuntimeError with Simbody's XML message
        raise RequestError(f"{path}: not an OpenSim model OpenSim 4.6 can read ({str(exc).strip()[:300]})") from None


# --------------------------------------------------------------------------------------------
# curves of the classes


def _muscle(kind: str, curve: dict | None = None):
    osim = _osim()
    muscle = getattr(osim, CLASSES[kind])()
    if curve:
        _set_curve(muscle, kind, curve)
        if kind == "millard":
            for part in (muscle.upd_ActiveForceLengthCurve(), muscle.upd_FiberForceLengthCurve(),
                         muscle.upd_TendonForceLengthCurve()):
                part.ensureCurveUpToDate()  # rebuilds the curve from its (new) properties
    return muscle


def _set_curve(muscle, kind: str, curve: dict) -> None:
    """Set the curve parameters of ``muscle`` (names as in the class's properties)."""
    if kind in ("dgf", "thelen"):  # the curves' parameters are the muscle's own properties
        for name, value in curve.items():
            getattr(muscle, f"set_{name}")(value)
    else:
        active = muscle.upd_ActiveForceLengthCurve()
        passive = muscle.upd_FiberForceLengthCurve()
        tendon = muscle.upd_TendonForceLengthCurve()
        for name, value in curve.items():
            part, _, prop = name.partition(".")
            target = {"active": active, "passive": passive, "tendon": tendon}[part]
            getattr(target, f"set_{prop}")(value)


def _curve_values(kind: str, curve: dict, lengths, strains) -> dict:
    """Active and passive force--length multipliers at normalised fibre ``lengths`` and the tendon
    force multiplier at tendon ``strains`` of ``kind`` with parameters ``curve``."""
    muscle = _muscle(kind, curve)
    if kind == "dgf":
        active = [muscle.calcActiveForceLengthMultiplier(float(x)) for x in lengths]
        passive = [muscle.calcPassiveForceMultiplier(float(x)) for x in lengths]
        tendon = [muscle.calcTendonForceMultiplier(1.0 + float(e)) for e in strains]
    elif kind == "thelen":
        # Thelen (2003), eqs. 2-4, with the class's parameters (OpenSim implements these)
        g = muscle.get_KshapeActive()
        kpe, e0 = muscle.get_KshapePassive(), muscle.get_FmaxMuscleStrain()
        active = [math.exp(-(float(x) - 1.0) ** 2 / g) for x in lengths]
        # zero at and below the optimal length, as OpenSim's Thelen2003Muscle::calcfpe
        passive = [(math.exp(kpe * (float(x) - 1.0) / e0) - 1.0) / (math.exp(kpe) - 1.0) if float(x) > 1.0 else 0.0
                   for x in lengths]
        et = muscle.get_FmaxTendonStrain()
        tendon = [_thelen_tendon(float(e), et) for e in strains]
    else:
        active_curve = muscle.get_ActiveForceLengthCurve()
        passive_curve = muscle.get_FiberForceLengthCurve()
        tendon_curve = muscle.get_TendonForceLengthCurve()
        active = [active_curve.calcValue(float(x)) for x in lengths]
        passive = [passive_curve.calcValue(float(x)) for x in lengths]
        tendon = [tendon_curve.calcValue(1.0 + float(e)) for e in strains]
    return {"active": active, "passive": passive, "tendon": tendon}


def _thelen_tendon(strain: float, strain_at_one: float) -> float:
    """Thelen (2003) tendon force--strain, eq. 5 (as in OpenSim's Thelen2003Muscle)."""
    ktoe, ftoe, klin = 3.0, 0.33, 1.712 / strain_at_one
    etoe = 99.0 * strain_at_one * math.e ** 3 / (166.0 * math.e ** 3 - 67.0)
    if strain > etoe:
        return klin * (strain - etoe) + ftoe
    if strain > 0:
        return ftoe / (math.exp(ktoe) - 1.0) * (math.exp(ktoe * strain / etoe) - 1.0)
    return 0.0


def command_curves(request: dict) -> dict:
    return {"curves": [_curve_values(request["class"], c, request["lengths"], request["strains"])
                       for c in request["curve_parameters"]]}


#: what each class can fit to myocal's curves: parameter -> (start, lower, upper), by curve
FITTED = {
    # OpenSim 4.6 refuses DGF width scales below 1 (curves narrower than its default)
    "dgf": {"active": {"active_force_width_scale": (1.2, 1.0, 5.0)},
            "passive": {"passive_fiber_strain_at_one_norm_force": (0.6, 0.05, 5.0)}},
    "thelen": {"active": {"KshapeActive": (0.3, 0.005, 10.0)},
               "passive": {"FmaxMuscleStrain": (0.6, 0.05, 5.0), "KshapePassive": (4.0, 1.0, 10.0)}},
    "millard": {"active": {"active.min_norm_active_fiber_length": (0.47, 0.05, 0.95),
                           "active.transition_norm_fiber_length": (0.73, 0.1, 0.99),
                           "active.max_norm_active_fiber_length": (1.8, 1.05, 4.0),
                           "active.shallow_ascending_slope": (0.8, 0.0, 0.99)},
                "passive": {"passive.strain_at_one_norm_force": (0.7, 0.05, 4.0),
                            "passive.strain_at_zero_force": (0.0, -0.5, 1.0)}},
}


TENDON = {"dgf": "tendon_strain_at_one_norm_force", "thelen": "FmaxTendonStrain",
          "millard": "tendon.strain_at_one_norm_force"}


def _tendon_strains(kind: str, curve: dict, forces: np.ndarray, top: float) -> np.ndarray:
    """The class's tendon strain at ``forces`` (Fmax): its force--strain curve inverted on a fine grid."""
    grid = np.linspace(0.0, 3.0 * top, 601)
    values = np.maximum.accumulate(np.asarray(_curve_values(kind, curve, [], grid)["tendon"]))
    return np.interp(forces, values, grid)


def command_fit_curves(request: dict) -> dict:
    """Least-squares fit of a class's exposed curve parameters to myocal's curves: active and passive
    force--length in Fmax at normalised lengths, tendon strain at given forces."""
    from scipy.optimize import least_squares  # noqa: PLC0415
    kind, out = request["class"], []
    for target in request["targets"]:
        result = {"parameters": dict(target.get("fixed", {})), "residual": {}}
        for part in ("active", "passive", "tendon"):
            samples = target.get(part)
            if not samples:
                continue
            if part == "tendon":
                forces, wanted = np.array(samples["forces"], float), np.array(samples["strains"], float)
                table = {TENDON[kind]: (float(wanted[-1]), 0.5 * float(wanted[-1]), 1.5 * float(wanted[-1]))}
            else:
                table = FITTED[kind][part]
                x, wanted = np.array(samples["lengths"], float), np.array(samples["values"], float)
            names = list(table)

            def residual(v, names=names, part=part):
                curve = {**result["parameters"], **dict(zip(names, map(float, v)))}
                try:
                    if part == "tendon":
                        return _tendon_strains(kind, curve, forces, float(wanted[-1])) - wanted
                    return np.asarray(_curve_values(kind, curve, x, [])[part]) - wanted
                except Exception:  # noqa: BLE001 - a curve the class refuses: a large residual
                    return np.full(wanted.size, 10.0)

            lower = [table[n][1] for n in names]
            upper = [table[n][2] for n in names]
            best = None
            for scale in (1.0, 0.8, 1.25):
                x0 = np.clip(np.array([table[n][0] for n in names]) * scale, lower, upper)
                fit = least_squares(residual, x0, bounds=(lower, upper), diff_step=1e-6, xtol=1e-12, ftol=1e-12)
                if best is None or fit.cost < best.cost:
                    best = fit
            result["parameters"].update(dict(zip(names, map(float, best.x))))
            r = residual(best.x)
            unit = "strain" if part == "tendon" else "Fmax"
            result["residual"][part] = {f"max_abs_{unit}": float(np.max(np.abs(r))),
                                        f"rms_{unit}": float(np.sqrt(np.mean(r ** 2))),
                                        "at_bound": [n for n, v, lo, hi in zip(names, best.x, lower, upper)
                                                     if min(v - lo, hi - v) <= 1e-6 * (hi - lo)]}
        out.append(result)
    return {"fits": out}


# --------------------------------------------------------------------------------------------
# the planar leg model


def _fitted_polynomial(osim, postures, lengths, order: int):
    """``MultivariatePolynomialFunction`` of the 3 coordinates fitted to ``lengths`` at ``postures``."""
    n_terms = math.comb(3 + order, order)
    f = osim.MultivariatePolynomialFunction()
    f.setDimension(3)
    f.setOrder(order)
    f.setCoefficients(osim.Vector(n_terms, 1.0))
    terms = np.array([[v for v in _vector(f.getTermValues(osim.Vector(list(map(float, q)))))] for q in postures])
    coefficients, *_ = np.linalg.lstsq(terms, np.asarray(lengths, float), rcond=None)
    f.setCoefficients(osim.Vector(list(map(float, coefficients))))
    fitted = terms @ coefficients
    return f, float(np.max(np.abs(fitted - np.asarray(lengths, float))))


def _vector(v):
    return [v.get(i) for i in range(v.size())]


def command_build(request: dict) -> dict:
    """Write the leg model of ``request`` (see :mod:`myocal.osim.export`) to ``request["out"]``."""
    osim = _osim()
    kind = request["class"]
    model = osim.Model()
    model.setName(request["name"])
    model.setGravity(osim.Vec3(0, -9.80665, 0))
    segments = request["segments"]
    previous = None
    for k, seg in enumerate(segments):
        body = osim.Body(seg["name"], seg["mass_kg"], osim.Vec3(*seg["center_of_mass_m"]), osim.Inertia(*seg["inertia_kg_m2"]))
        model.addBody(body)
        if k == 0:
            joint = osim.WeldJoint("ground_pelvis", model.getGround(), osim.Vec3(0, seg["height_above_ground_m"], 0),
                                   osim.Vec3(0), body, osim.Vec3(0), osim.Vec3(0))
        else:
            j = k - 1
            joint = osim.PinJoint(JOINT_NAMES[j], previous, osim.Vec3(*segments[k - 1]["distal_joint_m"]),
                                  osim.Vec3(0), body, osim.Vec3(0), osim.Vec3(0))
            c = joint.updCoordinate()
            c.setName(COORDINATES[j])
            low, high = request["coordinate_ranges_rad"][j]
            c.setRangeMin(low)
            c.setRangeMax(high)
            c.setDefaultValue(0.0)
        model.addJoint(joint)
        previous = body
    postures = request["path_postures_rad"]
    paths = []
    keep = []  # the Python wrappers of what the model now holds stay alive as long as it does
    for spec in request["muscles"]:
        muscle = _muscle(kind)
        muscle.setName(spec["name"])
        muscle.set_max_isometric_force(spec["max_isometric_force"])
        muscle.set_optimal_fiber_length(spec["optimal_fiber_length"])
        muscle.set_tendon_slack_length(spec["tendon_slack_length"])
        muscle.set_pennation_angle_at_optimal(spec["pennation_angle_at_optimal"])
        muscle.set_max_contraction_velocity(spec["max_contraction_velocity"])
        for name, value in spec.get("class_properties", {}).items():
            getattr(muscle, f"set_{name}")(value)
        _set_curve(muscle, kind, spec.get("curve", {}))
        path = osim.FunctionBasedPath()
        path.setName("path")
        f, error = _fitted_polynomial(osim, postures, spec["path_lengths_m"], request.get("path_order", 1))
        path.setLengthFunction(f)
        path.setCoordinatePaths(osim.StdVectorString([f"/jointset/{j}/{c}" for j, c in zip(JOINT_NAMES, COORDINATES)]))
        muscle.set_path(path)
        # the class checks its properties here; a refusal raises (adding it unchecked would crash)
        muscle.finalizeFromProperties()
        model.addForce(muscle)
        keep += [muscle, path, f]
        paths.append({"muscle": spec["name"], "length_fit_max_abs_m": error})
    model.finalizeConnections()
    model.initSystem()
    model.printToXML(request["out"])
    return {"written": request["out"], "paths": paths, "opensim_version": osim.__version__}


# --------------------------------------------------------------------------------------------
# moments and path sampling


def command_moments(request: dict) -> dict:
    """Tendon forces and moment arms at every (posture, activations) point after equilibration."""
    osim = _osim()
    model = _load(osim, request["model"])
    state = model.initSystem()
    muscles = model.getMuscles()
    names = [muscles.get(i).getName() for i in range(muscles.getSize())]
    coords = [model.getCoordinateSet().get(c) for c in request["coordinates"]]
    forces, arms, failed = [], [], []
    for k, (posture, activations) in enumerate(zip(request["postures_rad"], request["activations"])):
        for c, q in zip(coords, posture):
            c.setValue(state, float(q), False)
        model.assemble(state)
        for i, a in enumerate(activations):
            muscles.get(i).setActivation(state, float(a))
        try:
            model.equilibrateMuscles(state)
            model.realizeDynamics(state)
            f = [muscles.get(i).getTendonForce(state) for i in range(len(names))]
            r = [[muscles.get(i).computeMomentArm(state, c) for c in coords] for i in range(len(names))]
            residual = _equilibrium_residual(model, muscles, state, names)
            ok = all(math.isfinite(v) for v in f) and residual <= request.get("residual_tolerance", 1e-3)
        except Exception as exc:  # noqa: BLE001 - OpenSim's equilibrium solver raises on failure
            f, r, ok, residual = [math.nan] * len(names), [[math.nan] * len(coords)] * len(names), False, str(exc)
        if not ok:
            failed.append({"point": k, "reason": residual if isinstance(residual, str) else
                           f"equilibrium residual {residual:.3g} of Fmax"})
        forces.append(f)
        arms.append(r)
    return {"muscles": names, "classes": [muscles.get(i).getConcreteClassName() for i in range(len(names))],
            "tendon_force_N": forces, "moment_arm_m": arms, "failed": failed}


def _equilibrium_residual(model, muscles, state, names) -> float:
    """Largest |tendon force - fibre force along the tendon| / Fmax of the equilibrated muscles."""
    worst = 0.0
    for i in range(len(names)):
        m = muscles.get(i)
        along = m.getFiberForceAlongTendon(state)
        worst = max(worst, abs(m.getTendonForce(state) - along) / m.getMaxIsometricForce())
    return worst


def command_sample(request: dict) -> dict:
    """Lengths (m) and moment arms (m) of ``muscles`` at ``values`` of ``coordinates`` (others at default)."""
    osim = _osim()
    model = _load(osim, request["model"])
    state = model.initSystem()
    coordinate_set = model.getCoordinateSet()
    absent = [c for c in request["coordinates"] if not coordinate_set.contains(c)]
    if absent:
        raise RequestError(f"the model has no coordinate(s) {', '.join(absent)}; it has "
                         + ", ".join(coordinate_set.get(i).getName() for i in range(coordinate_set.getSize())))
    coords = [coordinate_set.get(c) for c in request["coordinates"]]
    ranges = [[c.getRangeMin(), c.getRangeMax()] for c in coords]
    forces = model.getForceSet()
    missing = [n for n in request["muscles"] if not forces.contains(n)]
    if missing:
        have = [model.getMuscles().get(i).getName() for i in range(model.getMuscles().getSize())]
        raise RequestError(f"the model has no muscle(s) {', '.join(missing)}; it has {', '.join(have[:40])}"
                         + (" ..." if len(have) > 40 else ""))
    out = {name: {"length_m": [], "moment_arm_m": []} for name in request["muscles"]}
    muscles = {name: osim.Muscle.safeDownCast(forces.get(name)) for name in request["muscles"]}
    not_muscles = [n for n, m in muscles.items() if m is None]
    if not_muscles:
        raise RequestError(f"{', '.join(not_muscles)}: a force of the model but not a Muscle")
    for values in request["values"]:
        for c, v in zip(coords, values):
            c.setValue(state, float(v), False)
        model.assemble(state)
        model.realizePosition(state)
        for name, m in muscles.items():
            out[name]["length_m"].append(m.getLength(state))
            out[name]["moment_arm_m"].append([m.computeMomentArm(state, c) for c in coords])
    curves = {}
    if request.get("curves"):
        lengths, strains = request["curves"]["lengths"], request["curves"]["strains"]
        for name, m in muscles.items():
            curves[name] = _model_muscle_curves(osim, m, lengths, strains)
    return {"samples": out, "coordinate_ranges_rad": ranges, "curves": curves,
            "properties": {name: {"class": m.getConcreteClassName(),
                                  "activation_time_constant": _maybe(m, "activation_time_constant"),
                                  "deactivation_time_constant": _maybe(m, "deactivation_time_constant"),
                                  "max_isometric_force": m.getMaxIsometricForce(),
                                  "optimal_fiber_length": m.getOptimalFiberLength(),
                                  "tendon_slack_length": m.getTendonSlackLength(),
                                  "pennation_angle_at_optimal": m.getPennationAngleAtOptimalFiberLength(),
                                  "max_contraction_velocity": m.getMaxContractionVelocity()}
                           for name, m in muscles.items()}}


def _maybe(muscle, prop):
    """A numeric property of the muscle's concrete class, or None if it has none."""
    concrete = getattr(_osim(), muscle.getConcreteClassName(), None)
    down = concrete.safeDownCast(muscle) if concrete is not None else None
    getter = getattr(down, f"get_{prop}", None)
    return float(getter()) if getter is not None else None


def _model_muscle_curves(osim, muscle, lengths, strains) -> dict:
    """Active and passive force--length (normalised fibre lengths) and tendon force (strains) of a
    muscle of a loaded model, by its own class."""
    name = muscle.getConcreteClassName()
    if name == "Millard2012EquilibriumMuscle":
        m = osim.Millard2012EquilibriumMuscle.safeDownCast(muscle)
        a, p, t = m.getActiveForceLengthCurve(), m.getFiberForceLengthCurve(), m.getTendonForceLengthCurve()
        return {"active": [a.calcValue(float(x)) for x in lengths], "passive": [p.calcValue(float(x)) for x in lengths],
                "tendon": [t.calcValue(1.0 + float(e)) for e in strains]}
    if name == "DeGrooteFregly2016Muscle":
        m = osim.DeGrooteFregly2016Muscle.safeDownCast(muscle)
        return {"active": [m.calcActiveForceLengthMultiplier(float(x)) for x in lengths],
                "passive": [m.calcPassiveForceMultiplier(float(x)) for x in lengths],
                "tendon": [m.calcTendonForceMultiplier(1.0 + float(e)) for e in strains]}
    if name == "Thelen2003Muscle":
        m = osim.Thelen2003Muscle.safeDownCast(muscle)
        curve = {"KshapeActive": m.get_KshapeActive(), "KshapePassive": m.get_KshapePassive(),
                 "FmaxMuscleStrain": m.get_FmaxMuscleStrain(), "FmaxTendonStrain": m.get_FmaxTendonStrain()}
        return _curve_values("thelen", curve, lengths, strains)
    raise RequestError(f"{muscle.getName()}: muscle class {name} is not one myocal reads (Millard2012EquilibriumMuscle, "
                     "DeGrooteFregly2016Muscle, Thelen2003Muscle)")


COMMANDS = {"build": command_build, "curves": command_curves, "fit_curves": command_fit_curves,
            "moments": command_moments, "sample": command_sample}


def main(argv) -> int:
    if len(argv) != 3:
        print("usage: worker.py REQUEST.json RESPONSE.json", file=sys.stderr)
        return 2
    with open(argv[1], encoding="utf-8") as fh:
        request = json.load(fh)
    try:
        response = {"ok": True, **COMMANDS[request["command"]](request)}
    except RequestError as exc:
        response = {"ok": False, "input_error": True, "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - reported to the caller, which raises a clear error
        response = {"ok": False, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
    folder = os.path.dirname(os.path.abspath(argv[2]))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".response-", suffix=".json")
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(response, fh, allow_nan=True)
    os.replace(tmp, argv[2])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))

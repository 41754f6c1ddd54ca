"""The eight-muscle leg as an OpenSim model: ``myocal osim export``.

The model is planar: pelvis welded to the ground, thigh, shank and foot on pin joints whose
coordinates are myocal's (``hip_flexion``, ``knee_flexion``, ``ankle_dorsiflexion``, rad, zero
in upright standing; flexion and dorsiflexion positive).  Segment lengths, masses and inertias
follow Winter (2009, Biomechanics and Motor Control of Human Movement, 4th ed., Table 4.1) for
the body height and mass; they do not enter the muscles.

Each muscle's path is a ``FunctionBasedPath``: its length is a polynomial of the three
coordinates fitted to myocal's muscle--tendon lengths (gait2d's paths are linear in the angles,
``Lm = L0 - r . q``, so the first-order polynomial is exact), and OpenSim's moment arm
``-dL/dq`` equals myocal's ``r``.

The curves are mapped, not copied: each OpenSim class has its own curve families.

* DeGrooteFregly2016Muscle: ``active_force_width_scale`` fitted (least squares) to myocal's
  active force--length curve; ``passive_fiber_strain_at_one_norm_force`` to the PEE, or the
  passive force ignored (``ignore_passive_fiber_force``) where the fit had no PEE;
  ``tendon_strain_at_one_norm_force`` fitted to myocal's SEE strain at every force.
* Thelen2003Muscle: ``KshapeActive = W^2`` (Thelen's ``exp(-(l-1)^2/gamma)`` is then myocal's
  Gaussian exactly); its passive curve cannot be switched off and starts at the optimal length;
  ``FmaxTendonStrain`` fitted like DGF's.
* Millard2012EquilibriumMuscle: the active curve's four shape parameters fitted; passive and
  tendon curves likewise.

The residual of every fit (largest and RMS difference, in Fmax or in strain) is written to
``export.json`` with the mapping.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..body.leg import ANGLE_COLUMNS, JOINTS, Leg, ModelOptions, options_for
from ..body.parameter_sets import parameter_set
from ..errors import InputError
from ..fileio import atomic_write_json, read_user_json, result_folder
from ..muscle.force_length import ForceLengthShape
from . import run

MUSCLE_MODELS = ("dgf", "millard", "thelen")
CLASS_NAMES = {"dgf": "DeGrooteFregly2016Muscle", "millard": "Millard2012EquilibriumMuscle",
               "thelen": "Thelen2003Muscle"}
#: the lowest activation each class accepts (OpenSim 4.6: Thelen2003Muscle refuses below 0.01;
#: Millard2012EquilibriumMuscle's minimum_activation default 0.01; DGF accepts 0)
MIN_ACTIVATION = {"dgf": 0.0, "millard": 0.01, "thelen": 0.01}
DEFAULT_BODY_MASS_KG = 75.0
#: coordinate ranges of the model, deg (myocal's accepted data ranges)
COORDINATE_RANGES_DEG = ((-40.0, 140.0), (-15.0, 160.0), (-70.0, 50.0))
#: Winter (2009), Table 4.1: segment mass / body mass, CoM from the proximal joint / segment length,
#: radius of gyration about the CoM / segment length; lengths / body height (Fig. 4.1)
WINTER = {"pelvis": (0.142, 0.5, 0.3, 0.10), "thigh": (0.100, 0.433, 0.323, 0.245),
          "shank": (0.0465, 0.433, 0.302, 0.246), "foot": (0.0145, 0.5, 0.475, 0.152)}
HIP_HEIGHT = 0.530  #: hip joint height / body height, standing (Winter 2009, Fig. 4.1)


@dataclass
class ExportSource:
    """What is exported: the leg (scaled, strength applied), its options, and where it comes from."""

    leg: Leg
    options: ModelOptions
    params: str
    subject: str | None
    height_m: float
    body_mass_kg: float
    strength_scale: float


def export_source(params: str, subject: str | None = None, body_mass_kg: float | None = None,
                  options: ModelOptions | tuple | None = None) -> ExportSource:
    """The leg of ``params`` (``published``, ``theoretical``, a leg TOML or a fit.json), at its own
    reference height, or scaled to ``subject`` of the fit.json with its strength scale applied to every Fmax."""
    name, leg = parameter_set(params)
    subjects = {}
    if Path(params).suffix.lower() == ".json":
        subjects = read_user_json(Path(params), "fit.json").get("subjects") or {}
    # a fit's (or a leg file's declared) options, or those asked for, or the defaults
    if isinstance(options, ModelOptions):
        options = (options.force_length.value, options.parallel_elastic)
    options = options_for(leg, *(options or (None, None)), "--pee/--force-length")
    height, mass, strength = leg.height_m, body_mass_kg or DEFAULT_BODY_MASS_KG, 1.0
    if subject is not None:
        if not subjects:
            raise InputError("--subject", "needs --params FIT.json (a fit that estimated the subject's strength)")
        if subject not in subjects:
            raise InputError("--subject", f"{subject!r} is not a subject of {params}; expected one of "
                                          f"{', '.join(sorted(subjects))}")
        entry = subjects[subject]
        height = float(entry["height_m"])
        mass = body_mass_kg or float(entry.get("body_mass_kg", DEFAULT_BODY_MASS_KG))
        strength = float(entry.get("strength_scale", 1.0))
    if subject is None:  # a fit's subjects' strengths are not in its parameter set: say so
        from dataclasses import replace

        from ..body.parameter_sets import strength_warnings

        leg = replace(leg, warnings=tuple(leg.warnings) + tuple(strength_warnings(params)))
    leg = leg.scaled_to_height(height) if abs(height - leg.height_m) > 1e-12 else leg
    if strength != 1.0:
        leg = leg.with_muscle_parameters(max_isometric_force={m.name: m.parameters.max_isometric_force * strength
                                                              for m in leg.muscles})
    return ExportSource(leg, options, str(params), subject, height, mass, strength)


def params_identity(params: str) -> dict:
    """What identifies the exported parameters: the name of a built-in set, or a file's path and sha256."""
    path = Path(params)
    if path.is_file():
        return {"params": str(path.resolve()), "params_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    return {"params": str(params), "params_sha256": None}


# ------------------------------------------------------------------------------------------
# myocal's curves, to be matched


def myocal_active(lengths, width: float, shape: ForceLengthShape) -> np.ndarray:
    x = (np.asarray(lengths, float) - 1.0) / width
    return np.exp(-x ** 2) if shape is ForceLengthShape.GAUSSIAN else np.maximum(0.0, 1.0 - x ** 2)


def myocal_passive(lengths, p) -> np.ndarray:
    """PEE force (Fmax) of myocal at normalised fibre lengths (its tiny linear slack term left out)."""
    x = np.asarray(lengths, float) - p.pee_slack_length
    return p.pee_stiffness * np.maximum(x, 0.0) ** 2


def myocal_tendon_strain(forces, p) -> np.ndarray:
    """SEE strain at tendon forces (Fmax): ``F = (strain / umax)^2`` (its linear slack term left out)."""
    return p.tendon_strain_at_max_force * np.sqrt(np.asarray(forces, float))


def _active_range(width: float, shape: ForceLengthShape) -> np.ndarray:
    """Normalised lengths where the active curve is fitted: where myocal's is above 0.05, within 0.4..1.8."""
    reach = width * (math.sqrt(-math.log(0.05)) if shape is ForceLengthShape.GAUSSIAN else math.sqrt(0.95))
    return np.linspace(max(0.4, 1.0 - reach), min(1.8, 1.0 + reach), 61)


def _passive_range(p) -> np.ndarray:
    """From the PEE slack to where it carries Fmax (at most 1.9 optimal lengths)."""
    top = p.pee_slack_length + 1.0 / math.sqrt(max(p.pee_stiffness, 1e-9))
    return np.linspace(max(p.pee_slack_length, 0.5), min(top, 1.9), 41)


def curve_targets(source: ExportSource, kind: str) -> list[dict]:
    """Per muscle: myocal's curves sampled for the class's fit, and the parameters fixed by mapping."""
    targets = []
    for m in source.leg.muscles:
        p = m.parameters
        target = {"fixed": {}}
        if kind == "thelen" and source.options.force_length is ForceLengthShape.GAUSSIAN:
            target["fixed"]["KshapeActive"] = p.fiber_width ** 2  # exact: exp(-(l-1)^2/gamma)
        else:
            lengths = _active_range(p.fiber_width, source.options.force_length)
            target["active"] = {"lengths": lengths.tolist(),
                                "values": myocal_active(lengths, p.fiber_width, source.options.force_length).tolist()}
        if source.options.parallel_elastic:
            lengths = _passive_range(p)
            target["passive"] = {"lengths": lengths.tolist(), "values": myocal_passive(lengths, p).tolist()}
        elif kind != "dgf":
            # no PEE in myocal's fit, and this class's passive curve cannot be switched off: make it
            # as small as the class allows over the operating range
            lengths = np.linspace(1.0, 1.8, 41)
            target["passive"] = {"lengths": lengths.tolist(), "values": np.zeros(lengths.size).tolist()}
        forces = np.linspace(0.02, 1.0, 50)
        target["tendon"] = {"forces": forces.tolist(), "strains": myocal_tendon_strain(forces, p).tolist()}
        targets.append(target)
    return targets


def _segments(height: float, mass: float) -> list[dict]:
    out = []
    for name in ("pelvis", "thigh", "shank", "foot"):
        frac, com, gyration, length = WINTER[name]
        L = length * height
        m = frac * mass
        i = m * (gyration * L) ** 2
        if name == "foot":  # the foot lies along x (forward) from the ankle
            out.append({"name": name, "mass_kg": m, "center_of_mass_m": [com * L - 0.25 * L, 0.0, 0.0],
                        "inertia_kg_m2": [0.1 * i, i, i], "distal_joint_m": [0.0, 0.0, 0.0]})
        elif name == "pelvis":
            out.append({"name": name, "mass_kg": m, "center_of_mass_m": [0.0, 0.05 * height, 0.0],
                        "inertia_kg_m2": [i, i, i], "distal_joint_m": [0.0, 0.0, 0.0],
                        "height_above_ground_m": HIP_HEIGHT * height})
        else:
            out.append({"name": name, "mass_kg": m, "center_of_mass_m": [0.0, -com * L, 0.0],
                        "inertia_kg_m2": [i, 0.1 * i, i], "distal_joint_m": [0.0, -L, 0.0]})
    return out


def path_order(leg: Leg) -> int:
    """The polynomial order that holds every path of the leg exactly (1: gait2d's linear paths)."""
    return max([1] + [max(i + j + k for i, j, k, _ in m.path.polynomial) for m in leg.muscles
                      if m.path.polynomial is not None])


def path_postures(leg: Leg) -> np.ndarray:
    """Postures (rad) on which the path polynomials are fitted: a 7 x 7 x 7 grid over the ranges."""
    axes = [np.radians(np.linspace(lo, hi, 7)) for lo, hi in COORDINATE_RANGES_DEG]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def export(out, source: ExportSource, kind: str, command: str = "") -> dict:
    """Write ``out/leg8.osim`` and ``out/export.json``; return the export record."""
    if kind not in MUSCLE_MODELS:
        raise InputError("--muscle-model", f"unknown {kind!r}; expected one of {', '.join(MUSCLE_MODELS)}")
    leg, options = source.leg, source.options
    targets = curve_targets(source, kind)
    fits = run("fit_curves", {"class": kind, "targets": targets})["fits"]
    postures = path_postures(leg)
    lengths = leg.muscle_tendon_lengths(postures)
    muscles, mapping = [], []
    for i, (m, fit, target) in enumerate(zip(leg.muscles, fits, targets)):
        p = m.parameters
        curve = dict(fit["parameters"])
        props = {}
        if kind == "dgf":
            props["ignore_passive_fiber_force"] = not options.parallel_elastic
            props["fiber_damping"] = 0.0
            props["activation_time_constant"] = p.activation_time
            props["deactivation_time_constant"] = p.deactivation_time
        elif kind == "thelen":
            props["activation_time_constant"] = p.activation_time
            props["deactivation_time_constant"] = p.deactivation_time
            props["minimum_activation"] = MIN_ACTIVATION["thelen"]
        else:
            props["activation_time_constant"] = p.activation_time
            props["deactivation_time_constant"] = p.deactivation_time
            props["minimum_activation"] = MIN_ACTIVATION["millard"]
        muscles.append({"name": m.name, "max_isometric_force": p.max_isometric_force,
                        "optimal_fiber_length": p.optimal_fiber_length, "tendon_slack_length": p.tendon_slack_length,
                        "pennation_angle_at_optimal": p.optimal_pennation_angle,
                        "max_contraction_velocity": p.max_contraction_velocity, "curve": curve,
                        "class_properties": props, "path_lengths_m": lengths[:, i].tolist()})
        mapping.append({"muscle": m.name, "class": CLASS_NAMES[kind], "curve_parameters": curve,
                        "class_properties": props,
                        "active_force_length": ({"mapping": "KshapeActive = fiber_width^2 (exact for the Gaussian)"}
                                                if "active" not in target else
                                                {"mapping": "least squares on normalised lengths "
                                                            f"{target['active']['lengths'][0]:.3f}.."
                                                            f"{target['active']['lengths'][-1]:.3f}",
                                                 "residual_Fmax": fit["residual"].get("active")}),
                        "passive_force_length": ({"mapping": "least squares from the PEE slack to Fmax",
                                                  "residual_Fmax": fit["residual"].get("passive")}
                                                 if options.parallel_elastic else
                                                 {"mapping": "ignored (ignore_passive_fiber_force)"} if kind == "dgf"
                                                 else {"mapping": "cannot be switched off in this class (myocal's "
                                                                  "fit had no PEE): fitted to zero force at "
                                                                  "normalised lengths 1.0..1.8",
                                                       "residual_Fmax": fit["residual"].get("passive")}),
                        "tendon_force_length": {"mapping": "strain at Fmax fitted to myocal's SEE strain at "
                                                           "forces 0.02..1 Fmax", "residual": fit["residual"]["tendon"]},
                        "myocal": {"fiber_width": p.fiber_width, "tendon_strain_at_max_force":
                                   p.tendon_strain_at_max_force, "pee_slack_length": p.pee_slack_length,
                                   "pee_stiffness": p.pee_stiffness}})
    request = {"class": kind, "name": "leg8", "segments": _segments(source.height_m, source.body_mass_kg),
               "coordinate_ranges_rad": [list(map(math.radians, r)) for r in COORDINATE_RANGES_DEG],
               "path_postures_rad": postures.tolist(), "path_order": path_order(leg), "muscles": muscles}
    out = Path(out)
    with result_folder(out, "osim", [source.params] if Path(source.params).exists() else []) as tmp:
        request["out"] = str((tmp / "leg8.osim").resolve())  # the worker runs in its own folder
        built = run("build", request)
        model_file = tmp / "leg8.osim"
        record = {"command": command, **params_identity(source.params), "subject": source.subject,
                  "model_sha256": hashlib.sha256(model_file.read_bytes()).hexdigest(),
                  "muscle_model": kind, "opensim_class": CLASS_NAMES[kind],
                  "opensim_version": built.get("opensim_version"),
                  "height_m": source.height_m, "body_mass_kg": source.body_mass_kg,
                  "strength_scale": source.strength_scale,
                  "options": {"force_length": options.force_length.value, "parallel_elastic": options.parallel_elastic},
                  "coordinates": {"names": ["hip_flexion", "knee_flexion", "ankle_dorsiflexion"],
                                  "columns": list(ANGLE_COLUMNS), "unit": "rad",
                                  "convention": "myocal: flexion and dorsiflexion positive, zero standing"},
                  "minimum_activation": MIN_ACTIVATION[kind],
                  "paths": [{"muscle": pth["muscle"], "function": f"MultivariatePolynomialFunction order "
                             f"{path_order(leg)} of (hip_flexion, knee_flexion, ankle_dorsiflexion)",
                             "length_fit_max_abs_m": pth["length_fit_max_abs_m"]} for pth in built["paths"]],
                  "muscles": mapping,
                  "segments": "Winter (2009) Table 4.1 for the height and body mass; they do not enter the muscles",
                  "joints": list(JOINTS), "warnings": list(leg.warnings) + mapping_warnings(mapping, source.params)}
        atomic_write_json(tmp / "export.json", record)
    return record


#: largest difference (Fmax) of an OpenSim class's active force-length curve from myocal's that passes
#: without a warning: above it the exported muscle is another muscle where its curves part
MAPPING_WARNING_FMAX = 0.05


def mapping_warnings(mapping: list, params) -> list[dict]:
    """A warning per muscle whose active force-length curve the OpenSim class cannot follow to within
    :data:`MAPPING_WARNING_FMAX` (narrow fitted widths against a class's fixed curve shape)."""
    out = []
    for m in mapping:
        worst = (m["active_force_length"].get("residual_Fmax") or {}).get("max_abs_Fmax") or 0.0
        if worst > MAPPING_WARNING_FMAX:
            out.append({"code": "osim_curve_mismatch", "file": str(params), "muscle": m.get("muscle"), "message":
                        f"{m.get('muscle')}: the OpenSim class's active force-length curve differs from myocal's by "
                        f"up to {worst:.3f} Fmax (more than {MAPPING_WARNING_FMAX:g}): its moments in OpenSim differ "
                        "where the curves part (see `myocal osim verify`)"})
    return out


def load_export(path) -> dict:
    """The export.json beside an exported model (or in a folder)."""
    path = Path(path)
    sidecar = path / "export.json" if path.is_dir() else path.with_name("export.json")
    if not sidecar.is_file():
        raise InputError(sidecar, "no export.json beside the model (write the model with `myocal osim export`)")
    doc = read_user_json(sidecar, "export.json")
    required = ("muscle_model", "opensim_class", "muscles", "coordinates", "options", "params", "model_sha256")
    if not isinstance(doc, dict) or doc.get("muscle_model") not in MUSCLE_MODELS \
            or any(k not in doc for k in required) or not isinstance(doc.get("muscles"), list) \
            or not isinstance(doc.get("coordinates"), dict) or "names" not in doc["coordinates"]:
        raise InputError(sidecar, "not a myocal export.json (expected " + ", ".join(required) + ")")
    if not path.is_dir() and hashlib.sha256(path.read_bytes()).hexdigest() != doc["model_sha256"]:
        raise InputError(path, f"is not the model {sidecar} describes (its sha256 differs): export it again")
    return doc


__all__ = ["export", "export_source", "ExportSource", "MUSCLE_MODELS", "MIN_ACTIVATION", "load_export",
           "curve_targets", "myocal_active", "path_postures"]

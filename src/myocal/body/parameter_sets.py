"""Parameter sets of the eight-muscle leg, by name: the registry a problem file or the CLI names.

* ``published``: gait2dc_par.xls (van den Bogert; BioMAC-Sim-Toolbox), the file shipped
  in ``myocal/body/data/leg8_gait2dc.toml``;
* ``theoretical``: the 1998 paper's morphology-only model, every width 0.54 (van den
  Bogert, Gerritsen & Cole 1998, J Electromyogr Kinesiol 8:119-124);
* any other value: the path of a leg TOML file (format in :func:`myocal.body.leg.load_leg`), or of a
  ``fit.json`` of ``myocal fit`` (its parameter set with the fitted shared muscle values:
  a calibration applied to new subjects).

To add a named set, add an entry to :data:`BUILTIN`.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from ..errors import InputError
from ..fileio import read_user_json
from ..muscle import hill
from .architecture import theoretical_leg
from .leg import Leg, load_leg

#: fit.json key of each Hill parameter whose key differs from its name (units in the name),
#: from the Hill model's record.
JSON_KEYS = {p.name: p.json_key for p in hill.PARAMETERS if p.json_key != p.name}

#: name -> function building the leg at its reference height
BUILTIN = {
    "published": load_leg,
    "theoretical": lambda: theoretical_leg(load_leg()),
}
BUILTIN_PARAMETER_SETS = tuple(BUILTIN)


def parameter_set(name_or_path: str) -> tuple[str, Leg]:
    """``(name, leg)`` of a built-in set, a leg TOML file or a fit.json."""
    if name_or_path in BUILTIN:
        return name_or_path, BUILTIN[name_or_path]()
    path = Path(name_or_path)
    if not path.is_file():
        raise InputError(path, f"no such parameter file; expected {' or '.join(BUILTIN)}, a leg TOML file or a "
                               "fit.json")
    if path.suffix.lower() == ".json":
        return path.stem, leg_from_fit(path)
    return path.stem, load_leg(path)


def leg_from_fit(path, _depth: int = 0) -> Leg:
    """The leg of a ``fit.json``: its parameter set with the fitted (shared) muscle values."""
    path = Path(path)
    doc = read_user_json(path, "fit.json")
    if not isinstance(doc, dict) or not isinstance(doc.get("muscles"), dict) or not isinstance(doc.get("model"), dict) \
            or not isinstance(doc["model"].get("parameter_set"), str) \
            or not all(isinstance(e, dict) for e in doc["muscles"].values()):
        raise InputError(path, "not a myocal fit.json (expected 'model' with 'parameter_set', and 'muscles' with a "
                               "table per muscle)")
    if doc.get("success") is not True:
        raise InputError(path, "the fit did not converge (success is not true); refusing to bake its parameters")
    if not doc["muscles"]:
        raise InputError(path, "no fitted muscles: 'muscles' is empty")
    if _depth > 8:
        raise InputError(path, "fit.json files name each other as parameter sets in a cycle")
    try:
        inner = doc["model"]["parameter_set"]
        # a fit of a calibration applied to new subjects names the calibration's fit.json
        _, leg = (inner, leg_from_fit(inner, _depth + 1)) if Path(inner).suffix.lower() == ".json" \
            else parameter_set(inner)
    except InputError as exc:
        raise InputError(path, f"model.parameter_set: {exc}") from None
    inverse = {v: k for k, v in JSON_KEYS.items()}
    per_parameter: dict[str, dict] = {}
    for muscle, entry in doc["muscles"].items():
        for key, value in entry.items():
            if key in ("published", "fitted", "fiber_length_at_data", "passive_force_max_fmax"):
                continue  # what the fit reports about the muscle, not its parameters
            name = inverse.get(key, key)
            if name not in hill.HILL_PARAMETERS:
                raise InputError(path, f"muscles.{muscle}: unknown parameter {key!r}")
            error = hill.MODEL.parameter(name).problem(value)
            if error is not None:
                raise InputError(path, f"muscles.{muscle}.{key}: {error}; refusing to bake it")
            per_parameter.setdefault(name, {})[muscle] = value
    try:
        baked = leg.with_muscle_parameters(**per_parameter)
    except KeyError as exc:
        raise InputError(path, str(exc.args[0])) from None
    return replace(baked, warnings=tuple(leg.warnings) + fit_warnings(path, doc) + _per_subject_warnings(path, doc),
                   options=_fitted_options(path, doc))


def _per_subject_warnings(path: Path, doc: dict) -> tuple:
    """A fit whose muscle parameters are per subject: its parameter set holds the shared ones only."""
    own = sorted({p.get("name") for p in doc.get("parameters") or () if isinstance(p, dict) and p.get("subject")
                  and p.get("muscle") and not p.get("effect")})
    if not own:
        return ()
    return ({"code": "per_subject_parameters_not_baked", "file": str(path), "message":
             f"the fit's per-subject {', '.join(own)} are not part of its parameter set: these parameters are the "
             "shared values and the start values of the per-subject ones, a muscle no subject of the fit has"},)


def strength_warnings(path) -> list[dict]:
    """A fit.json's per-subject strength scales are not part of its parameter set: what is evaluated at
    strength 1 (scaled to a height) has other forces than the fit's subjects."""
    if Path(str(path)).suffix.lower() != ".json" or not Path(str(path)).is_file():
        return []
    subjects = read_user_json(Path(path), "fit.json").get("subjects") or {}
    scales = [v.get("strength_scale") for v in subjects.values()
              if isinstance(v, dict) and isinstance(v.get("strength_scale"), (int, float))]
    if not scales or (min(scales) >= 0.99 and max(scales) <= 1.01):
        return []
    return [{"code": "strength_not_applied", "file": str(path), "message":
             f"the fit's per-subject strength scales ({min(scales):.2f}..{max(scales):.2f}) are not part of its "
             "parameter set: these use strength 1 (scaled to a height), so their forces and moments are not those "
             "of the fit's subjects"}]


def _fitted_options(path: Path, doc: dict):
    """The model options a fit.json's parameters were fitted with (its ``model`` table; None where it names
    neither; one of them missing or mistyped is an error)."""
    from .leg import ModelOptions
    from ..muscle.force_length import ForceLengthShape

    model = doc["model"]
    if "force_length" not in model and "parallel_elastic" not in model:
        return None  # a fit.json that does not say (written by hand, or by another tool): no options of its own
    if not isinstance(model.get("parallel_elastic"), bool):
        raise InputError(path, f"model.parallel_elastic must be true or false, not {model.get('parallel_elastic')!r}")
    try:
        return ModelOptions(ForceLengthShape(model.get("force_length")), model["parallel_elastic"])
    except ValueError:
        raise InputError(path, f"model.force_length {model.get('force_length')!r} is not a force-length shape") \
            from None


#: the warnings of a fit that travel with its parameters (a model no physiologist would accept)
TRAVELLING_WARNINGS = ("fiber_length_outside_range", "passive_force_above_range")


def fit_warnings(path: Path, doc: dict) -> tuple:
    """The operating-range warnings (:data:`TRAVELLING_WARNINGS`) of the fit.json ``doc`` at ``path``, each saying that it
    comes from that fit: whoever uses its parameters uses a model that carries force where no muscle can."""
    out = []
    for w in doc.get("warnings") or ():
        if isinstance(w, dict) and w.get("code") in TRAVELLING_WARNINGS and isinstance(w.get("message"), str):
            out.append({"code": w["code"], "file": str(path), "muscle": w.get("muscle"),
                        "message": f"these parameters come from a fit that extrapolates: {w['message']}"})
    return tuple(out)




__all__ = ["BUILTIN", "BUILTIN_PARAMETER_SETS", "parameter_set", "leg_from_fit", "fit_warnings", "strength_warnings",
           "JSON_KEYS"]

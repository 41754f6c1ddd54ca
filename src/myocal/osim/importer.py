"""An OpenSim model's muscles as a leg parameter file: ``myocal osim import``.

For each leg muscle, one or more OpenSim muscles (``vasti=vasint_r,vaslat_r,vasmed_r``); their
paths are sampled by OpenSim (in a subprocess) on a 7 x 7 x 7 grid of the hip, knee and ankle
coordinates over myocal's data ranges within the model's coordinate ranges, the other
coordinates at their defaults.  A group's Fmax is the sum of its members'; its length, moment
arms, optimal fibre length, SEE slack length, pennation and maximal contraction velocity are
Fmax-weighted means; its curves are the Fmax-weighted means of the members' curves.

By default the path is gait2d's (constant moment arms, ``Lm = L0 - r . q``): ``L0`` and ``r`` are
the least-squares line through the sampled lengths.  With ``path_order`` N > 1 it is an anatomical
path: the least-squares polynomial of total degree N in the coordinates the muscle spans, whose
derivatives are the moment arms.  The report (``LEG.import.json``) states what either loses: the
length error and the largest moment-arm error against the sampled ones.
The curve parameters are least-squares fits: the Gaussian width ``W`` to the class's active
force--length curve where it is above 0.05; PEE slack and stiffness to its passive curve up to
1.5 Fmax; the SEE strain at Fmax where its tendon curve reaches 1.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from ..body.leg import JOINTS, Leg, Muscle, MusclePath, leg_toml
from ..body.parameter_sets import parameter_set
from ..errors import InputError
from ..fileio import atomic_write_json, atomic_write_text
from ..muscle.hill import HillParameters
from . import run
from .export import COORDINATE_RANGES_DEG

DEFAULT_COORDINATES = {"hip": "hip_flexion_r", "knee": "knee_angle_r", "ankle": "ankle_angle_r"}
GRID = 7
#: moment arms below this everywhere on the grid are taken as "does not span the joint", m (OpenSim's
#: wrapping surfaces give muscles sub-millimetre arms about joints they do not cross, e.g. 0.7 mm for the
#: gastrocnemius about the hip in LaiUhlrich2022; fitted, they would make it a hip agonist)
NOT_SPANNED_M = 1e-3


def parse_groups(items, leg_names) -> dict:
    """``NAME=OSIM[,OSIM...]`` items -> {leg muscle: [OpenSim muscles]} (checked)."""
    groups = {}
    for item in items:
        name, sep, members = item.partition("=")
        members = [m.strip() for m in members.split(",") if m.strip()]
        if not sep or not members:
            raise InputError("--muscles", f"{item!r}: expected NAME=OSIM_NAME[,OSIM_NAME...]")
        if name not in leg_names:
            raise InputError("--muscles", f"{name!r} is not a leg muscle; expected one of {', '.join(leg_names)}")
        if name in groups:
            raise InputError("--muscles", f"{name} is given twice")
        groups[name] = members
    taken = [m for ms in groups.values() for m in ms]
    twice = sorted({m for m in taken if taken.count(m) > 1})
    if twice:
        raise InputError("--muscles", f"OpenSim muscle(s) {', '.join(twice)} assigned to two leg muscles")
    return groups


def parse_coordinates(items) -> dict:
    """``JOINT=NAME`` or ``JOINT=-NAME`` (the model's coordinate is minus myocal's angle) -> {joint: (name, sign)}."""
    out = {j: (n, 1.0) for j, n in DEFAULT_COORDINATES.items()}
    for item in items or ():
        joint, sep, name = item.partition("=")
        if not sep or joint not in JOINTS or not name.strip("-"):
            raise InputError("--coordinates", f"{item!r}: expected hip=NAME, knee=NAME or ankle=NAME (a leading - "
                                              "if the model's coordinate is minus myocal's flexion/dorsiflexion)")
        out[joint] = (name.lstrip("-"), -1.0 if name.startswith("-") else 1.0)
    names = [n for n, _ in out.values()]
    if len(set(names)) != len(names):
        raise InputError("--coordinates", f"one coordinate for two joints ({', '.join(f'{j}={n}' for j, (n, _) in out.items())})")
    return out


def _grid(ranges_rad) -> np.ndarray:
    axes = []
    for (lo, hi), (mlo, mhi) in zip(ranges_rad, COORDINATE_RANGES_DEG):
        a, b = max(lo, math.radians(mlo)), min(hi, math.radians(mhi))
        if not a < b:
            raise InputError("--coordinates", "a coordinate's range does not overlap myocal's data range")
        axes.append(np.linspace(a, b, GRID))
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _fit_width(lengths, active) -> tuple[float, float]:
    from scipy.optimize import minimize_scalar  # noqa: PLC0415

    use = active > 0.05
    x, y = lengths[use], active[use]
    res = minimize_scalar(lambda w: float(np.sum((np.exp(-((x - 1) / w) ** 2) - y) ** 2)), bounds=(0.1, 4.0),
                          method="bounded", options={"xatol": 1e-8})
    return float(res.x), float(np.max(np.abs(np.exp(-((x - 1) / res.x) ** 2) - y)))


def _fit_pee(lengths, passive) -> tuple[float, float, float]:
    from scipy.optimize import least_squares  # noqa: PLC0415

    use = passive < 1.5
    x, y = lengths[use], passive[use]

    def residual(v):
        return v[1] * np.maximum(x - v[0], 0.0) ** 2 - y

    fit = least_squares(residual, [1.0, 4.0], bounds=([0.5, 0.0], [3.0, 1000.0]))
    return float(fit.x[0]), float(fit.x[1]), float(np.max(np.abs(residual(fit.x))))


def _monomials(order: int, spanned) -> list[tuple[int, int, int]]:
    """Exponents of every monomial of total degree <= ``order`` in the spanned coordinates."""
    out = []
    for i in range(order + 1):
        for j in range(order + 1 - i):
            for k in range(order + 1 - i - j):
                e = (i, j, k)
                if all(spanned[a] or e[a] == 0 for a in range(3)):
                    out.append(e)
    return out


def _fit_polynomial(postures, length, spanned, order: int) -> MusclePath:
    """The least-squares polynomial path of total degree ``order`` over the spanned coordinates."""
    exps = _monomials(order, spanned)
    design = np.column_stack([postures[:, 0] ** i * postures[:, 1] ** j * postures[:, 2] ** k for i, j, k in exps])
    coef, *_ = np.linalg.lstsq(design, length, rcond=None)
    return MusclePath.from_polynomial((i, j, k, c) for (i, j, k), c in zip(exps, coef))


def import_model(model, groups: dict, coordinates: dict, out, height_m: float, base: str = "published",
                 command: str = "", path_order: int = 1, paths_only: bool = False) -> dict:
    """Write the leg TOML ``out`` from the OpenSim ``model``'s muscles and ``out``'s ``.import.json`` report."""
    model, out = Path(model), Path(out)
    if not model.is_file():
        raise InputError(model, "no such OpenSim model file")
    report = out.with_suffix(".import.json")
    if out.suffix.lower() != ".toml":
        raise InputError(out, "--out names the leg TOML file to write (ending in .toml)")
    for target in (out, report):
        if target.is_dir() or not target.parent.is_dir():
            raise InputError(target, "must be a file in an existing folder")
        if target.resolve() in (model.resolve(), Path(base).resolve()):
            raise InputError(target, "would overwrite an input of the import")
    if out.exists() and not out.read_text(encoding="utf-8", errors="replace").startswith("# Written by myocal"):
        raise InputError(out, "exists and was not written by myocal; refusing to overwrite it")
    if report.exists() and '"written_by": "myocal osim import"' not in report.read_text(encoding="utf-8", errors="replace"):
        raise InputError(report, "exists and was not written by `myocal osim import`; refusing to overwrite it")
    if not 0.5 <= height_m <= 2.5:
        raise InputError("--height-m", f"{height_m} m is outside 0.5..2.5 m")
    _, leg = parameter_set(base)
    leg = leg.scaled_to_height(height_m)
    names = [c[0] for c in (coordinates[j] for j in JOINTS)]
    signs = np.array([coordinates[j][1] for j in JOINTS])
    members = [m for ms in groups.values() for m in ms]
    probe = run("sample", {"model": str(model.resolve()), "muscles": members, "coordinates": names, "values": []})
    ranges = [sorted((s * lo, s * hi)) for s, (lo, hi) in zip(signs, probe["coordinate_ranges_rad"])]
    postures = _grid(ranges)  # myocal angles
    lengths_n = np.linspace(0.3, 2.0, 171)
    strains = np.linspace(0.0, 0.2, 401)
    sample = run("sample", {"model": str(model.resolve()), "muscles": members, "coordinates": names,
                            "values": (postures * signs).tolist(),
                            "curves": {"lengths": lengths_n.tolist(), "strains": strains.tolist()}})
    report_muscles, muscles = [], list(leg.muscles)
    for name, ms in groups.items():
        props = [sample["properties"][m] for m in ms]
        fmax = np.array([p["max_isometric_force"] for p in props])
        w = fmax / fmax.sum()
        length = sum(wk * np.array(sample["samples"][m]["length_m"]) for wk, m in zip(w, ms))
        arms = sum(wk * np.array(sample["samples"][m]["moment_arm_m"]) for wk, m in zip(w, ms)) * signs[None, :]
        spanned = np.max(np.abs(arms), axis=0) > NOT_SPANNED_M
        if not spanned.any():
            raise InputError("--muscles", f"{name}={','.join(ms)} spans none of the coordinates "
                                          f"{', '.join(names)} (moment arms below {NOT_SPANNED_M} m everywhere)")
        path = _fit_polynomial(postures, length, spanned, path_order)
        if path_order == 1:  # gait2d's constant-arm path: the line's L0 and r
            path = MusclePath(path.muscle_tendon_length_neutral, path.moment_arms)
        error = path.length(postures) - length
        arm_error = path.arms(postures) - arms
        mean = lambda key: float(sum(wk * p[key] for wk, p in zip(w, props)))  # noqa: E731
        curve = {k: sum(wk * np.array(sample["curves"][m][k]) for wk, m in zip(w, ms)) for k in
                 ("active", "passive", "tendon")}
        width, width_error = _fit_width(lengths_n, curve["active"])
        pee_slack, pee_k, pee_error = _fit_pee(lengths_n, curve["passive"])
        tendon = np.maximum.accumulate(curve["tendon"])
        umax = float(np.interp(1.0, tendon, strains)) if tendon[-1] >= 1.0 else None
        i = leg.index(name)
        old = muscles[i].parameters
        act = [p.get("activation_time_constant") for p in props]
        deact = [p.get("deactivation_time_constant") for p in props]
        params = HillParameters(**{**old.as_dict(),
                                   "max_isometric_force": float(fmax.sum()),
                                   "optimal_fiber_length": mean("optimal_fiber_length"),
                                   "tendon_slack_length": mean("tendon_slack_length"),
                                   "optimal_pennation_angle": mean("pennation_angle_at_optimal"),
                                   "max_contraction_velocity": mean("max_contraction_velocity"),
                                   "fiber_width": width, "pee_slack_length": pee_slack, "pee_stiffness": pee_k,
                                   **({"tendon_strain_at_max_force": umax} if umax else {}),
                                   **({"activation_time": float(np.mean(act))} if None not in act else {}),
                                   **({"deactivation_time": float(np.mean(deact))} if None not in deact else {})})
        # paths only: the base set's muscles (e.g. the theoretical model of a fit) on the model's anatomy
        muscles[i] = Muscle(name, old if paths_only else params, path)
        report_muscles.append({
            "muscle": name, "opensim_muscles": ms, "classes": sorted({p["class"] for p in props}),
            "fmax_weights": w.tolist(),
            "path": {"kind": f"polynomial of degree {path_order}" if path_order > 1 else "constant moment arms",
                     "muscle_tendon_length_neutral_m": path.muscle_tendon_length_neutral,
                     "moment_arms_m": dict(zip(JOINTS, path.moment_arms)),
                     "polynomial_terms": None if path.polynomial is None else [list(t) for t in path.polynomial],
                     "length_fit_max_abs_m": float(np.max(np.abs(error))),
                     "length_fit_rms_m": float(np.sqrt(np.mean(error ** 2))),
                     "sampled_moment_arm_range_m": {j: [float(arms[:, k].min()), float(arms[:, k].max())]
                                                    for k, j in enumerate(JOINTS)},
                     "moment_arm_max_abs_error_m": {j: float(np.max(np.abs(arm_error[:, k])))
                                                    for k, j in enumerate(JOINTS)}},
            "curves": {"fiber_width": width, "fiber_width_fit_max_abs_Fmax": width_error,
                       "pee_slack_length": pee_slack, "pee_stiffness": pee_k, "pee_fit_max_abs_Fmax": pee_error,
                       "tendon_strain_at_max_force": umax}})
    imported = Leg(out.stem, tuple(muscles), height_m, height_m,
                   f"imported from {model.name} by myocal osim import")
    digest = hashlib.sha256(model.read_bytes()).hexdigest()
    source = (f"Written by myocal osim import from {model.name} (sha256 {digest[:16]})"
              + (f"; paths only (degree {path_order}), muscle parameters of {base}" if paths_only else "")
              + "; muscles "
              + "; ".join(f"{k}={','.join(v)}" for k, v in groups.items())
              + (f"; not imported (from {base}): " + ", ".join(m.name for m in leg.muscles if m.name not in groups)
                 if len(groups) < len(leg.muscles) else ""))
    record = {"command": command, "model": str(model), "model_sha256": digest, "height_m": height_m,
              "coordinates": {j: {"name": coordinates[j][0], "sign": coordinates[j][1]} for j in JOINTS},
              "grid": {"points": int(len(postures)), "per_coordinate": GRID,
                       "ranges_deg": [[math.degrees(a) for a in r] for r in
                                      [(postures[:, k].min(), postures[:, k].max()) for k in range(3)]]},
              "muscles": report_muscles, "not_imported": [m.name for m in leg.muscles if m.name not in groups],
              "base": base,
              "path_order": path_order, "paths_only": paths_only,
              "note": "moment_arm_max_abs_error_m: what the leg's path (constant moment arms, or the polynomial of "
                      "path_order) cannot follow of the sampled moment arms"}
    # the report first: a leg file is only ever there with the report that describes it
    atomic_write_json(report, {"written_by": "myocal osim import", **record})
    atomic_write_text(out, leg_toml(imported, source))
    return record


__all__ = ["import_model", "parse_groups", "parse_coordinates", "DEFAULT_COORDINATES"]

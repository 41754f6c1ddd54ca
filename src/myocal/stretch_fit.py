"""Calibration of the Hill and DM models through the simulation of stretch trials (Ipopt).

Multiple shooting: each trial's time grid (step :data:`FIT_STEP`) is cut into segments;
the state at the start of every segment is a decision variable, each segment is
integrated by the backward-Euler stepper of :mod:`myocal.stretch` (chained with
``mapaccum``), and continuity between segments is an equality constraint.  The
first node of a trial must be at rest (no activation; equilibrium of the
passive elements).  The objective is the mean squared force error of each trial
relative to its peak force.  Derivatives are exact (CasADi differentiates through
the Newton solves by the implicit function theorem); the Hessian is approximated by
L-BFGS, since second derivatives through thousands of implicit steps cost more than
they save here.  The absolute muscle--tendon length at the short position is a
parameter of the fit.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import InputError
from .fileio import atomic_write_json, atomic_write_text
from .muscle.crossbridge import DM_PARAMETERS, DMParameters, dm_rates
from .muscle.force_length import ForceLengthShape
from .muscle.hill import HILL_PARAMETERS, HillParameters
from .stretch import Trial, dm_stepper, hill_stepper, simulate_dm, simulate_hill

FIT_STEP = 0.005
SEGMENT_STEPS = 100
HESSIAN = "limited-memory"

#: free parameters of each model: nominal, lower, upper (SI)
HILL_FREE = {
    "max_isometric_force": (22.0, 5.0, 100.0),
    "optimal_fiber_length": (0.038, 0.02, 0.07),
    "fiber_width": (0.6, 0.2, 2.5),
    "tendon_slack_length": (0.06, 0.02, 0.15),
    "pee_slack_length": (1.1, 0.7, 1.8),
    "pee_stiffness": (2.0, 0.05, 50.0),
    "max_contraction_velocity": (8.0, 1.0, 25.0),
    "eccentric_force_max": (1.5, 1.05, 2.5),
    "activation_time": (0.03, 0.005, 0.2),
    "deactivation_time": (0.06, 0.01, 0.4),
}
DM_FREE = {
    "max_isometric_force": (22.0, 5.0, 100.0),
    "f1": (30.0, 2.0, 300.0),
    "g1": (8.0, 0.5, 100.0),
    "g2": (170.0, 5.0, 2000.0),
    "g3": (30.0, 0.5, 500.0),
    "tendon_slack_length": (0.06, 0.02, 0.15),
    "pee_slack_length": (1.1, 0.7, 1.8),
    "pee_stiffness": (2.0, 0.05, 50.0),
    "activation_time": (0.03, 0.002, 0.2),
    "deactivation_time": (0.06, 0.005, 0.4),
}


@dataclass
class StretchModel:
    kind: str  #: "hill" or "dm"
    parameters: dict  #: all model parameters (physical)
    short_length_m: float
    effect: str | None = None

    def simulate(self, trial: Trial, step=None) -> np.ndarray:
        kw = {} if step is None else {"step": step}
        if self.kind == "hill":
            return simulate_hill(trial, HillParameters(**self.parameters), self.short_length_m, **kw)
        return simulate_dm(trial, DMParameters(**self.parameters), self.short_length_m, **kw)

    def to_json(self) -> dict:
        return {"model": self.kind, "effect": self.effect, "short_length_m": self.short_length_m,
                "parameters": self.parameters}

    @classmethod
    def from_json(cls, path) -> "StretchModel":
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(path, f"cannot read parameters: {exc}") from None
        if doc.get("model") not in ("hill", "dm") or "parameters" not in doc:
            raise InputError(path, "not a myocal stretch params.json (expected 'model' hill|dm and 'parameters')")
        return cls(doc["model"], doc["parameters"], float(doc["short_length_m"]), doc.get("effect"))


def _phases(trial: Trial) -> dict:
    """Masks of the trial's phases: before, during and after the stretch, after deactivation."""
    t = trial.time_s
    dl = np.convolve(trial.length_change_m, np.ones(9) / 9, mode="valid")
    dl = np.concatenate([np.full(4, dl[0]), dl, np.full(4, dl[-1])])
    first, last = float(np.median(dl[:20])), float(np.median(dl[-20:]))
    if abs(last - first) > 1e-3:  # a stretch (or release) of more than 1 mm
        sign = np.sign(last - first)
        start = t[np.argmax(sign * (dl - first) > 2e-4)]
        end = t[np.argmax(sign * (dl - last) > -2e-4)]
    else:
        start = end = np.inf
    active = (t >= trial.stim_on_s) & (t < trial.stim_off_s)
    return {"before_stretch": active & (t < start), "during_stretch": active & (t >= start) & (t <= end),
            "after_stretch": active & (t > end), "after_deactivation": t >= trial.stim_off_s + 0.2}


def errors(trial: Trial, force: np.ndarray) -> dict:
    err = force - trial.force_N
    peak = float(np.max(trial.force_N))
    out = {"rms_N": float(np.sqrt(np.mean(err**2))), "rms_percent_of_peak": float(100 * np.sqrt(np.mean(err**2)) / peak),
           "peak_measured_N": peak, "peak_model_N": float(np.max(force)), "phases": {}}
    for name, mask in _phases(trial).items():
        if mask.any():
            out["phases"][name] = float(np.sqrt(np.mean(err[mask] ** 2)))
    return out


def fit(kind: str, trials: list[Trial], start: StretchModel | None = None, max_iter: int = 300,
        verbose: bool = False, step: float = FIT_STEP, free_names=None) -> tuple[StretchModel, dict]:
    """Calibrate ``kind`` ("hill" or "dm") on ``trials`` by multiple shooting; returns the model and stats.

    ``free_names`` restricts the free parameters (default: all of :data:`HILL_FREE` / :data:`DM_FREE`;
    the tendon slack length is always free, the short position being expressed relative to it).
    """
    t0 = time.perf_counter()
    free = HILL_FREE if kind == "hill" else DM_FREE
    if free_names is not None:
        unknown = [n for n in free_names if n not in free]
        if unknown:
            raise InputError("--free", f"unknown {kind} parameter(s) {', '.join(unknown)}; expected some of "
                                       f"{', '.join(free)}")
        free = {n: free[n] for n in free if n in set(free_names) | {"tendon_slack_length"}}
    names = list(free)
    defaults = (HillParameters(22.0, 0.038, 0.6, 0.06) if kind == "hill" else DMParameters()).as_dict()
    base = dict(defaults)
    for n in names:
        base[n] = free[n][0]
    if start is not None:
        base.update(start.parameters)
        short0 = start.short_length_m
    else:
        short0 = base["tendon_slack_length"] * 1.02 + base["optimal_fiber_length"] * 0.95
    order = HILL_PARAMETERS if kind == "hill" else DM_PARAMETERS
    nz = len(names) + 1
    z = ca.MX.sym("z", nz)
    # The last variable is the length of the muscle (not tendon) part at the short position,
    # short_length - tendon_slack_length: the absolute short length and the SEE slack length
    # are otherwise almost perfectly correlated (only the tendon's stiffness tells them apart).
    belly0 = short0 - base["tendon_slack_length"]
    scale = np.array([abs(base[n]) for n in names] + [belly0])
    theta = z * scale
    pvec = ca.vertcat(*[theta[names.index(n)] if n in names else base[n] for n in order])
    slack_expr = theta[names.index("tendon_slack_length")]
    short = theta[-1] + slack_expr
    stepper = hill_stepper(ForceLengthShape.GAUSSIAN, step) if kind == "hill" else dm_stepper(step)
    nx = 2 if kind == "hill" else 5
    seg = stepper.mapaccum(SEGMENT_STEPS)

    w, lbw, ubw, w0, g, J = [z], [], [], [], [], 0
    for n in names:
        lbw.append(free[n][1] / abs(base[n]))
        ubw.append(free[n][2] / abs(base[n]))
        w0.append(1.0)
    lbw.append(0.2 * belly0 / belly0)
    ubw.append(5.0)
    w0.append(1.0)
    start_model = StretchModel(kind, {n: base[n] for n in order}, short0)
    for trial in trials:
        tg = np.arange(trial.time_s[0], trial.time_s[-1] + 1e-12, step)
        n_seg = int(np.ceil((tg.size - 1) / SEGMENT_STEPS))
        n_steps = n_seg * SEGMENT_STEPS
        tg = trial.time_s[0] + step * np.arange(n_steps + 1)
        dl = np.interp(tg, trial.time_s, trial.length_change_m)
        stim = trial.stimulation(tg)
        measured = np.interp(tg, trial.time_s, trial.force_N)
        peak = float(np.max(trial.force_N))
        # initial guess of the nodes from a forward simulation at the start parameters
        guess = _forward_states(kind, start_model, tg, dl, stim, step)
        X = [ca.MX.sym(f"x_{trial.name}_{k}", nx) for k in range(n_seg + 1)]
        for k in range(n_seg + 1):
            w.append(X[k])
            lo, hi = ([-0.1, 0.0], [1.2, 3.0]) if kind == "hill" else ([-0.1, -1, -1, -1, 0.001], [1.2, 2, 2, 2, 0.3])
            lbw += lo
            ubw += hi
            w0 += list(guess[:, k * SEGMENT_STEPS])
        # the first node at rest: activation zero, passive equilibrium
        g.append(X[0][0])
        if kind == "hill":
            from .muscle import hill as hill_module

            iso = hill_module.isometric_function(ForceLengthShape.GAUSSIAN, True)
            g.append(iso(X[0][1], 0.0, short + dl[0], pvec)[0])
        else:
            g.append(X[0][1:4])
            rates, _ = dm_rates(X[0], 0.0, short + dl[0], 0.0, pvec)
            g.append(rates[4])
        errs = []
        for k in range(n_seg):
            sl = slice(k * SEGMENT_STEPS + 1, (k + 1) * SEGMENT_STEPS + 1)
            lm_in = (short + ca.DM(dl[sl]).T)
            if kind == "hill":
                xs, forces = seg(X[k], ca.DM(stim[sl]).T, lm_in, pvec)
            else:
                vmt = np.gradient(dl, tg)[sl]
                xs, forces = seg(X[k], ca.DM(stim[sl]).T, lm_in, ca.DM(vmt).T, pvec)
            g.append(xs[:, -1] - X[k + 1])
            errs.append((forces - ca.DM(measured[sl]).T) / peak)
        e = ca.horzcat(*errs)
        J = J + ca.sumsqr(e) / e.numel()
    nlp = {"x": ca.vertcat(*w), "f": J, "g": ca.vertcat(*g)}
    opts = {"ipopt": {"hessian_approximation": HESSIAN, "max_iter": max_iter, "tol": 1e-6,
                      "acceptable_tol": 1e-4, "acceptable_iter": 5,
                      "print_level": 5 if verbose else 0, "sb": "yes"}, "print_time": False}
    solver = ca.nlpsol("stretch_fit", "ipopt", nlp, opts)
    sol = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=0, ubg=0)
    stats = solver.stats()
    zsol = np.asarray(sol["x"]).ravel()[:nz] * scale
    params = dict(start_model.parameters)
    for i, n in enumerate(names):
        params[n] = float(zsol[i])
    model = StretchModel(kind, params, float(zsol[-1] + params["tendon_slack_length"]))
    info = {"status": stats["return_status"], "success": stats["return_status"] in ("Solve_Succeeded",
            "Solved_To_Acceptable_Level"), "iterations": stats["iter_count"], "cost": float(sol["f"]),
            "wall_time_s": time.perf_counter() - t0, "free": names + ["short_length_m"],
            "hessian": "limited-memory (L-BFGS); exact first derivatives"}
    return model, info


def _forward_states(kind, model: StretchModel, tg, dl, stim, step):
    """States along the grid from a forward simulation (initial guess of the shooting nodes)."""
    from .equilibrium import solve_isometric
    from .muscle import hill as hill_module
    from .stretch import _dm_rest_length

    if kind == "hill":
        p = HillParameters(**model.parameters).to_vector()
        eq = solve_isometric(hill_module.isometric_function(), [0.0], [model.short_length_m + dl[0]], p)
        x0 = np.array([0.0, eq.fiber_length[0]])
        xs, _ = hill_stepper(ForceLengthShape.GAUSSIAN, step).mapaccum(tg.size - 1)(
            x0, stim[None, 1:], model.short_length_m + dl[None, 1:], p)
    else:
        params = DMParameters(**model.parameters)
        x0 = np.array([0, 0, 0, 0, _dm_rest_length(params, model.short_length_m + dl[0])])
        vmt = np.gradient(dl, tg)
        xs, _ = dm_stepper(step).mapaccum(tg.size - 1)(x0, stim[None, 1:], model.short_length_m + dl[None, 1:],
                                                       vmt[None, 1:], params.to_vector())
    return np.hstack([x0[:, None], np.asarray(xs)])


def write_fit(out: Path, model: StretchModel, info: dict, trials: list[Trial]) -> dict:
    from . import plots

    out.mkdir(parents=True, exist_ok=True)
    per_trial = {}
    curves = []
    for trial in trials:
        force = model.simulate(trial)
        per_trial[trial.name] = errors(trial, force)
        curves.append((trial, force))
    doc = {**model.to_json(), "fit": info, "trials": {t.name: str(t.path) for t in trials}, "errors": per_trial}
    atomic_write_json(out / "params.json", doc)
    plots.stretch_trials(out / "trials.png", [(t.name, t.time_s, t.force_N, {model.kind: f}) for t, f in curves])
    lines = [f"# Stretch fit: {model.kind} model", "", f"Ipopt: {info['status']}, {info['iterations']} iterations, "
             f"{info['wall_time_s']:.1f} s ({info['hessian']}).", "", "| trial | RMS (N) | % of peak | before | during | "
             "after stretch | after deactivation | peak measured | peak model |", "|---|---|---|---|---|---|---|---|---|"]
    for name, e in per_trial.items():
        ph = e["phases"]
        lines.append(f"| {name} | {e['rms_N']:.2f} | {e['rms_percent_of_peak']:.1f} | "
                     + " | ".join(f"{ph.get(k, float('nan')):.2f}" for k in ("before_stretch", "during_stretch",
                                                                            "after_stretch", "after_deactivation"))
                     + f" | {e['peak_measured_N']:.2f} | {e['peak_model_N']:.2f} |")
    lines += ["", "![trials](trials.png)", "", "Parameters: " + ", ".join(f"{k} = {v:.4g}" for k, v in model.parameters.items()),
              f"short_length_m = {model.short_length_m:.4g}"]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    return doc


__all__ = ["fit", "StretchModel", "errors", "write_fit"]

"""Calibration of the stretch models through the simulation of trials: one Ipopt NLP.

Direct collocation with the integrator's own equations: every trial's states on the
simulation grid (step :data:`myocal.stretch.STEP`) are decision variables, and the
backward-Euler equations ``f(x_k, (x_k - x_{k-1})/h, u_k, p; L_mt,k) = 0`` of
:func:`myocal.stretch.backward_euler_residual` are equality constraints (the ODE rows
scaled by ``h``), as is the resting state at the first node.  The objective is each
trial's mean squared force error at its recorded samples (the grid force interpolated
linearly, as the simulator reports it) relative to its peak force, summed over trials.  The
model parameters and the absolute length of the short position are the remaining
variables (scaled by their start values).  Derivatives are exact, including the Hessian of
the Lagrangian (CasADi).  Because the constraints are exactly the simulator's steps, the
calibrated model simulates (:func:`myocal.stretch.simulate`) the trajectory that was fitted;
:func:`fit` checks this and reports the largest difference.

The short length is parametrised as its muscle part, ``L_short - SEE slack``: the absolute
length and the tendon slack length are otherwise almost perfectly correlated (only the
tendon's stiffness tells them apart).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import ConvergenceError, InputError
from .fileio import atomic_write_json, atomic_write_text
from .muscle.crossbridge import DMParameters
from .muscle.hill import HillParameters
from .stretch import STEP, Trial, backward_euler_residual, dynamics, simulate, simulation_grid

#: Free parameters of each model: start value, lower and upper bound (SI; lengths of the
#: PEE in Lceopt / lm0).  Start values: cat soleus Lceopt / lm0 38 mm (Scott & Loeb 1995),
#: Fmax near the recorded isometric force (~22 N at the short length, Herzog & Leonard
#: 2002), the Hill defaults of gait2dc (Vmax, gmax) and the DM rates of crossbridge.md.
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
#: the titin-like element's parameters (myocal.muscle.titin)
TITIN_FREE = {
    "titin_stiffness": (0.5, 0.0, 20.0),
    "titin_release_time": (2.0, 0.05, 50.0),
}
DM_FREE = {
    "max_isometric_force": (22.0, 5.0, 100.0),
    "optimal_fiber_length": (0.038, 0.02, 0.07),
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


def free_parameters(kind: str, effect: str | None = None) -> dict:
    """Default free parameters of a model (with its effect): name -> (start, lower, upper)."""
    if kind == "hill":
        return {**HILL_FREE, **(TITIN_FREE if effect == "titin" else {})}
    return dict(DM_FREE)


def default_parameters(kind: str, effect: str | None = None) -> dict:
    """All parameters of a model at their start values (free ones from :func:`free_parameters`)."""
    if kind == "hill":
        base = HillParameters(22.0, 0.038, 0.6, 0.06).as_dict()
    else:
        base = DMParameters().as_dict()
    for name, (start, _, _) in free_parameters(kind, effect).items():
        base[name] = start
    return base


@dataclass
class StretchModel:
    kind: str  #: "hill" or "dm"
    parameters: dict  #: all model parameters (physical, SI)
    short_length_m: float  #: absolute muscle--tendon length at the short position
    effect: str | None = None  #: declared history effect (e.g. "titin")
    step_s: float = STEP  #: integration step the model was calibrated with

    @property
    def dynamics(self):
        return dynamics(self.kind, self.effect)

    def vector(self) -> np.ndarray:
        return self.dynamics.parameter_vector(self.parameters)

    def simulate(self, trial: Trial, states: bool = False):
        """Force (N) at the trial's time points (see :func:`myocal.stretch.simulate`)."""
        return simulate(self.dynamics, self.vector(), trial, self.short_length_m, self.step_s, states)

    def to_json(self) -> dict:
        return {"model": self.kind, "effect": self.effect, "short_length_m": self.short_length_m,
                "step_s": self.step_s, "parameters": self.parameters}

    @classmethod
    def from_json(cls, path) -> "StretchModel":
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(path, f"cannot read parameters: {exc}") from None
        if not isinstance(doc, dict) or doc.get("model") not in ("hill", "dm") or "parameters" not in doc \
                or "short_length_m" not in doc:
            raise InputError(path, "not a myocal stretch params.json (expected 'model' hill|dm, 'parameters' "
                                   "and 'short_length_m')")
        model = cls(doc["model"], dict(doc["parameters"]), float(doc["short_length_m"]), doc.get("effect"),
                    float(doc.get("step_s", STEP)))
        try:
            model.vector()
        except InputError as exc:
            raise InputError(path, exc.message) from None
        return model


def trial_phases(trial: Trial) -> dict:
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
    """RMS error of a simulated force (N, at the trial's time points): overall, per phase, and the peaks.

    ``stretch_peak``: the largest force from the start of the stretch to 0.5 s after its end
    (the force transient of Fig. 2 in the seed paper), measured and model, with its time.
    """
    err = force - trial.force_N
    peak = float(np.max(trial.force_N))
    out = {"rms_N": float(np.sqrt(np.mean(err**2))), "rms_percent_of_peak": float(100 * np.sqrt(np.mean(err**2)) / peak),
           "peak_measured_N": peak, "peak_model_N": float(np.max(force)), "phases": {}}
    masks = trial_phases(trial)
    for name, mask in masks.items():
        if mask.any():
            out["phases"][name] = float(np.sqrt(np.mean(err[mask] ** 2)))
    if masks["during_stretch"].any():
        t = trial.time_s
        end = t[masks["during_stretch"]][-1]
        window = np.flatnonzero(masks["during_stretch"] | (masks["after_stretch"] & (t <= end + 0.5)))
        i_meas, i_model = window[np.argmax(trial.force_N[window])], window[np.argmax(force[window])]
        out["stretch_peak"] = {"measured_N": float(trial.force_N[i_meas]), "measured_time_s": float(t[i_meas]),
                               "model_N": float(force[i_model]), "model_time_s": float(t[i_model])}
    return out


def pooled_errors(pairs) -> dict:
    """RMS over all samples of several trials (``pairs`` = [(trial, force)]), in N and % of the mean peak."""
    sq = np.concatenate([(force - trial.force_N) ** 2 for trial, force in pairs])
    mean_peak = float(np.mean([np.max(trial.force_N) for trial, _ in pairs]))
    rms = float(np.sqrt(np.mean(sq)))
    return {"rms_N": rms, "rms_percent_of_peak": 100 * rms / mean_peak, "trials": len(pairs)}


def _interpolation(grid, times):
    """Indices ``j`` and weights ``w`` with ``value(t) = (1 - w) v[j] + w v[j + 1]`` (``np.interp``'s clamping)."""
    j = np.clip(np.searchsorted(grid, times, side="right") - 1, 0, grid.size - 2)
    weight = np.clip((times - grid[j]) / (grid[j + 1] - grid[j]), 0.0, 1.0)
    return j, weight


def fit(kind: str, trials: list[Trial], effect: str | None = None, start: StretchModel | None = None,
        max_iter: int = 500, verbose: bool = False, step: float = STEP, free_names=None) -> tuple[StretchModel, dict]:
    """Calibrate ``kind`` ("hill" or "dm", with an optional ``effect``) on ``trials``.

    ``free_names`` restricts the free parameters (default all of :func:`free_parameters`; the
    tendon slack length is always free, the short position being expressed relative to it).
    Returns the model and a record (Ipopt status, iterations, cost, time, the check that the
    simulator reproduces the fitted forces).  The caller must not use a model whose record
    says ``success: False``.
    """
    t0 = time.perf_counter()
    model_dyn = dynamics(kind, effect)
    free = free_parameters(kind, effect)
    if free_names is not None:
        unknown = [n for n in free_names if n not in free]
        if unknown:
            raise InputError("--free", f"unknown {kind} parameter(s) {', '.join(unknown)}; expected some of "
                                       f"{', '.join(free)}")
        free = {n: free[n] for n in free if n in set(free_names) | {"tendon_slack_length"}}
    names = list(free)
    base = default_parameters(kind, effect)
    if start is not None:
        base.update(start.parameters)
        short0 = start.short_length_m
    else:
        short0 = base["tendon_slack_length"] * 1.02 + base["optimal_fiber_length"] * 0.95
    order = model_dyn.parameter_names
    belly0 = short0 - base["tendon_slack_length"]
    scale = np.array([abs(base[n]) if base[n] != 0 else 1.0 for n in names] + [belly0])
    z = ca.MX.sym("z", len(names) + 1)
    theta = z * scale
    pvec = ca.vertcat(*[theta[names.index(n)] if n in names else base[n] for n in order])
    short = theta[-1] + theta[names.index("tendon_slack_length")]
    w, lbw, ubw, w0 = [z], [free[n][1] / s for n, s in zip(names, scale)] + [0.2], \
        [free[n][2] / s for n, s in zip(names, scale)] + [5.0], [base[n] / s for n, s in zip(names, scale)] + [1.0]
    start_model = StretchModel(kind, {n: base[n] for n in order}, short0, effect, step)
    nx = model_dyn.n_states
    row_scale = ca.DM([1.0 if r in model_dyn.algebraic_rows else step for r in range(nx)])
    step_residual = backward_euler_residual(model_dyn, step)
    g, J = [], 0
    fitted = []
    for trial in trials:
        tg, dl, u = simulation_grid(trial, step)
        n = tg.size - 1
        peak = float(np.max(trial.force_N))
        try:
            guess = start_model.simulate(trial, states=True)[2]
        except ConvergenceError:
            guess = np.tile(model_dyn.rest_state(start_model.vector(), short0 + dl[0])[:, None], (1, n + 1))
        X = ca.MX.sym(f"x_{trial.name}", nx, n + 1)
        w.append(ca.vec(X))
        lbw += list(np.tile(model_dyn.state_lower, n + 1))
        ubw += list(np.tile(model_dyn.state_upper, n + 1))
        w0 += list(np.clip(guess, np.array(model_dyn.state_lower)[:, None],
                           np.array(model_dyn.state_upper)[:, None]).T.ravel())
        lm = short + ca.DM(dl).T
        g.append(model_dyn.rest_constraints(X[:, 0], pvec, lm[0]))
        residual, force = step_residual.map(n)(X[:, 1:], X[:, :-1], ca.DM(u[1:]).T, lm[1:], pvec)
        g.append(ca.vec(residual * ca.repmat(row_scale, 1, n)))
        f0 = model_dyn.function(X[:, 0], ca.DM.zeros(nx), 0.0, pvec, lm[0])[1]
        # the model force at the recorded samples: linear interpolation on the grid, as in simulate()
        j, weight = _interpolation(tg, trial.time_s)
        grid_force = ca.horzcat(f0, force)
        at_samples = grid_force[0, list(j)] * ca.DM(1 - weight).T + grid_force[0, list(j + 1)] * ca.DM(weight).T
        e = (at_samples - ca.DM(trial.force_N).T) / peak
        J = J + ca.sumsqr(e) / trial.time_s.size
        fitted.append((trial, ca.horzcat(f0, force)))
    nlp = {"x": ca.vertcat(*w), "f": J, "g": ca.vertcat(*g)}
    # Convergence: Ipopt's tolerance 1e-8, or its "acceptable" level (KKT error 1e-5, objective
    # changing by less than 1e-6 relative over 10 iterations): the objective is a mean squared
    # error of ~1e-3 whose last digits the data cannot tell apart, and on the recorded trials
    # the final approach to 1e-8 otherwise takes hundreds of iterations.
    opts = {"expand": True, "ipopt": {"max_iter": max_iter, "tol": 1e-8, "acceptable_tol": 1e-5,
                                      "acceptable_iter": 10, "acceptable_obj_change_tol": 1e-6,
                                      "print_level": 5 if verbose else 0, "sb": "yes", "mu_strategy": "adaptive",
                                      "bound_push": 1e-6, "bound_frac": 1e-6}, "print_time": False}
    solver = ca.nlpsol("stretch_fit", "ipopt", nlp, opts)
    sol = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=0, ubg=0)
    stats = solver.stats()
    zsol = np.asarray(sol["x"]).ravel()[:len(names) + 1] * scale
    params = dict(start_model.parameters)
    for i, name in enumerate(names):
        params[name] = float(zsol[i])
    model = StretchModel(kind, params, float(zsol[-1] + params["tendon_slack_length"]), effect, step)
    success = stats["return_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    info = {"status": stats["return_status"], "success": success, "iterations": stats["iter_count"],
            "cost": float(sol["f"]), "wall_time_s": None, "free": names + ["short_length_m"],
            "method": f"direct collocation on the backward-Euler grid (step {step} s), exact Hessian",
            "n_variables": int(nlp["x"].numel()), "n_constraints": int(nlp["g"].numel()),
            "at_bound": [n for i, n in enumerate(names) if min(zsol[i] - free[n][1], free[n][2] - zsol[i])
                         <= 1e-4 * (free[n][2] - free[n][1])]}
    if success:
        # the simulator must reproduce the forces the NLP fitted (same discrete equations)
        fitted_force = ca.Function("fitted", [nlp["x"]], [ca.horzcat(*[f for _, f in fitted])])
        nlp_forces = np.asarray(fitted_force(sol["x"])).ravel()
        sim_forces = np.concatenate([model.simulate(trial, states=True)[3] for trial, _ in fitted])
        info["simulation_minus_fit_max_N"] = float(np.max(np.abs(sim_forces - nlp_forces)))
    info["wall_time_s"] = time.perf_counter() - t0
    return model, info


def model_label(model: StretchModel) -> str:
    return model.kind + (f"+{model.effect}" if model.effect else "")


def write_fit(out: Path, model: StretchModel, info: dict, trials: list[Trial]) -> dict:
    """Write ``out/params.json`` (parameters, fit record, errors per trial), ``report.md`` and ``trials.png``."""
    from . import plots

    out.mkdir(parents=True, exist_ok=True)
    per_trial, curves = {}, []
    for trial in trials:
        force = model.simulate(trial)
        per_trial[trial.name] = errors(trial, force)
        curves.append((trial, force))
    label = model_label(model)
    doc = {**model.to_json(), "fit": info, "trials": {t.name: str(t.path) for t in trials}, "errors": per_trial,
           "pooled_errors": pooled_errors(curves)}
    plots.stretch_trials(out / "trials.png", [(t.name, t.time_s, t.force_N, {label: f}) for t, f in curves])
    lines = [f"# Stretch fit: {label} model", "", f"Ipopt: {info['status']}, {info['iterations']} iterations, "
             f"{info['wall_time_s']:.1f} s; {info['method']}.", "",
             f"Simulating the calibrated model reproduces the fitted forces to "
             f"{info.get('simulation_minus_fit_max_N', float('nan')):.2g} N.", ""]
    if info.get("at_bound"):
        lines += [f"At a bound (the data push beyond the allowed range): {', '.join(info['at_bound'])}.", ""]
    lines += error_table({label: per_trial}) + ["", "![trials](trials.png)", "", "| parameter | value |", "|---|---|"]
    lines += [f"| {k} | {v:.5g} |" for k, v in model.parameters.items()] + [f"| short_length_m | {model.short_length_m:.5g} |"]
    lines += ["", f"Trials: {', '.join(str(t.path) for t in trials)}."]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    atomic_write_json(out / "params.json", doc)
    return doc


PHASES = ("before_stretch", "during_stretch", "after_stretch", "after_deactivation")


def error_table(per_model: dict) -> list[str]:
    """Markdown rows: per model and trial, RMS (N, % of peak), RMS per phase (N), peaks (N)."""
    lines = ["| model | trial | RMS (N) | % of peak | before stretch | during | after stretch | after deactivation "
             "| stretch peak measured | model |", "|---|---|---|---|---|---|---|---|---|---|"]
    for label, per_trial in per_model.items():
        for name, e in per_trial.items():
            ph, sp = e["phases"], e.get("stretch_peak")
            cells = [f"{ph[k]:.2f}" if k in ph else "-" for k in PHASES]
            peaks = [f"{sp['measured_N']:.2f}", f"{sp['model_N']:.2f}"] if sp else ["-", "-"]
            lines.append(f"| {label} | {name} | {e['rms_N']:.2f} | {e['rms_percent_of_peak']:.1f} | "
                         + " | ".join(cells + peaks) + " |")
    return lines


__all__ = ["fit", "StretchModel", "errors", "trial_phases", "pooled_errors", "write_fit", "error_table",
           "free_parameters", "default_parameters", "model_label"]

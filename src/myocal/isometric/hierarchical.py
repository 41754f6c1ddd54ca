"""The population statistics of a cohort: the hierarchical (random-effects) model of the personal
parameters, apart from how the subjects are fitted (:mod:`myocal.isometric.cohort`) and where they run
(:mod:`myocal.runtime.cluster`).

Each subject's Laplace posterior under the population prior is inverted to its data-only estimate
``y_i`` of variance ``s_i^2`` (:func:`data_only`), and the population is the normal random-effects
model ``y_i ~ N(mu, tau^2 + s_i^2)`` of meta-analysis (:func:`update_prior`): ``tau`` by REML
(Viechtbauer 2005, J Educ Behav Stat 30:261-293), ``mu`` its GLS mean, the 95 % interval of the mean
the modified Hartung-Knapp-Sidik-Jonkman one.  Shrinkage after Savic & Karlsson (2009, AAPS J
11:558-569).  Positive parameters are log-normal: every statement about them is in ``ln value``.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace

import numpy as np

from .problem import ProblemSpec, is_positive
from .resolution import FreeParameter


def parameter_key(f: FreeParameter) -> tuple:
    """A personal parameter without its subject: ``(name, muscle)``."""
    return (f.name, f.muscle)


def parameter_label(f: FreeParameter) -> str:
    """A parameter's label without its subject (``tendon_slack_length[soleus]``, ``strength_scale``)."""
    return replace(f, subject=None).label


def initial_prior(tmpl, spread: float) -> dict:
    """``label -> {"log", "mean", "sd"}`` from the population stage (``tmpl.personal``, a cohort's
    :class:`~myocal.isometric.cohort.Template`): mean its value, SD ``spread``."""
    prior = {}
    for f in tmpl.personal:
        log = is_positive(f.name)
        v = f.start
        prior[parameter_label(f)] = {"log": log, "mean": math.log(v) if log else v,
                                     "sd": spread if log else spread * max(abs(v), 1e-6)}
    return prior


def prior_key(prior: dict) -> str:
    return hashlib.sha256(json.dumps(prior, sort_keys=True).encode()).hexdigest()[:16]


#: the smallest population SD (log scale: 0.1 %): a spread the data cannot tell from none
MIN_SPREAD = 1e-3


def reml_spread(y: np.ndarray, s2: np.ndarray, floor: float) -> float:
    """The REML estimate of ``tau`` in ``y_i ~ N(mu, tau^2 + s_i^2)`` (``mu`` profiled out by GLS)."""
    from scipy.optimize import minimize_scalar

    def negative(log_tau):
        w = 1.0 / (math.exp(2 * log_tau) + s2)
        mu = float((w * y).sum() / w.sum())
        return 0.5 * float(np.sum(np.log(1.0 / w) + w * (y - mu) ** 2) + math.log(w.sum()))

    spread = max(float(np.std(y)), 10 * floor)
    best = minimize_scalar(negative, bounds=(math.log(floor), math.log(10 * spread)), method="bounded",
                           options={"xatol": 1e-6})
    return float(math.exp(best.x)) if negative(best.x) <= negative(math.log(floor)) else floor


def data_only(record: dict, prior: dict) -> dict:
    """A subject's data-only estimate of each personal parameter, ``label -> (y, s^2)``, from its Laplace
    posterior under ``prior``: the posterior precision ``F = V^-1`` is the data's ``F_d`` plus the prior's
    diagonal ``P``, so ``S = F_d^-1`` and ``y = S (F m - P mu_p)`` (exact for a linear model; the posterior
    correlations between a subject's parameters are kept).  A parameter the subject's data alone leave
    undetermined (``F_d`` singular in a direction it loads on) has no data-only estimate."""
    post = record.get("posterior")
    if not post or not post["labels"]:
        return {}
    labels = post["labels"]
    V, m = np.array(post["covariance"], float), np.array(post["mean"], float)
    try:
        F = np.linalg.inv(V)
    except np.linalg.LinAlgError:
        return {}
    P = np.array([1.0 / prior[n]["sd"] ** 2 if n in prior else 0.0 for n in labels])
    mu_p = np.array([prior[n]["mean"] if n in prior else 0.0 for n in labels])
    Fd = 0.5 * (F + F.T) - np.diag(P)
    lam, Q = np.linalg.eigh(Fd)
    keep = lam > 1e-8 * max(lam.max(), 1e-300)
    S = (Q[:, keep] / lam[keep]) @ Q[:, keep].T
    y = S @ (F @ m - P * mu_p)
    undetermined = (Q[:, ~keep] ** 2).sum(axis=1)
    return {n: (float(y[i]), float(S[i, i])) for i, n in enumerate(labels)
            if n in prior and undetermined[i] < 1e-6 and S[i, i] > 0}


def update_prior(prior: dict, records: list[dict]) -> tuple[dict, dict]:
    """The population prior re-estimated from the personal results fitted under ``prior``; and per label
    the estimate (mean, SD, SE of the mean, shrinkage, subjects).

    Each subject's Laplace posterior is turned back into its data-only estimates ``y_i`` of variance
    ``s_i^2`` (:func:`data_only`); per parameter, ``tau`` is then the REML estimate of the normal
    random-effects model ``y_i ~ N(mu, tau^2 + s_i^2)`` and ``mu`` its GLS mean, of variance
    ``1 / sum 1 / (tau^2 + s_i^2)``.  This is the fixed point the iterative two-stage EM (module
    docstring) approaches, reached in one step for a linear model instead of the EM's slow approach
    where the data leave the spread loosely determined.  The population parameters are independent.
    """
    from scipy import stats

    ok = [r for r in records if r["status"] == "converged"]
    estimates = [data_only(r, prior) for r in ok]
    new, estimate = {}, {}
    for label, pr in prior.items():
        floor = MIN_SPREAD if pr["log"] else MIN_SPREAD * max(abs(pr["mean"]), 1e-6)
        pairs = [e[label] for e in estimates if label in e]
        modes = np.array([math.log(r["parameters"][label]["value"]) if pr["log"] else r["parameters"][label]["value"]
                          for r in ok if r["parameters"][label]["value"] > 0 or not pr["log"]])
        if len(pairs) < 2:
            new[label], estimate[label] = dict(pr), None
            continue
        y, s2 = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
        tau = reml_spread(y, s2, floor)
        w = 1.0 / (tau ** 2 + s2)
        mu = float((w * y).sum() / w.sum())
        k = len(y)
        # modified Hartung-Knapp-Sidik-Jonkman: the weighted residual scale, never below the GLS SE
        se_gls = float(1.0 / math.sqrt(w.sum()))
        se_hk = float(math.sqrt(float((w * (y - mu) ** 2).sum()) / ((k - 1) * w.sum())))
        new[label] = {"log": pr["log"], "mean": mu, "sd": tau}
        estimate[label] = {"mean": mu, "sd": tau, "se_mean": max(se_gls, se_hk), "se_mean_gls": se_gls,
                           "ci_quantile": float(stats.t.ppf(0.975, k - 1)),
                           "shrinkage": float(1.0 - np.std(modes) / pr["sd"]),
                           "subjects": int(modes.size), "subjects_informative": len(pairs),
                           "subjects_data_dominate": int(np.sum(s2 < tau ** 2)), "at_floor": tau <= floor * 1.0001}
    return new, estimate


def prior_change(old: dict, new: dict, estimate: dict) -> float:
    """Largest move of a population mean or SD, in units of its SD (or of the mean's SE, where larger)."""
    worst = 0.0
    for label, o in old.items():
        n, e = new[label], estimate.get(label)
        unit = max(o["sd"], e["se_mean"] if e else 0.0)
        worst = max(worst, abs(n["mean"] - o["mean"]) / unit, abs(n["sd"] - o["sd"]) / unit)
    return worst


def posterior(result, prior: dict) -> dict:
    """The Laplace posterior of the parameters with a standard error, in ``u`` units (``ln value`` for a
    log-normal prior): labels, mode and covariance."""
    by_label = {e.parameter.label: e for e in result.estimates}
    labels = [label for label in result.correlation_labels if by_label[label].standard_error is not None]
    names, mean, sd = [], [], []
    for label in labels:
        e = by_label[label]
        name = parameter_label(e.parameter)
        log = prior.get(name, {}).get("log", False)
        names.append(name)
        mean.append(math.log(e.value) if log else e.value)
        sd.append(e.standard_error / abs(e.value) if log else e.standard_error)
    index = [result.correlation_labels.index(label) for label in labels]
    c = np.asarray(result.correlation)[np.ix_(index, index)] if index else np.zeros((0, 0))
    cov = c * np.outer(sd, sd)
    return {"labels": names, "mean": [float(x) for x in mean], "covariance": cov.tolist()}


def population_summary(spec: ProblemSpec, state: dict, tmpl) -> dict:
    """population.json: the population estimate per personal parameter, the shared values, the rounds."""
    last = state["rounds"][-1]
    params = []
    for f in tmpl.personal:
        label = parameter_label(f)
        est = last["estimate"][label]
        log = last["prior"][label]["log"]
        entry = {"label": label, "name": f.name, "muscle": f.muscle, "scale": "log" if log else "linear"}
        if est is None:
            params.append({**entry, "estimate": None,
                           "reason": "fewer than 2 converged subjects with a data-only estimate (estimates at a "
                                     "bound or undetermined by their subject's data have none)"})
            continue
        mu, tau, se = est["mean"], est["sd"], est["se_mean"]
        lo, hi = mu - est["ci_quantile"] * se, mu + est["ci_quantile"] * se
        if log:
            entry.update({"log_mean": mu, "log_mean_se": se, "log_mean_ci95_lower": lo, "log_mean_ci95_upper": hi, "log_sd": tau,
                          "median": math.exp(mu), "median_ci95_lower": math.exp(lo), "median_ci95_upper": math.exp(hi),
                          "mean": math.exp(mu + tau ** 2 / 2), "mean_ci95_lower": math.exp(lo + tau ** 2 / 2),
                          "mean_ci95_upper": math.exp(hi + tau ** 2 / 2),
                          "sd": math.exp(mu + tau ** 2 / 2) * math.sqrt(math.expm1(tau ** 2))})
        else:
            entry.update({"mean": mu, "mean_se": se, "mean_ci95_lower": lo, "mean_ci95_upper": hi, "sd": tau})
        entry.update({"shrinkage": est["shrinkage"], "subjects": est["subjects"],
                      "subjects_informative": est["subjects_informative"],
                      "subjects_data_dominate": est["subjects_data_dominate"], "sd_at_floor": est["at_floor"],
                      "ci_method": f"modified Hartung-Knapp (t, {est['subjects_informative'] - 1} dof)",
                      "population_stage_value": f.start})
        params.append(entry)
    stage = state["population_stage"]
    return {
        "problem": state["problem"], "problem_sha256": state["problem_sha256"],
        "method": "population stage, then personal MAP fits with the population prior; the prior re-estimated "
                  "from the subjects' data-only estimates as a normal random-effects model (REML spread, GLS "
                  "mean, modified Hartung-Knapp interval) until it settles",
        "settled": last["settled"], "rounds": len(state["rounds"]), "rounds_allowed": spec.cohort.rounds,
        "tolerance_sd": spec.cohort.tolerance,
        "personal": params,
        "shared": [p for p in stage["parameters"] if p["subject"] is None and p["label"] not in
                   {parameter_label(f) for f in tmpl.personal}],
        "population_stage": {k: stage[k] for k in ("status", "iterations", "wall_time_s", "cost", "subjects",
                                                   "noise_variance", "n_starts_at_best")},
        "history": [{"round": x["round"], "change_in_sd": x["change_in_sd"], "damped": x.get("damped", False),
                     "prior": x["prior"], "failed": x["failed"]} for x in state["rounds"]],
        "subjects": {"total": len(state["subjects"]), "failed": last["failed"]},
        "warnings": stage.get("warnings", []),
    }


__all__ = ["MIN_SPREAD", "data_only", "initial_prior", "parameter_key", "parameter_label", "population_summary",
           "posterior", "prior_change", "prior_key", "reml_spread", "update_prior"]

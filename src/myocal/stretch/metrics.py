"""How well a simulated force matches a trial: RMS overall and per phase, the stretch peak, pooled RMS."""

from __future__ import annotations

import numpy as np

from .trials import Trial, trial_phases

#: the phases of a trial, in time order (:func:`~myocal.stretch.trials.trial_phases`)
PHASES = ("before_stretch", "during_stretch", "after_stretch", "after_deactivation")


def trial_errors(trial: Trial, force: np.ndarray) -> dict:
    """RMS error of a simulated force (N, at the trial's time points): overall, per phase, and the peaks.

    ``stretch_peak``: the largest force from the start of the stretch to 0.5 s after its end
    (the force transient of Fig. 2 of van den Bogert, Gerritsen & Cole 1998), measured and model, with its time.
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


__all__ = ["trial_errors", "pooled_errors", "PHASES"]

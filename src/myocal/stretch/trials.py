"""Constant-velocity stretch trials (Herzog & Leonard 2002, cat soleus): loading, stimulation, phases.

A trial CSV has the columns ``time_s,length_change_mm,force_N`` (length change relative to the
short position).  The muscle--tendon length is ``L_short + length_change``; ``L_short`` (the
absolute length at the short position) is unknown and is a model parameter.  The recorded
force is used only to detect the stimulation's on/off times and to score a simulation.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..fileio import parse_number, read_user_text

TRIAL_COLUMNS = ("time_s", "length_change_mm", "force_N")

#: Cut-off of the zero-phase low-pass filter applied to the recorded length before it drives
#: a model, Hz.  The Herzog & Leonard length signals carry sample-to-sample noise of ~0.04 mm
#: at 100 Hz, i.e. a velocity noise of ~5 mm/s, more than the 3 mm/s stretch itself; a model
#: driven by it sees that noise through its force--velocity relation (and the DM model's
#: sliding velocity).  At 10 Hz the velocity noise is ~0.5 mm/s and a ramp's corners are
#: rounded over ~30 ms.
LENGTH_CUTOFF_HZ = 10.0


@dataclass
class Trial:
    name: str
    path: Path
    time_s: np.ndarray
    length_change_m: np.ndarray
    force_N: np.ndarray
    stim_on_s: float
    stim_off_s: float
    #: low-pass cut-off applied to the length before it drives a model (None: use it as given)
    length_cutoff_hz: float | None = LENGTH_CUTOFF_HZ
    #: suspicious but possible features of the file: ``{"code", "message", "file"}`` each
    warnings: list = field(default_factory=list)

    def stimulation(self, t):
        return ((t >= self.stim_on_s) & (t < self.stim_off_s)).astype(float)


def detect_stimulation(time_s, force_N, path="trial", length_m=None) -> tuple[float, float]:
    """On/off times of the stimulation from the recorded force.

    On: the sample before the force first rises above rest by a threshold (4 standard
    deviations of the resting noise, at least 1 % of the contraction's rise).  Off: the
    sample before the force first falls by the same threshold below the level it held
    0.5 .. 0.2 s before its steepest fall.  (The models' activation dynamics supply the
    delays; a simulated trial's times are recovered to a sample or two, a test.)  A trial whose force never rises clearly above rest, or
    rises only slowly while the muscle is being stretched (a passive stretch), has
    no stimulation and is rejected.
    """
    f = np.convolve(force_N, np.ones(5) / 5, mode="same")
    n0 = max(3, int(np.searchsorted(time_s, time_s[0] + 0.5)))  # the first half second: at rest
    rest = float(np.median(force_N[:n0]))
    peak_i = int(np.argmax(f))
    rise = f[peak_i] - rest
    if rise < 0.5 * max(abs(rest), 1e-3) or rise < 1e-3:
        raise InputError(path, f"no stimulation found: the force never rises clearly above its resting value "
                               f"({rest:.3g} N; peak {f[peak_i]:.3g} N); if it was stimulated, give --stimulation ON_S OFF_S")
    slope = np.gradient(f, time_s)
    slope[:5] = slope[-5:] = 0.0  # the smoothing window runs off the ends there
    # Stimulation shows as the steepest rise of the force, at constant length; a passive
    # stretch raises the force slowly and only while the length changes.
    i_up = int(np.argmax(slope))
    window = slice(i_up, min(f.size, i_up + int(0.3 / max(np.median(np.diff(time_s)), 1e-6)) + 1))
    local_rise = float(np.max(f[window]) - rest)
    if length_m is not None:
        lw = np.convolve(length_m, np.ones(9) / 9, mode="same")[window]
        if abs(lw[-1] - lw[0]) > 3e-4 or slope[i_up] * 0.5 < 0.5 * local_rise or local_rise < 0.3 * rise:
            raise InputError(path, "no stimulation found: the force rises only slowly or with the length change "
                                   "(a passive stretch?); give the stimulation times explicitly if it was stimulated")
    # thresholds above the noise: 4 sd of the resting force's sample-to-sample noise, at least 1 % of the rise
    noise = float(np.std(np.diff(force_N[:n0])) / np.sqrt(2))
    threshold = max(4 * noise, 0.01 * local_rise)
    on_i = int(np.argmax(force_N > rest + threshold))
    end = f.size - 2
    if length_m is not None:
        jumps = np.flatnonzero(np.abs(np.diff(length_m)) > 2e-3)  # a recording restarted in the file
        jumps = jumps[jumps > peak_i]
        if jumps.size:
            end = int(jumps[0]) - 2
    after = slice(peak_i, max(end, peak_i + 1))
    fall_i = peak_i + int(np.argmin(slope[after]))
    dt = float(np.median(np.diff(time_s)))
    lo = max(on_i + 1, fall_i - int(round(0.5 / dt)))
    hi = max(lo + 1, fall_i - int(round(0.2 / dt)))
    level = float(np.median(force_N[lo:hi]))  # the force held before the fall
    below = np.flatnonzero(force_N[hi:fall_i + 1] < level - threshold)
    off_i = hi + int(below[0]) if below.size else fall_i
    if off_i <= on_i:
        raise InputError(path, "no stimulation found: could not locate the end of the contraction; give "
                               "--stimulation ON_S OFF_S")
    return float(time_s[max(on_i - 1, 0)]), float(time_s[off_i - 1])


#: a change of the length between two samples above this (mm) is not a movement of the servo
JUMP_MM = 2.0
#: a jump that comes back within this many samples (to within JUMP_MM / 4) is a glitch, not a restart
GLITCH_SAMPLES = 5
#: shortest first recording used, s
MIN_RECORDING_S = 1.0


def _read_rows(path: Path, text: str):
    """The numeric rows of a trial CSV and the file line of each."""
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise InputError(path, f"empty file; expected the header {','.join(TRIAL_COLUMNS)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in TRIAL_COLUMNS if c not in header]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)}; expected {','.join(TRIAL_COLUMNS)}", line=1)
    index = [header.index(c) for c in TRIAL_COLUMNS]
    values, lines = [], []
    for line, row in enumerate(rows[1:], start=2):
        if not row or not any(c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise InputError(path, f"expected {len(header)} fields, found {len(row)}", line=line)
        vals = []
        for name, i in zip(TRIAL_COLUMNS, index):
            try:
                v = parse_number(row[i])
            except ValueError:
                raise InputError(path, f"{name}: expected a number, found {row[i]!r}", line=line, column=i + 1) from None
            if not math.isfinite(v):
                raise InputError(path, f"{name}: expected a finite number, found {row[i]!r}", line=line, column=i + 1)
            vals.append(v)
        if values and vals[0] <= values[-1][0]:
            raise InputError(path, f"time_s must increase: {vals[0]} after {values[-1][0]}", line=line, column=index[0] + 1)
        values.append(vals)
        lines.append(line)
    return np.array(values).reshape(-1, 3), np.array(lines, dtype=int)


def _first_recording(path: Path, data, lines, warnings: list):
    """The samples of the first recording: a length jump that comes back is a glitch (an error naming its
    line); one that stays is a restart of the recording, and only what comes before it is used (a warning)."""
    jumps = np.flatnonzero(np.abs(np.diff(data[:, 1])) > JUMP_MM)
    if jumps.size == 0:
        return data
    j = int(jumps[0])
    before = data[j, 1]
    after = data[j + 1:j + 1 + GLITCH_SAMPLES, 1]
    back = np.flatnonzero(np.abs(after - before) <= JUMP_MM / 4)
    if back.size:
        raise InputError(path, f"length_change_mm jumps by {data[j + 1, 1] - before:+.3g} mm at line {lines[j + 1]} and "
                               f"back at line {lines[j + 1 + back[0]]}: a glitch in the recording; correct or remove "
                               "those lines", line=int(lines[j + 1]), column=2)
    kept = data[:j + 1]
    if kept[-1, 0] - kept[0, 0] < MIN_RECORDING_S:
        raise InputError(path, f"the recording restarts at line {lines[j + 1]} (length_change_mm jumps by "
                               f"{data[j + 1, 1] - before:+.3g} mm) after only {kept[-1, 0] - kept[0, 0]:.3g} s; "
                               "split the file into one recording per file", line=int(lines[j + 1]), column=2)
    warnings.append({"code": "recording_restarts", "file": str(path), "message":
                     f"the recording restarts at line {lines[j + 1]} (length_change_mm jumps by "
                     f"{data[j + 1, 1] - before:+.3g} mm while time_s goes on); using lines {lines[0]}-{lines[j]}, "
                     f"the first recording ({kept[-1, 0] - kept[0, 0]:.4g} s of {data[-1, 0] - data[0, 0]:.4g} s)"})
    return kept


def _check_units(path: Path, data, warnings: list) -> None:
    dt = float(np.median(np.diff(data[:, 0])))
    if dt > 0.5:
        raise InputError(path, f"time_s advances by {dt:g} per sample (median): that is one sample every {dt:g} s; "
                               "is the time in milliseconds? (the column must be in s)")
    span = float(np.ptp(data[:, 1]))
    if 0 < span < 0.05:
        warnings.append({"code": "length_unit", "file": str(path), "message":
                         f"length_change_mm varies by only {span:.3g} mm; were metres written in the _mm column?"})


def load_trial(path, stim_on_s=None, stim_off_s=None) -> Trial:
    """Read and validate a trial CSV (errors name the file, line and column).

    A file that holds several recordings one after the other (the length jumps and time goes on)
    gives its first recording, with a warning that names the line; a single-sample glitch is an
    error.  Suspicious units are warned about (``Trial.warnings``) or refused.
    """
    path = Path(path)
    data, lines = _read_rows(path, read_user_text(path, "trial file"))
    if len(data) < 10:
        raise InputError(path, f"only {len(data)} samples; expected a recording (at least 10)")
    warnings: list = []
    _check_units(path, data, warnings)
    data = _first_recording(path, data, lines, warnings)
    t, dl, force = data[:, 0], data[:, 1] * 1e-3, data[:, 2]
    if stim_on_s is None or stim_off_s is None:
        stim_on_s, stim_off_s = detect_stimulation(t, force, path, dl)
    elif not (t[0] <= stim_on_s < stim_off_s <= t[-1]):
        raise InputError(path, f"--stimulation {stim_on_s:g} {stim_off_s:g} s is not inside the recording "
                               f"({t[0]:g} to {t[-1]:g} s)")
    return Trial(path.stem, path, t, dl, force, float(stim_on_s), float(stim_off_s), warnings=warnings)


def filtered_length(trial: Trial) -> np.ndarray:
    """The trial's length change (m), low-pass filtered forward and backward (2nd-order Butterworth
    twice) at ``trial.length_cutoff_hz`` (unfiltered if that is None or above the Nyquist frequency)."""
    from scipy.signal import butter, filtfilt

    cutoff_hz = trial.length_cutoff_hz
    fs = 1.0 / float(np.median(np.diff(trial.time_s)))
    if cutoff_hz is None or cutoff_hz >= 0.5 * fs or trial.time_s.size < 16:
        return trial.length_change_m
    b, a = butter(2, cutoff_hz / (0.5 * fs))
    return filtfilt(b, a, trial.length_change_m, method="gust")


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

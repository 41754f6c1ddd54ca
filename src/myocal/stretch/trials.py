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


#: window of the moving average through which the onset is seen, s (shorter than the fastest rise)
ONSET_SMOOTHING_S = 0.005
#: smallest fraction of the rise at which the onset is fitted (raised above 6 noise sd if needed)
ONSET_LEVEL = 0.03
#: ratio of the three levels of the onset fit (l, 3 l, 9 l: wide apart, so that the fit is well posed
#: also for the slow, quadratic start of a rise through a compliant tendon)
ONSET_RATIO = 3.0


def _moving_average(x, n: int) -> np.ndarray:
    if n <= 1:
        return np.asarray(x, dtype=float)
    padded = np.concatenate([np.full(n, x[0]), x, np.full(n, x[-1])])
    return np.convolve(padded, np.ones(n) / n, mode="same")[n:-n]


def _crossing(t, f, level, start: int):
    """First time at or after sample ``start`` where ``f`` reaches ``level`` (rising), interpolated."""
    idx = np.flatnonzero(f[start:] >= level)
    if idx.size == 0:
        return None
    i = start + int(idx[0])
    if i == start:
        return float(t[i])
    a, b = f[i - 1] - level, f[i] - level
    return float(t[i - 1] + a / (a - b) * (t[i] - t[i - 1]))


def _power_law_origin(t1: float, t2: float, t4: float, dt: float) -> float:
    """Where a change ``k (t - t0)^n`` starts, from the times it passes three levels in a geometric
    ratio (1 : q : q^2): the times are then geometric too, ``(t2 - t0)^2 = (t4 - t0)(t1 - t0)``, for
    every ``n`` (a linear rise, the quadratic one of activation through a compliant tendon, and
    near-exponential ones alike)."""
    if t4 - t1 < 4 * dt:
        # a change over a few samples only: linear interpolation between them cannot show its shape
        # (it would show kinks at the samples), so extrapolate the straight line through t1, t2
        return float(t1 - (t2 - t1) / (ONSET_RATIO - 1))
    den = 2 * t2 - t4 - t1
    if not den < -1e-12:
        return float(t1 - (t2 - t1) / (ONSET_RATIO - 1))
    return float(min(t1, max((t2 * t2 - t4 * t1) / den, t1 - 4 * (t4 - t1) - dt)))


def _onset(t, force, path, length_m):
    """Stimulation onset and the resting level, noise and rise of the force."""
    dt = float(np.median(np.diff(t)))
    sf = _moving_average(force, max(1, int(round(ONSET_SMOOTHING_S / dt))))
    early = t < t[0] + 0.1
    first = float(np.median(force[early])) if early.sum() >= 3 else float(force[0])
    peak = float(np.max(sf))
    if peak - first < 0.5 * max(abs(first), 1e-3) or peak - first < 1e-3:
        raise InputError(path, f"no stimulation found: the force never rises clearly above its resting value "
                               f"({first:.3g} N; peak {peak:.3g} N); if it was stimulated, give --stimulation ON_S OFF_S")
    t_half = _crossing(t, sf, first + 0.5 * (peak - first), 0)
    # rest: up to the last sample before the half-way point that is still within the first 0.1 s's noise
    early_noise = float(np.std(sf[early])) if early.sum() >= 3 else 0.0
    i_half = int(np.searchsorted(t, t_half))
    quiet = np.flatnonzero(sf[:i_half] < first + max(4 * early_noise, 0.02 * (peak - first)))
    resting = t < (t[quiet[-1]] - 0.02 if quiet.size else t[0])
    if resting.sum() < 5:
        raise InputError(path, f"no stimulation found: the force rises {t_half - t[0]:.3g} s after the start, with "
                               "too little rest before it to tell; give --stimulation ON_S OFF_S")
    i0 = int(np.flatnonzero(resting)[-1])
    if length_m is not None:
        # stimulation raises the force at constant length; a passive stretch only while the length changes
        length = _moving_average(np.asarray(length_m, dtype=float), max(1, int(round(0.02 / dt))))
        if abs(length[i_half] - length[i0]) > 3e-4:
            raise InputError(path, "no stimulation found: the force rises with the length change (a passive "
                                   "stretch?); give the stimulation times explicitly if it was stimulated")
    rest = float(np.median(force[resting]))
    rise = peak - rest
    noise = float(np.std(sf[resting]))
    level = max(ONSET_LEVEL, 6 * noise / rise)
    if level > 0.08:
        raise InputError(path, f"no stimulation found: the force's noise ({noise:.3g} N sd at rest) is too large for "
                               f"its rise ({rise:.3g} N) to be timed; give --stimulation ON_S OFF_S")
    t1, t2, t4 = (_crossing(t, sf, rest + k * level * rise, i0) for k in (1, ONSET_RATIO, ONSET_RATIO**2))
    on = _power_law_origin(t1, t2, t4, dt)
    return on, rest, rise


#: the deactivation is the fall after which the force stays below this fraction of its active range
#: (above the level it ends at): a fall after a stretch (the eccentric force's decay) ends on a plateau
#: of active force far above it
DEACTIVATED_FRACTION = 0.25
#: a length change of more than this (m) from 0.1 s before the end of stimulation to 0.05 s after makes the
#: detected end ambiguous: a release also drops the force
AMBIGUOUS_LENGTH_CHANGE_M = 0.3e-3


def _offset(t, force, path, on, rest, rise, length_m=None, warnings=None):
    """End of the stimulation: the sample before the force first falls by a threshold (4 noise sd, at
    least 1 % of the rise) below the level it held 0.5 .. 0.2 s before its steepest fall, where that fall
    is the deactivation's: the last one through :data:`DEACTIVATED_FRACTION` of the way from the level the
    recording ends at to the force's maximum (not the steepest of all, which after a fast stretch can be
    the decay of the force the stretch added).  A length change at the detected end is a warning
    (``stimulation_ambiguous``): a release would drop the force there too."""
    f = np.convolve(force, np.ones(5) / 5, mode="same")
    slope = np.gradient(f, t)
    slope[:5] = slope[-5:] = 0.0  # the smoothing window runs off the ends there
    resting = t < on - 0.05
    noise = float(np.std(np.diff(force[resting])) / np.sqrt(2)) if resting.sum() > 3 else 0.0
    threshold = max(4 * noise, 0.01 * rise)
    dt = float(np.median(np.diff(t)))
    on_i = int(np.searchsorted(t, on))
    tail = t > t[-1] - 0.2
    final = float(np.median(force[tail])) if tail.sum() >= 5 else float(f[-1])
    top = float(np.max(f[on_i:])) if on_i < f.size else final
    high = np.flatnonzero(f[on_i:] > final + DEACTIVATED_FRACTION * (top - final))
    if high.size == 0 or on_i + int(high[-1]) >= f.size - 2:
        raise InputError(path, "no stimulation found: the force does not return towards rest before the recording "
                               "ends (the end of the contraction is not recorded); give --stimulation ON_S OFF_S")
    if final - rest > 0.5 * rise:
        raise InputError(path, f"no stimulation found: the recording ends at a force {final:.3g} N, more than half-way "
                               f"up from rest ({rest:.3g} N) to the contraction's ({rest + rise:.3g} N): the end of the "
                               "contraction is not recorded; give --stimulation ON_S OFF_S")
    cross = on_i + int(high[-1])
    lo_fall = max(on_i + 1, cross - int(round(0.5 / dt)))
    fall_i = lo_fall + int(np.argmin(slope[lo_fall:cross + 2]))
    lo = max(on_i + 1, fall_i - int(round(0.5 / dt)))
    hi = max(lo + 1, fall_i - int(round(0.2 / dt)))
    level = float(np.median(force[lo:hi]))  # the force held before the fall
    below = np.flatnonzero(force[hi:fall_i + 1] < level - threshold)
    off_i = hi + int(below[0]) if below.size else fall_i
    if off_i <= on_i or level - rest < 0.3 * rise:
        raise InputError(path, "no stimulation found: could not locate the end of the contraction; give "
                               "--stimulation ON_S OFF_S")
    off = float(t[off_i - 1])
    if length_m is not None and warnings is not None:
        length = _moving_average(np.asarray(length_m, dtype=float), max(1, int(round(0.02 / dt))))
        near = (t >= off - 0.1) & (t <= off + 0.05)
        if near.any() and float(np.ptp(length[near])) > AMBIGUOUS_LENGTH_CHANGE_M:
            warnings.append({"code": "stimulation_ambiguous", "file": str(path), "message":
                             f"the force falls at {off:.3f} s while the length changes ({1e3 * float(np.ptp(length[near])):.2g} "
                             "mm within 0.1 s): the end of stimulation detected there may be a release's force drop; "
                             "give --stimulation ON_S OFF_S if it is not"})
    return off


def detect_stimulation(time_s, force_N, path="trial", length_m=None, warnings: list | None = None) -> tuple[float, float]:
    """On/off times of the stimulation from the recorded force.

    On: where the force starts to rise, extrapolated back from the times it passes 1, 3 and 9
    times a small fraction of its rise (:data:`ONSET_LEVEL`, or 6 noise sd) above rest, seen
    through a 5 ms moving average (:func:`_power_law_origin`): the models' activation
    dynamics start at the stimulation, so the onset, not a threshold crossing, is the
    stimulation time.  Off: the sample before the force first falls below the level held before
    the deactivation's fall, the last one that brings it most of the way back (:func:`_offset`), not a
    stretch's transient.  On trials simulated by the models over 100-2000 Hz,
    1-50 mm/s stretches of 2-12 mm and stimulation from 0.5 to 3 s, both are recovered within
    10 ms (a test).  A trial whose force never rises clearly above rest, rises too soon to see
    rest, or rises only with a length change (a passive stretch) is refused, with the reason.
    """
    t = np.asarray(time_s, dtype=float)
    force = np.asarray(force_N, dtype=float)
    on, rest, rise = _onset(t, force, path, length_m)
    return on, _offset(t, force, path, on, rest, rise, length_m, warnings)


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
    extra = [c for c in header if c not in TRIAL_COLUMNS]
    if extra or len(header) != len(TRIAL_COLUMNS):
        raise InputError(path, f"unexpected column(s) {', '.join(extra) or '(duplicates)'}; expected exactly "
                               f"{','.join(TRIAL_COLUMNS)}", line=1)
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


def _first_jump(data) -> int | None:
    """Index of the sample after which the length first jumps by more than :data:`JUMP_MM`, or None."""
    jumps = np.flatnonzero(np.abs(np.diff(data[:, 1])) > JUMP_MM)
    return int(jumps[0]) if jumps.size else None


def _first_recording(path: Path, data, lines, j: int | None, warnings: list):
    """The samples of the first recording: a length jump (after sample ``j``) that comes back is a glitch
    (an error naming its line); one that stays is a restart, and only what comes before it is used (a
    warning)."""
    if j is None:
        return data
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


def _check_recording(path: Path, data, lines, warnings: list) -> None:
    """Time in s, length in mm, force in N, evenly sampled, without spikes (errors), or warnings."""
    steps = np.diff(data[:, 0])
    dt = float(np.median(steps))
    if dt > 0.5:
        raise InputError(path, f"time_s advances by {dt:g} per sample (median): that is one sample every {dt:g} s; "
                               "is the time in milliseconds? (the column must be in s)")
    gap = int(np.argmax(steps))
    if steps[gap] > 3 * dt:
        raise InputError(path, f"time_s jumps from {data[gap, 0]:g} to {data[gap + 1, 0]:g} s at line {lines[gap + 1]} "
                               f"(samples every {dt:g} s elsewhere): samples are missing", line=int(lines[gap + 1]),
                         column=1)
    if np.abs(data[:, 1]).max() > 500:
        raise InputError(path, f"length_change_mm reaches {np.abs(data[:, 1]).max():g} mm: is the length in "
                               "micrometres? (the column must be in mm)")
    force = data[:, 2]
    neighbours = np.median(np.stack([np.roll(force, k) for k in (-2, -1, 1, 2)]), axis=0)[2:-2]
    jump = np.abs(force[2:-2] - neighbours)
    spread = float(np.ptp(neighbours)) if neighbours.size else 0.0
    if jump.size and jump.max() > max(0.5 * spread, 1e-9) and jump.max() > 20 * float(np.median(jump) + 1e-12):
        i = int(np.argmax(jump)) + 2
        raise InputError(path, f"force_N {force[i]:g} at line {lines[i]} differs from its neighbours ({neighbours[i - 2]:g}) "
                               "by more than half the force's range: a spike; correct or remove that line",
                         line=int(lines[i]), column=3)
    span = float(np.ptp(data[:, 1]))
    if 0 < span < 0.05:
        warnings.append({"code": "length_unit", "file": str(path), "message":
                         f"length_change_mm varies by only {span:.3g} mm; were metres written in the _mm column?"})
    if 0 < float(np.ptp(force)) < 0.1:
        warnings.append({"code": "force_unit", "file": str(path), "message":
                         f"force_N varies by only {np.ptp(force):.3g} N; was it written in kN?"})
    if float(np.abs(force).max()) > MAX_MUSCLE_FORCE_N:
        warnings.append({"code": "force_unit", "file": str(path), "message":
                         f"force_N reaches {np.abs(force).max():.3g} N, more than any single muscle produces "
                         f"(about {MAX_MUSCLE_FORCE_N:g} N for the strongest human ones); was it written in mN?"})


#: largest force a single muscle produces, N (human soleus or quadriceps: Fmax about 3-8 kN)
MAX_MUSCLE_FORCE_N = 1.0e4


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
    j = _first_jump(data)
    # units first (a length in micrometres would look like a restart), on the first recording, the one used
    end = max(10, len(data) if j is None else j + 1)
    _check_recording(path, data[:end], lines[:end], warnings)
    data = _first_recording(path, data, lines, j, warnings)
    t, dl, force = data[:, 0], data[:, 1] * 1e-3, data[:, 2]
    if stim_on_s is None or stim_off_s is None:
        stim_on_s, stim_off_s = detect_stimulation(t, force, path, dl, warnings)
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

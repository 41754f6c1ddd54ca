"""Figures (matplotlib, no screen needed).  Functions of arrays, written atomically as PNG.

Figures are ``matplotlib.figure.Figure`` objects drawn by the Agg canvas, without pyplot:
no global figure registry (nothing to close, safe in worker threads) and a lighter import.
Fixed margins instead of constrained layout: the layout solver cost more than the drawing.
"""

from __future__ import annotations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

from ..body.leg import TASKS
from ..fileio import atomic_path

_TASK_TITLES = {t: t.value.replace("_", " ") for t in TASKS}


def _figure(figsize, constrained: bool = False) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained" if constrained else None)
    FigureCanvasAgg(fig)
    return fig


def deferred(plot, out, name: str, *args, **kwargs):
    """A job drawing ``plot(out / name, ...)`` when called, returning ``name`` (figures drawn in worker
    processes, one per figure: :func:`myocal.runtime.parallel.parallel_map`)."""
    def draw():
        plot(out / name, *args, **kwargs)
        return name
    return draw


def _save(fig, path, dpi: int = 110):
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")


def moment_angle_curves(path, curves: dict, title: str = "", dpi: int = 110) -> None:
    """Six panels, one per task.

    ``curves[task]`` is a list of series ``dict(angle_deg, moment_Nm, label, kind)``
    with ``kind`` ``"model"`` (line) or ``"measured"`` (markers).
    """
    fig = _figure((10, 11))
    axes = fig.subplots(3, 2)
    fig.subplots_adjust(left=0.08, right=0.98, top=0.94, bottom=0.1, hspace=0.42, wspace=0.22)
    for ax, task in zip(axes.ravel(), TASKS):
        for k, series in enumerate(curves.get(task, [])):
            order = np.argsort(series["angle_deg"])
            x = np.asarray(series["angle_deg"])[order]
            y = np.asarray(series["moment_Nm"])[order]
            color = f"C{series.get('color', k) % 10}"
            if series["kind"] == "measured":
                ax.plot(x, y, "o", ms=3.5, color=color, mfc="none", label=series["label"])
            else:
                ax.plot(x, y, color=color, lw=1.6, ls=series.get("ls", "-"), label=series["label"])
        ax.set_title(_TASK_TITLES[task])
        ax.set_xlabel(f"{task.angle_column.replace('_deg', '').replace('_', ' ')} (deg)")
        ax.set_ylabel("moment (N m)")
        ax.axhline(0, color="0.7", lw=0.6)
        ax.grid(alpha=0.3)
        ax.locator_params(nbins=5)  # ticks are most of matplotlib's drawing time
    handles, labels = [], []
    for ax in axes.ravel():  # a series may be missing from the first panel
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.append(h)
            labels.append(lab)
    if handles:
        # one entry per label: several subjects may share "measured"/"fitted"
        unique = dict(zip(labels, handles))
        ncol = min(len(unique), 3)
        rows = -(-len(unique) // ncol)
        # room below the panels for every legend row (about 0.16 inch each on the 11-inch figure)
        fig.subplots_adjust(bottom=min(0.08 + 0.015 * rows, 0.45))
        fig.legend(list(unique.values()), list(unique.keys()), loc="lower center", ncol=ncol, fontsize=7)
    if title:
        fig.suptitle(title)
    _save(fig, path, dpi)


def passive_sweeps(path, curves: dict, title: str = "", dpi: int = 80) -> None:
    """Three panels (hip, knee, ankle moved): passive moment against the moving joint's angle.

    ``curves[passive task]``: series ``dict(angle_deg, moment_Nm, label, kind, color)`` as in
    :func:`moment_angle_curves`.
    """
    from ..body.leg import PASSIVE_TASKS

    fig = _figure((12, 4.6))
    axes = fig.subplots(1, 3)
    fig.subplots_adjust(left=0.06, right=0.99, top=0.86, bottom=0.27, wspace=0.25)
    handles = {}
    for ax, task in zip(axes, PASSIVE_TASKS):
        for k, series in enumerate(curves.get(task, [])):
            order = np.argsort(series["angle_deg"])
            x, y = np.asarray(series["angle_deg"])[order], np.asarray(series["moment_Nm"])[order]
            color = f"C{series.get('color', k) % 10}"
            if series["kind"] == "measured":
                (h,) = ax.plot(x, y, "o", ms=2.0, color=color, mfc="none", label=series["label"])
            else:
                (h,) = ax.plot(x, y, color=color, lw=1.5, label=series["label"])
            if not series["label"].startswith("_"):
                handles[series["label"]] = h
        ax.set_title(f"{task.joint} moved (passive)")
        ax.set_xlabel(f"{task.angle_column.replace('_deg', '').replace('_', ' ')} (deg)")
        ax.set_ylabel("moment, flexion + (N m)")
        ax.axhline(0, color="0.7", lw=0.6)
        ax.grid(alpha=0.3)
        ax.locator_params(nbins=5)
    if handles:
        fig.legend(list(handles.values()), list(handles.keys()), loc="lower center", ncol=min(len(handles), 4),
                   fontsize=7)
    if title:
        fig.suptitle(title)
    _save(fig, path, dpi)


def profile_likelihoods(path, panels, threshold: float, dpi: int = 80) -> None:
    """One small panel per parameter: the profile's cost rise (chi-square units) against its value.

    ``panels``: dicts ``label, unit, values, delta_chi2, estimate, ci95_lower, ci95_upper``
    (interval ends None where open); the 95 % threshold as a dashed line.
    """
    n = max(len(panels), 1)
    ncol = min(4, n)
    nrow = -(-n // ncol)
    fig = _figure((3.0 * ncol, 2.3 * nrow + 0.4))
    axes = np.atleast_1d(fig.subplots(nrow, ncol)).ravel()
    fig.subplots_adjust(left=0.07, right=0.98, top=1 - 0.6 / (2.3 * nrow + 0.4), bottom=0.5 / (2.3 * nrow + 0.4),
                        hspace=0.75, wspace=0.3)
    for ax, panel in zip(axes, panels):
        ax.plot(panel["values"], panel["delta_chi2"], "o-", ms=2.5, lw=1.0, color="C0")
        ax.axhline(threshold, color="C3", ls="--", lw=0.8)
        ax.axvline(panel["estimate"], color="0.5", lw=0.6)
        for end in (panel["ci95_lower"], panel["ci95_upper"]):
            if end is not None:
                ax.axvline(end, color="C3", lw=0.8)
        ax.set_title(panel["label"], fontsize=7)
        ax.set_xlabel(panel["unit"], fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_ylim(bottom=min(-0.2, min(panel["delta_chi2"], default=0)), top=max(2 * threshold, 1))
        ax.locator_params(nbins=4)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    fig.suptitle("profile likelihoods: 2 dC / s^2 (dashed: 95 % threshold; red lines: interval)", fontsize=9)
    _save(fig, path, dpi)


def hip_knee_map(path, hip_deg, knee_deg, moment_Nm, title: str = "", vmax: float | None = None,
                 label: str = "hip extension moment (N m)") -> None:
    """Contour map of a moment over the hip x knee plane (the 1998 paper's Fig. 3)."""
    fig = _figure((6, 5), constrained=True)
    ax = fig.subplots()
    levels = np.linspace(0, vmax if vmax else max(float(np.nanmax(moment_Nm)), 1.0), 13)
    cs = ax.contourf(hip_deg, knee_deg, moment_Nm, levels=levels, cmap="viridis", extend="both")
    ax.contour(hip_deg, knee_deg, moment_Nm, levels=levels, colors="k", linewidths=0.3)
    fig.colorbar(cs, ax=ax, label=label)
    ax.set_xlabel("hip flexion (deg)")
    ax.set_ylabel("knee flexion (deg)")
    ax.set_title(title)
    _save(fig, path)


def width_comparison(path, muscles, start, fitted, published) -> None:
    """Bar chart of force--length widths: start, fitted and published."""
    fig = _figure((8, 4), constrained=True)
    ax = fig.subplots()
    x = np.arange(len(muscles))
    for k, (values, label) in enumerate(((start, "start"), (fitted, "fitted"), (published, "published"))):
        ax.bar(x + (k - 1) * 0.27, values, width=0.27, label=label, color=f"C{[7, 3, 0][k]}")
    ax.set_xticks(x, [m.replace("_", " ") for m in muscles], rotation=30, ha="right")
    ax.set_ylabel("force-length width (Lceopt)")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    _save(fig, path)


def stretch_trials(path, trials) -> None:
    """Measured force and model forces per trial: ``trials`` = [(name, t, measured, {label: force})]."""
    n = len(trials)
    fig = _figure((9, 2.6 * n), constrained=True)
    axes = fig.subplots(n, 1, squeeze=False)
    for ax, (name, t, measured, models) in zip(axes[:, 0], trials):
        ax.plot(t, measured, color="0.3", lw=1.2, label="measured")
        for k, (label, force) in enumerate(models.items()):
            ax.plot(t, force, lw=1.2, color=f"C{k + 1}", label=label)
        ax.set_title(name)
        ax.set_ylabel("force (N)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[-1, 0].set_xlabel("time (s)")
    _save(fig, path)


def stretch_transients(path, panels, title: str = "") -> None:
    """Fig. 2-like panels around each stretch: ``panels`` = [(name, t, measured, {label: force}, (t0, t1))]."""
    n = len(panels)
    fig = _figure((4.6 * n, 3.6), constrained=True)
    axes = fig.subplots(1, n, squeeze=False)
    for ax, (name, t, measured, models, (t0, t1)) in zip(axes[0], panels):
        m = (t >= t0) & (t <= t1)
        ax.plot(t[m], measured[m], color="0.2", lw=2.0, label="measured")
        for k, (label, force) in enumerate(models.items()):
            ax.plot(t[m], force[m], lw=1.3, color=f"C{k}", label=label)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("force (N)")
    axes[0, -1].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    _save(fig, path)


def estimates_vs_published(path, rows, title: str = "") -> None:
    """Estimates with 95 % intervals as ratios to their published values, one row per parameter.

    ``rows`` = [dict(label, value, published, lower, upper, note)]; ``lower``/``upper`` may be ``None``
    (no interval: at a bound or not identifiable, drawn as an open marker). Log scale, 1 = published.
    """
    n = len(rows)
    height = 1.0 + 0.24 * n  # inches: 0.6 below the axes for the label, 0.4 above for the title
    fig = _figure((7.5, height))
    ax = fig.add_axes((0.36, 0.6 / height, 0.6, (height - 1.0) / height))
    y = np.arange(n)[::-1]
    for yk, r in zip(y, rows):
        ratio = r["value"] / r["published"]
        if r.get("lower") is not None and r.get("upper") is not None:
            lo = max(r["lower"] / r["published"], 1e-3)
            ax.plot([lo, r["upper"] / r["published"]], [yk, yk], color="C0", lw=2)
            ax.plot(ratio, yk, "o", color="C0", ms=5)
        else:
            ax.plot(ratio, yk, "o", mfc="white", color="C3", ms=5)
    ax.axvline(1.0, color="0.4", lw=1, ls="--")
    ax.set_xscale("log")
    ax.xaxis.set_major_locator(FixedLocator([0.125, 0.25, 0.5, 1, 2, 4, 8]))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_yticks(y, [r["label"] for r in rows], fontsize=8)
    ax.set_ylim(-0.7, n - 0.3)
    ax.set_xlabel("estimate / published value (filled: 95 % interval; open: no interval)")
    ax.grid(axis="x", alpha=0.3, which="both")
    if title:
        ax.set_title(title, fontsize=10)
    _save(fig, path, dpi=90)


def task_errors(path, errors: dict, title: str = "") -> None:
    """Grouped bars: ``errors[label][task] = RMS (N m)`` (``None``: no bar), one group per task."""
    labels = list(errors)
    tasks = [t.value for t in TASKS if any(errors[k].get(t.value) is not None for k in labels)]
    fig = _figure((9, 3.6))
    ax = fig.add_axes((0.08, 0.3, 0.9, 0.6))
    width = 0.8 / max(len(labels), 1)
    x = np.arange(len(tasks))
    for k, label in enumerate(labels):
        values = [errors[label].get(t) for t in tasks]
        ax.bar(x + (k - (len(labels) - 1) / 2) * width, [np.nan if v is None else v for v in values], width=width,
               label=label, color=f"C{k % 10}")
    ax.set_xticks(x, [_TASK_TITLES.get(t, t) if isinstance(t, str) else t for t in
                      [next((tt for tt in TASKS if tt.value == t), t) for t in tasks]], rotation=20, ha="right")
    ax.set_ylabel("RMS error (N m)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncols=min(len(labels), 4))
    if title:
        ax.set_title(title, fontsize=10)
    _save(fig, path, dpi=90)


def residual_postures(path, panels: dict, title: str = "") -> None:
    """Residual maps over the two-joint postures: one panel per task, every data point at its two most
    varied joint angles, coloured by its residual (model - measured, N m; one symmetric colour scale).

    ``panels[task] = (x_deg, y_deg, residual_Nm, x_label, y_label)``.
    """
    fig = _figure((10, 10.5))
    axes = fig.subplots(3, 2)
    fig.subplots_adjust(left=0.18, right=0.88, top=0.93, bottom=0.06, hspace=0.38, wspace=0.62)
    values = [np.asarray(p[2]) for p in panels.values() if len(p[2])]
    limit = max((float(np.nanmax(np.abs(v))) for v in values), default=1.0) or 1.0
    mappable = None
    for ax, task in zip(axes.ravel(), TASKS):
        ax.set_title(_TASK_TITLES[task])
        if task not in panels or not len(panels[task][2]):
            ax.axis("off")
            continue
        x, y, r, xl, yl = panels[task]
        mappable = ax.scatter(x, y, c=r, cmap="RdBu_r", vmin=-limit, vmax=limit, s=28, edgecolors="0.3",
                              linewidths=0.3)
        ax.set_xlabel(xl)
        ax.grid(alpha=0.3)
        ax.locator_params(axis="x", nbins=5)
        if isinstance(yl, list):  # one row per subject
            ax.set_yticks(range(len(yl)), [label if len(label) <= 26 else label[:25] + "…" for label in yl], fontsize=7)
            ax.set_ylim(-0.6, len(yl) - 0.4)
        else:
            ax.set_ylabel(yl)
            ax.locator_params(axis="y", nbins=5)
    if mappable is not None:
        fig.colorbar(mappable, cax=fig.add_axes((0.91, 0.25, 0.02, 0.5)), label="model - measured (N m)")
    if title:
        fig.suptitle(title)
    _save(fig, path, dpi=80)


def posture_panels(angles_deg: np.ndarray, tasks, residual_Nm: np.ndarray, subject_index=None,
                   subject_ids=()) -> dict:
    """The panels of :func:`residual_postures`: per task its points' joint angle against the most varied
    other joint angle; where the other joints are held fixed (single sweeps), against the subject
    (``subject_index`` per point, ``subject_ids`` the tick labels), so that subjects do not hide each other."""
    names = ("hip flexion (deg)", "knee flexion (deg)", "ankle dorsiflexion (deg)")
    panels = {}
    for task in TASKS:
        sel = np.array([t is task for t in tasks])
        if not sel.any():
            continue
        q = angles_deg[sel]
        other = max((c for c in range(3) if c != task.joint_index), key=lambda c: float(np.ptp(q[:, c])))
        if np.ptp(q[:, other]) > 0 or subject_index is None:
            panels[task] = (q[:, task.joint_index], q[:, other], residual_Nm[sel], names[task.joint_index],
                            names[other])
        else:
            panels[task] = (q[:, task.joint_index], np.asarray(subject_index)[sel], residual_Nm[sel],
                            names[task.joint_index], list(subject_ids))
    return panels

"""Files of the OpenSim verification: ``osim_verify.json`` and ``osim_verify.png`` beside the export."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fileio import atomic_write_json, commit_item, open_growing_folder


def write_verify(out, record: dict, rows: list) -> Path:
    """Add ``osim_verify.json`` and its figure to the export folder ``out`` (each written whole)."""
    folder = open_growing_folder(Path(out), "osim")
    atomic_write_json(folder / "osim_verify.json", record)
    commit_item(folder, "osim_verify.json")
    _figure(folder / "osim_verify.png", rows, record["muscle_model"])
    commit_item(folder, "osim_verify.png")
    return folder


def _figure(path, rows, kind) -> None:
    """OpenSim's moment against myocal's, one panel per task (the diagonal: agreement)."""
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(2, 3, figsize=(11, 6.5), layout="constrained")
    for ax, (task, q, my, os_, ok) in zip(axes.ravel(), rows):
        ax.plot(my, os_, ".", ms=3, color="C0", label="points")
        ax.plot(my[~ok], np.zeros(int((~ok).sum())), "x", color="C3", label="OpenSim failed")
        lim = [0, max(1.0, float(np.nanmax(np.abs(my))) * 1.05)]
        ax.plot(lim, lim, "k-", lw=0.6)
        ax.set_title(task.value.replace("_", " "))
        ax.set_xlabel("myocal moment_Nm")
        ax.set_ylabel(f"OpenSim ({kind}) moment_Nm")
    axes.ravel()[0].legend(fontsize=7)
    tmp = path.with_name("." + path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)




__all__ = ["write_verify"]

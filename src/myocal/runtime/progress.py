"""What a long command shows while it works: progress bars (tqdm) on a terminal, nothing elsewhere.

A bar appears only when standard error and standard output are both terminals and the command
was not asked to be ``--quiet``: CI logs and redirected output stay clean.  Only the outermost
loop draws one (a loop's refits do not stack bars of their own), and only in the process that
started the command (forked start workers and Dask workers draw none).

:func:`ipopt_progress` turns a bar into CasADi's ``iteration_callback``: one tick per Ipopt
iteration, with the current cost.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager

#: set by the command line: ``quiet`` hides bars; ``force`` draws them anywhere (tests), ``file`` their stream
_settings = {"quiet": False, "force": False, "file": None}
_active = []  # the bars open now, outermost first
_main_pid = os.getpid()


def configure(quiet: bool | None = None, force: bool | None = None, file=None) -> None:
    """Command-line switches: ``quiet`` (no bars); ``force`` and ``file`` draw bars to ``file`` even when it
    is not a terminal (for tests)."""
    if quiet is not None:
        _settings["quiet"] = bool(quiet)
    if force is not None:
        _settings["force"] = bool(force)
        _settings["file"] = file


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError, OSError):
        return False


def bars_enabled() -> bool:
    """Whether a new outermost bar would be drawn here."""
    if _settings["quiet"] or os.getpid() != _main_pid or _active:
        return False
    return _settings["force"] or (_isatty(sys.stderr) and _isatty(sys.stdout))


class Progress:
    """A progress bar, or nothing: ``update(n, **postfix)``, ``write(line)`` (above the bar), ``close()``."""

    def __init__(self, total: int | None, desc: str, unit: str = "it"):
        self.bar = None
        if (total is None or total > 0) and bars_enabled():
            from tqdm import tqdm

            # tqdm's monitor thread would make every parallel_map under a bar serial (forking a process
            # with threads is refused there); a bar needs no monitor
            tqdm.monitor_interval = 0
            forced = _settings["file"] is not None  # a test's buffer: every update drawn, for exact checks
            self.bar = tqdm(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True,
                            file=_settings["file"] or sys.stderr, mininterval=0 if forced else 0.2,
                            miniters=1 if forced else None)

    @property
    def shown(self) -> bool:
        return self.bar is not None

    def update(self, n: int = 1, **postfix) -> None:
        if self.bar is None:
            return
        if postfix:
            self.bar.set_postfix(postfix, refresh=False)
        self.bar.update(n)

    def write(self, line: str) -> None:
        """Print ``line`` without breaking the bar (plain print when there is none)."""
        if self.bar is None:
            print(line, flush=True)
        else:
            self.bar.write(line, file=sys.stdout)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


@contextmanager
def progress(total: int | None, desc: str, unit: str = "it"):
    """``with progress(n, "starts", "start") as bar: ... bar.update(cost=...)``"""
    bar = Progress(total, desc, unit)
    if bar.shown:
        _active.append(bar)
    try:
        yield bar
    finally:
        if bar.shown:
            _active.remove(bar)
        bar.close()


def ipopt_progress(bar: Progress, nx: int, ng: int, np_: int):
    """CasADi nlpsol options that tick ``bar`` once per Ipopt iteration with the current cost (``{}`` when the
    bar is not drawn: no callback, no cost)."""
    if not bar.shown:
        return {}
    import casadi as ca

    sizes = {"x": nx, "f": 1, "g": ng, "lam_x": nx, "lam_g": ng, "lam_p": np_}

    class _Tick(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("myocal_progress", {})

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "ret"

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(sizes.get(ca.nlpsol_out(i), 0), 1)

        def eval(self, args):
            bar.update(1, cost=f"{float(args[1]):.6g}")
            return [0]

    tick = _Tick()
    bar.callback = tick  # CasADi holds a borrowed reference: the Python object must outlive the solver
    return {"iteration_callback": tick, "iteration_callback_ignore_errors": True}


__all__ = ["configure", "progress", "Progress", "ipopt_progress", "bars_enabled"]

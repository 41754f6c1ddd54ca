"""Modules of myocal 0.1's flat layout, and where they went (a FutureWarning says so).

``import myocal.leg`` still works: it gives a stand-in module whose names come from the new
modules (``myocal.leg.isometric_moments`` from :mod:`myocal.isometric.moments`, and so on),
so old scripts run and are told where to look.  New code should import the new names
(README, "Architecture").  What changed its meaning is not aliased: ``myocal.stretch.simulate``
now takes a :class:`~myocal.muscle.model.MuscleModel` record (e.g. ``myocal.muscle.hill.MODEL``)
where it took the old ``dynamics(kind)`` object.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import types
import warnings

#: old module -> (new modules searched in order, renamed names "module:name", a note)
MOVED = {
    "myocal.leg": (("myocal.body.leg", "myocal.isometric.moments"), {}, "forward moments: myocal.isometric.moments"),
    "myocal.architecture": (("myocal.body.architecture",), {}, ""),
    "myocal.equilibrium": (("myocal.numerics.equilibrium",), {}, ""),
    "myocal.prediction": (("myocal.isometric.moments", "myocal.body.parameter_sets"), {},
                          "parameter sets: myocal.body.parameter_sets"),
    "myocal.subjects": (("myocal.isometric.subjects",), {}, ""),
    "myocal.problem": (("myocal.isometric.problem",), {}, ""),
    "myocal.identification": (("myocal.isometric.identification", "myocal.isometric.solve",
                               "myocal.isometric.resolution", "myocal.isometric.assembly", "myocal.isometric.nlp",
                               "myocal.isometric.profile"), {},
                              "split by job: myocal.isometric.resolution, assembly, nlp, solve, profile"),
    "myocal.effects": (("myocal.isometric.effects",), {"EFFECTS": "myocal.isometric.effects:CANDIDATES"}, ""),
    "myocal.loop": (("myocal.isometric.loop",), {}, ""),
    "myocal.synth": (("myocal.isometric.synth",), {}, ""),
    "myocal.codegen": (("myocal.export.codegen", "myocal.reports.fit"), {}, "fit.json: myocal.reports.fit"),
    "myocal.plots": (("myocal.reports.plots",), {}, ""),
    "myocal.fit_report": (("myocal.reports.fit",), {}, ""),
    "myocal.loop_report": (("myocal.reports.loop",), {}, ""),
    "myocal.moments_report": (("myocal.reports.moments",), {}, ""),
    "myocal.compare": (("myocal.reports.compare",), {}, ""),
    "myocal.stretch_fit": (("myocal.stretch.calibration", "myocal.stretch.simulation", "myocal.stretch.metrics",
                            "myocal.stretch.trials", "myocal.reports.stretch"),
                           {"errors": "myocal.stretch.metrics:trial_errors"}, "params.json: myocal.reports.stretch"),
    "myocal.stretch_study": (("myocal.stretch.study", "myocal.reports.stretch"),
                             {"run_study": "myocal.reports.stretch:write_study"},
                             "run_study(calibration, prediction, out, ...) is myocal.reports.stretch.write_study"),
}


class _Moved(types.ModuleType):
    """Stand-in for an old module: every name is looked up in the new modules."""

    def __init__(self, name: str):
        super().__init__(name)
        self._targets, self._renamed, _ = MOVED[name]
        self.__doc__ = f"Moved: see {', '.join(self._targets)}."

    def __getattr__(self, attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        if attr in self._renamed:
            module, _, new = self._renamed[attr].partition(":")
            return getattr(importlib.import_module(module), new)
        for module in self._targets:
            target = importlib.import_module(module)
            if hasattr(target, attr):
                return getattr(target, attr)
        raise AttributeError(f"{self.__name__}.{attr} is gone; look in {', '.join(self._targets)} "
                             "(README, Architecture)")

    def __dir__(self):
        return sorted({n for m in self._targets for n in dir(importlib.import_module(m))} | set(self._renamed))


class _Loader(importlib.abc.Loader):
    def create_module(self, spec):
        return _Moved(spec.name)

    def exec_module(self, module):
        pass


class MovedFinder(importlib.abc.MetaPathFinder):
    """Resolves an old module name to its stand-in, with a FutureWarning that says where it went."""

    def find_spec(self, name, path=None, target=None):
        if name not in MOVED:
            return None
        targets, _, note = MOVED[name]
        warnings.warn(f"{name} moved to {targets[0]}" + (f" ({note})" if note else ""), FutureWarning, stacklevel=2)
        return importlib.util.spec_from_loader(name, _Loader())


def install() -> None:
    if not any(isinstance(f, MovedFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, MovedFinder())

"""Modules of myocal 0.1's flat layout, and where they went (a DeprecationWarning says so).

``import myocal.leg`` still works and gives :mod:`myocal.body.leg`; new code should import
the new names (README, "Architecture").
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

MOVED = {
    "myocal.leg": ("myocal.body.leg", "forward moments: myocal.isometric.moments"),
    "myocal.architecture": ("myocal.body.architecture", ""),
    "myocal.equilibrium": ("myocal.numerics.equilibrium", ""),
    "myocal.prediction": ("myocal.isometric.moments", "parameter_set: myocal.body.parameter_sets"),
    "myocal.subjects": ("myocal.isometric.subjects", ""),
    "myocal.problem": ("myocal.isometric.problem", ""),
    "myocal.identification": ("myocal.isometric.identification", ""),
    "myocal.effects": ("myocal.isometric.effects", ""),
    "myocal.loop": ("myocal.isometric.loop", ""),
    "myocal.synth": ("myocal.isometric.synth", ""),
    "myocal.codegen": ("myocal.export.codegen", "fit.json reading: myocal.reports.fit.leg_from_fit"),
    "myocal.plots": ("myocal.reports.plots", ""),
    "myocal.fit_report": ("myocal.reports.fit", ""),
    "myocal.loop_report": ("myocal.reports.loop", ""),
    "myocal.moments_report": ("myocal.reports.moments", ""),
    "myocal.compare": ("myocal.reports.compare", ""),
    "myocal.stretch_fit": ("myocal.stretch.calibration", "params.json: myocal.reports.stretch"),
    "myocal.stretch_study": ("myocal.stretch.study", ""),
}


class _Alias(importlib.abc.Loader):
    def __init__(self, target: str):
        self.target = target

    def create_module(self, spec):
        return importlib.import_module(self.target)

    def exec_module(self, module):
        pass


class MovedFinder(importlib.abc.MetaPathFinder):
    """Resolves an old module name to its new module, with a DeprecationWarning."""

    def find_spec(self, name, path=None, target=None):
        if name not in MOVED:
            return None
        new, note = MOVED[name]
        warnings.warn(f"{name} moved to {new}" + (f" ({note})" if note else ""), DeprecationWarning, stacklevel=3)
        return importlib.util.spec_from_loader(name, _Alias(new))


def install() -> None:
    if not any(isinstance(f, MovedFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, MovedFinder())

"""Muscle physics: elements and models as pure functions from CasADi symbols to CasADi expressions.

One module per physical element:

* :mod:`~myocal.muscle.force_length` -- contractile element (CE) force--length
* :mod:`~myocal.muscle.force_velocity` -- CE force--velocity (McLean et al. 2003)
* :mod:`~myocal.muscle.elastic` -- parallel (PEE) and series (SEE) elastic elements
* :mod:`~myocal.muscle.activation` -- activation dynamics (He et al. 1991)
* :mod:`~myocal.muscle.pennation` -- constant-volume pennation

and one module per muscle model, each exporting one :class:`~myocal.muscle.model.MuscleModel`
record ``MODEL`` (registered on import):

* :mod:`~myocal.muscle.hill` -- the three-element Hill model (``hill``)
* :mod:`~myocal.muscle.titin` -- Hill plus a titin-like history element (``hill+titin``)
* :mod:`~myocal.muscle.crossbridge` -- Zahalak's distribution-moment model (``dm``)

:mod:`~myocal.muscle.model` defines the record and the registry.  None of these build a
solver, read a file or print.
"""

from . import crossbridge, hill, titin  # noqa: F401  (registers the shipped models)
from .model import MuscleModel, Parameter, State, model_for, register, registered

__all__ = ["MuscleModel", "Parameter", "State", "model_for", "register", "registered", "hill", "titin",
           "crossbridge"]

"""Numerics: solvers that evaluate the physics' CasADi functions and define none of their own.

* :mod:`~myocal.numerics.equilibrium` -- the isometric Hill equilibrium (one specification,
  shared with the generated C driver);
* :mod:`~myocal.numerics.integration` -- implicit (backward Euler) time integration of any
  :class:`~myocal.muscle.model.MuscleModel`, and its resting state.
"""

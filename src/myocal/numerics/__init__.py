"""Numerics: solvers that evaluate the physics' CasADi functions and define none of their own.

* :mod:`~myocal.numerics.equilibrium` -- the isometric Hill equilibrium (one specification,
  shared with the generated C driver);
* :mod:`~myocal.numerics.integration` -- implicit (backward Euler) time integration of any
  :class:`~myocal.muscle.model.MuscleModel`, and its resting state;
* :mod:`~myocal.numerics.structured` -- exact derivatives of an NLP of many small elements;
* :mod:`~myocal.numerics.ipopt` -- Ipopt's options: the defaults of every NLP, users' options checked.

How the computations run (worker processes, Dask, progress bars, compiled functions) is
:mod:`myocal.runtime`'s.
"""

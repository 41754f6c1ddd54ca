"""Muscle elements as pure functions from CasADi symbols to CasADi expressions.

One module per physical element:

* :mod:`~myocal.muscle.force_length` -- contractile element (CE) force--length
* :mod:`~myocal.muscle.force_velocity` -- CE force--velocity (McLean et al. 2003)
* :mod:`~myocal.muscle.elastic` -- parallel (PEE) and series (SEE) elastic elements
* :mod:`~myocal.muscle.activation` -- activation dynamics (He et al. 1991)
* :mod:`~myocal.muscle.pennation` -- constant-volume pennation
* :mod:`~myocal.muscle.hill` -- the three-element Hill model's implicit state equation

None of these build a solver, read a file or print.
"""

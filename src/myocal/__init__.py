"""myocal: build, calibrate and check models of human muscle.

Physics lives in :mod:`myocal.muscle` (pure CasADi expressions, one module per
element) and :mod:`myocal.architecture` (morphology scaling); the eight-muscle leg
is :mod:`myocal.leg`; numerics (equilibrium solver), I/O and plots live apart.
"""

__version__ = "0.1.0"

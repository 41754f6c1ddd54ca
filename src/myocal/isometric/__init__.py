"""Isometric identification: subjects, the forward moment model, problem files, the NLP, the loop.

* :mod:`~myocal.isometric.subjects` -- subject folders (``subject.toml``, ``isometric.csv``);
* :mod:`~myocal.isometric.moments` -- maximal isometric moments of the leg (forward model);
* :mod:`~myocal.isometric.problem` -- problem files (``problems/*.toml``);
* :mod:`~myocal.isometric.identification` -- the identification as one Ipopt NLP;
* :mod:`~myocal.isometric.effects` -- candidate effects (extensions of that NLP);
* :mod:`~myocal.isometric.loop` -- residual analysis, score tests, refits, held-out errors;
* :mod:`~myocal.isometric.synth` -- generated subjects with planted effects.

The isometric leg is Hill-only: the NLP's equilibrium constraints are the Hill model's
isometric force balance (:func:`myocal.muscle.hill.isometric_function`).
"""

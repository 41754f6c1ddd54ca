"""The body: the eight-muscle leg (data, paths, parameter sets, morphology scaling), no numerics.

* :mod:`~myocal.body.leg` -- joints, tasks, muscles and their constant-moment-arm paths, the
  leg's parameter vector and its CasADi state and isometric functions;
* :mod:`~myocal.body.architecture` -- morphology: sarcomeres, PCSA and stress to Lceopt, Fmax;
* :mod:`~myocal.body.parameter_sets` -- the named parameter sets (published, theoretical, files).
"""

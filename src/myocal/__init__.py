"""myocal: build, calibrate and check models of human muscle.

The folders are the architecture (the documentation's "Architecture" page); each layer imports only from
the layers below it:

* :mod:`myocal.muscle` -- physics: muscle elements and the muscle-model records;
* :mod:`myocal.body` -- the eight-muscle leg: data, paths, parameter sets, morphology;
* :mod:`myocal.runtime` -- process plumbing: worker processes, Dask, progress, compiled functions;
* :mod:`myocal.numerics` -- equilibrium, time integration, structured derivatives, Ipopt's options;
* :mod:`myocal.isometric`, :mod:`myocal.stretch`, :mod:`myocal.export` -- the capabilities:
  isometric identification and the residual loop, stretch experiments, C code;
* :mod:`myocal.reports` -- one reader/writer per result file, markdown, figures;
* :mod:`myocal.cli` -- the command line.
"""

__version__ = "0.3.0"

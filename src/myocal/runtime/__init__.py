"""Process plumbing: how myocal's computations run, not what they compute.

* :mod:`myocal.runtime.parallel` -- independent solves in forked worker processes, identical to serial;
* :mod:`myocal.runtime.cluster` -- the same on a Dask cluster (``myocal cohort``);
* :mod:`myocal.runtime.progress` -- progress bars on a terminal only, Ipopt's iterations among them;
* :mod:`myocal.runtime.memory` -- the process's heap kept for MUMPS's work arrays;
* :mod:`myocal.runtime.compiled` -- small CasADi functions compiled to C and cached.

Nothing here knows muscles or fits: the layers above hand it functions and data.
"""

"""Export: C code of the state equations and the isometric equilibrium, and its verification.

* :mod:`~myocal.export.codegen` -- generate, build and load the C library (``myocal codegen``);
* :mod:`~myocal.export.verify` -- compare the compiled library with Python on a wide grid.
"""

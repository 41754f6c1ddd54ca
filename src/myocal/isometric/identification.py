"""Parameter identification as one Ipopt NLP (simultaneous formulation): the public interface.

The work is done in four rooms, one job each:

- :mod:`myocal.isometric.resolution`: the problem file and the subjects resolved into an
  :class:`Identification` (free parameters with bounds, scales and priors; weights; the checks of
  the declared noise and of duplicated data);
- :mod:`myocal.isometric.assembly` (and :mod:`myocal.isometric.mapped` for many subjects): the NLP,
  with the equilibrium fibre lengths as decision variables and their force balances as equality
  constraints, its exact derivatives formed per element type; :mod:`myocal.isometric.nlp` keeps it
  with the identification, with its Ipopt solvers;
- :mod:`myocal.isometric.solve`: the multistart, the branch repairs, the result (:class:`FitResult`)
  with its uncertainty and warnings;
- :mod:`myocal.isometric.profile`: the profile likelihood of a result.

A user's script needs only what this module names::

    from myocal.isometric.identification import resolve, solve
    from myocal.isometric.problem import load_problem

    result = solve(resolve(load_problem("problems/width_slack.toml")), verbose=False)
    print(result.status, result.rms_Nm(), result.value("fiber_width"))
"""

from __future__ import annotations

from .assembly import assemble
from .nlp import compiled
from .profile import profile_likelihood
from .resolution import FreeParameter, Identification, noise_sd_Nm, resolve
from .solve import FitResult, nlp_parameters, solve, solve_each

__all__ = ["FreeParameter", "Identification", "resolve", "assemble", "compiled", "solve", "solve_each",
           "profile_likelihood", "nlp_parameters", "noise_sd_Nm", "FitResult"]

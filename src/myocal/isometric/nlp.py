"""The NLP of an identification, assembled once and kept with it (point by point or mapped over subjects),
its Ipopt solvers, and the equilibrium start of a parameter vector."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..muscle import hill
from ..numerics.equilibrium import solve_isometric
from ..numerics.ipopt import single_threaded_blas
from . import mapped
from .assembly import Assembly, MAX_TEMPLATES, _projected, assemble, bind, structure_key
from .resolution import Identification


def compiled_from_template(ident: Identification, templates: dict) -> Assembly:
    """The assembly of a one-subject identification, bound from the template of its structure in
    ``templates`` (built from this subject and added when there is none): a cohort's workers build the NLP
    and its solvers once and reuse them for every subject measured the same way."""
    key = structure_key(ident)
    template = templates.get(key)
    asm = assemble(ident, template=True) if template is None else bind(template, ident)
    templates[key] = asm.template
    while len(templates) > MAX_TEMPLATES:
        templates.pop(next(iter(templates)))
    ident._cache.clear()
    ident._cache.update(assembly=asm, fingerprint=_fingerprint(ident))
    return asm


def _fingerprint(ident: Identification) -> tuple:
    """What the assembled NLP depends on: a change (the object mutated) rebuilds it."""
    spec = ident.spec
    ranges = None if ident.ranges is None else tuple(sorted(ident.ranges.items()))
    return (tuple(ident.free), tuple(id(e) for e in ident.effects), tuple(id(s) for s in ident.subjects), ranges,
            id(ident.leg), spec.options, spec.constraints, spec.weighting, spec.noise_sd_Nm, spec.noise_sd_relative,
            spec.noise_sd_from_data,
            repr(sorted(spec.ipopt.items())), spec.starts, spec.seed)


def compiled(ident: Identification) -> Assembly:
    """The identification's NLP, assembled on first use and kept with it (rebuilt if it was changed since)."""
    fingerprint, cache = _fingerprint(ident), ident._cache
    if "fingerprint" in cache and cache["fingerprint"] != fingerprint:
        cache.clear()  # changed since: its solvers and remembered extensions are stale too
    if cache.get("fingerprint") != fingerprint:
        cache["assembly"] = mapped.assemble_mapped(ident) if mapped.applies(ident) else assemble(ident)
        cache["fingerprint"] = fingerprint
    return cache["assembly"]


def _solver(ident: Identification, asm: Assembly, options: dict):
    """An Ipopt solver of the NLP for these options, created once per assembly (and so per
    identification, or per template for the assemblies bound from one)."""
    key = tuple(sorted((k, repr(v)) for k, v in options.items()))
    if key not in asm.solvers:
        single_threaded_blas()
        # every solver of the NLP (other Ipopt options: warm starts, a tighter tolerance) takes the
        # derivatives formed once from its structure; a limited-memory one takes no Hessian
        derivatives = asm.derivatives.for_solver(options)
        # no gradient of the Lagrangian in x and p: it serves only lam_p, which nothing here reads, and its
        # reverse sweep over the whole graph was most of the solver's creation (bench/README.md)
        asm.solvers[key] = ca.nlpsol("identification", "ipopt", asm.nlp,
                                     {"ipopt": options, "print_time": False, "no_nlp_grad": True,
                                      "calc_lam_p": False, **derivatives})
    return asm.solvers[key]


def equilibrium_start(ident: Identification, asm: Assembly, z, projected: bool = False) -> np.ndarray | None:
    """``[z; lce]`` with every equilibrium solved by the forward solver, or None if one fails; ``projected``:
    each length moved into its operating range (a start for the NLP, no longer the forward model's)."""
    fn = hill.isometric_function(ident.spec.options.force_length, ident.spec.options.parallel_elastic)
    a, lm, P = (np.asarray(v) for v in asm.pair_inputs_fn(z))
    eq = solve_isometric(fn, a.ravel(), lm.ravel(), P)
    if not eq.converged.all():
        return None
    n = asm.n_free
    return np.concatenate([z, _projected(eq.fiber_length, asm.lbx[n:], asm.ubx[n:]) if projected else eq.fiber_length])

"""A shared fit of many subjects, built once per measurement design and mapped over its subjects.

The NLP of a shared fit (widths and slacks shared, strengths per subject) is a sum over subjects:
subject ``s`` contributes the errors of its points and the equilibria of its pairs, functions of
its own variables ``x_s = [shared z; its own z; its fibre lengths]`` and its data ``d_s`` (height
factor, postures, measured moments, weights) alone:

    f = sum_s f_s(x_s, d_s),   g = [g_1; ...; g_n],   x_s = E_s x  (E_s selects x_s from x).

Subjects measured in the same tasks, with the same kind of free parameters, have the same
``f_s`` and ``g_s`` up to their data, which is what a cohort's one-subject template NLP
(:func:`~myocal.isometric.assembly.assemble` with ``template=True``) already is.  So every
derivative Ipopt needs is the template's, formed once (SX, exact) and mapped over the subjects:

    grad f = sum_s E_s' grad f_s,   J_g = [dg_s/dx_s E_s]_s,
    H_L = sum_s E_s' H_s(x_s, d_s, sigma, lambda_s) E_s,

with ``H_s`` the template's exact Lagrangian Hessian; the selections become constant index lists
and one sparse summation.  A shared parameter's prior is counted once (at the first subject: its
weight is zero in the others' copies).  Effects (the loop's candidates) enter every template as in
the expanded NLP: their shared and per-subject parameters are among each subject's own variables, and
their hooks see the whole fit's joint ranges (``Identification.ranges``) and no subject (a hook's
expressions must be every subject's, through its data).  The build is one template per design plus
index arithmetic, where one expanded graph of every (point, muscle) pair grew faster than the
subjects (bench/README.md has the times).  Mathematically the same NLP as the
expanded one (tested to rounding: ``tests/test_mapped.py``); used from :data:`MAPPED_MIN_SUBJECTS`
subjects on.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..muscle import hill
from ..numerics.equilibrium import solve_isometric
from ..numerics.structured import _nonzeros, _placed, _summed, _triplets
from .assembly import (Assembly, _Derivatives, assemble, declared_start, structure_key, subject_data,
                       variable_bounds)
from .resolution import Identification, task_weights

#: Subjects from which a fit is built by :func:`assemble_mapped`.  Below, the expanded
#: graph builds in a fraction of a second (4 subjects: 0.21 s), and the shipped fit and loop keep their
#: numbers to the bit: the two NLPs agree to rounding, not to the bit, and built mapped the shipped
#: fit's optimum agreed to 1e-11 while one random start ended at its iteration limit instead of
#: converging, and the loop's later rounds went another way.
MAPPED_MIN_SUBJECTS = 8


def applies(ident: Identification) -> bool:
    """Whether ``ident`` is built by :func:`assemble_mapped`."""
    return len(ident.subjects) >= MAPPED_MIN_SUBJECTS


def _one(ident: Identification, subject, ranges: dict) -> Identification:
    """``subject``'s part of the fit as a one-subject identification: the shared and its own free
    parameters, the fit's effects, and the fit's joint ranges for their hooks (as in the expanded NLP).
    Subjects whose parts have one :func:`~myocal.isometric.assembly.structure_key` share a template."""
    own = [f for f in ident.free if f.subject in (None, subject.id)]
    return Identification(ident.spec, ident.leg, [subject], own, list(ident.effects), ranges=ranges)


class _Group:
    """The subjects of one design: their template and where their variables, parameters and rows are."""

    def __init__(self, ident: Identification, members: list, parts: list, n_points: int):
        self.members = members  #: subject indices, in the fit's order
        free_index = {id(f): j for j, f in enumerate(ident.free)}
        self.template = assemble(parts[0], template=True).template
        self.n_local, self.n_pairs = len(parts[0].free), self.template.n_lce
        self.n_points = len(parts[0].subjects[0].data)
        # n_local x n
        self.free = np.array([[free_index[id(f)] for f in part.free] for part in parts], dtype=np.int64).T
        self.shared_prior = [f.subject is None for f in parts[0].free]
        self.data = np.column_stack([subject_data(part, part.subjects[0]) for part in parts])
        self.n_points_total = n_points

    def place(self, point_offset: np.ndarray, pair_offset: np.ndarray, n_free: int) -> None:
        """Global indices of every subject's points, pairs and variables (``x = [z; lce]``)."""
        points = point_offset[self.members][None, :] + np.arange(self.n_points)[:, None]
        pairs = pair_offset[self.members][None, :] + np.arange(self.n_pairs)[:, None]
        self.points, self.pairs = points, pairs  # local rows x subjects
        self.variables = np.vstack([self.free, n_free + pairs])
        n_all = self.n_points_total + 2 * n_free
        weight = self.n_points_total + self.free
        # a shared parameter's prior counts once: in the copy of the fit's first subject; the others read
        # the zero appended to the NLP parameter
        for k, shared in enumerate(self.shared_prior):
            if shared:
                weight[k, np.array(self.members) != 0] = n_all
        self.parameters = np.vstack([points, weight, self.n_points_total + n_free + self.free])

    def columns(self, vector: ca.MX, index: np.ndarray) -> ca.MX:
        """``vector`` gathered subject by subject into a (local size x subjects) matrix."""
        return ca.reshape(vector[index.ravel(order="F").tolist()], index.shape[0], index.shape[1])

    def mapped(self, fn: ca.Function) -> ca.Function:
        """A template function evaluated for every subject of the group, one column each."""
        return fn.map(len(self.members), "serial")


def _inverse(index: list, size: int) -> list | None:
    """Where each global row (or column) is among entries given group by group (``index``: each group's
    global row of each entry, local rows x subjects), or None when they are already in order."""
    order = np.concatenate([np.asarray(i).ravel(order="F") for i in index])
    if np.array_equal(order, np.arange(size)):
        return None
    inverse = np.empty(size, dtype=np.int64)
    inverse[order] = np.arange(size)
    return inverse.tolist()


def _in_order(parts: list, index: list, size: int) -> ca.MX:
    """Rows given group by group (a (local rows x subjects) matrix each) in the fit's order."""
    stacked, inverse = ca.vertcat(*[ca.vec(p) for p in parts]), _inverse(index, size)
    return stacked if inverse is None else stacked[inverse]


def _columns_in_order(parts: list, index: list, size: int) -> ca.MX:
    """Columns given group by group (subject after subject) in the fit's order."""
    stacked, inverse = ca.horzcat(*parts), _inverse(index, size)
    return stacked if inverse is None else stacked[:, inverse]


def assemble_mapped(ident: Identification) -> Assembly:
    """The identification's NLP and its functions from one template per design, mapped over the
    subjects (module docstring): the same :class:`~myocal.isometric.assembly.Assembly` as
    :func:`~myocal.isometric.assembly.assemble` gives, variables and rows in the same order."""
    subjects, n_free = ident.subjects, len(ident.free)
    ranges = ident.joint_ranges()
    parts = [_one(ident, subject, ranges) for subject in subjects]
    designs: dict = {}
    for s, part in enumerate(parts):
        designs.setdefault(structure_key(part), []).append(s)
    n_points = sum(len(s.data) for s in subjects)
    groups = [_Group(ident, members, [parts[s] for s in members], n_points) for members in designs.values()]
    pairs_of = np.zeros(len(subjects), dtype=np.int64)
    for g in groups:
        pairs_of[g.members] = g.n_pairs
    point_offset = np.concatenate([[0], np.cumsum([len(s.data) for s in subjects])[:-1]]).astype(np.int64)
    pair_offset = np.concatenate([[0], np.cumsum(pairs_of)[:-1]]).astype(np.int64)
    K = int(pairs_of.sum())
    for g in groups:
        g.place(point_offset, pair_offset, n_free)
    N = n_free + K
    x, p = ca.MX.sym("x", N), ca.MX.sym("p", n_points + 2 * n_free)
    z = ca.MX.sym("z", n_free)
    p_read = ca.vertcat(p, 0)
    X = [g.columns(x, g.variables) for g in groups]
    Z = [g.columns(z, g.free) for g in groups]
    P = [ca.vertcat(g.columns(p_read, g.parameters), ca.DM(g.data)) for g in groups]
    D = [ca.DM(g.data) for g in groups]
    points = [g.points for g in groups]
    pairs = [g.pairs for g in groups]

    def rows(name: str, index: list, size: int) -> ca.MX:
        """A template's per-point (or per-pair) function of every subject, in the fit's order."""
        return _in_order([g.mapped(getattr(g.template, name))(Xg, Dg) for g, Xg, Dg in zip(groups, X, D)], index,
                         size)

    f = 0
    for g, Xg, Pg in zip(groups, X, P):
        nlp = g.template.nlp
        f = f + ca.sum2(g.mapped(ca.Function("subject_f", [nlp["x"], nlp["p"]], [nlp["f"]]))(Xg, Pg))
    # the constraints row block by row block over all pairs, as the expanded NLP has them: a template's
    # local rows are its blocks over its own pairs, placed at block b x K + the pair's global index
    n_blocks = len(ident.spec.constraints.rows(ident.spec.options.parallel_elastic))
    constraint_rows = [np.vstack([b * K + g.pairs for b in range(n_blocks)]) for g in groups]
    g_all = rows("nlp_g_fn", constraint_rows, n_blocks * K)
    nlp = {"x": x, "f": f, "g": g_all, "p": p}

    def jacobian(which: int, rows: list, n_rows: int) -> ca.MX:
        """The template's error (0) or equilibrium (1) Jacobian of every subject, placed."""
        return _joined([(g.mapped(g.template.jacobian_fns[which])(Xg, Dg), g.template.jacobian_fns[which].sparsity_out(0),
                         rows_g, g.variables) for g, Xg, Dg, rows_g in zip(groups, X, D, rows)], (n_rows, N))

    def first():
        grads, jacs = [], []
        for g, Xg, Pg, rows_g in zip(groups, X, P, constraint_rows):
            d = g.template.derivatives.first()
            _, grad = g.mapped(d["grad_f"])(Xg, Pg)
            grads.append((grad, g.variables))
            _, J = g.mapped(d["jac_g"])(Xg, Pg)
            jacs.append((J, d["jac_g"].sparsity_out(1), rows_g, g.variables))
        grad_f = ca.densify(_gathered_sum(grads, N))
        return {"grad_f": ca.Function("nlp_grad_f", [x, p], [f, grad_f], ["x", "p"], ["f", "grad_f_x"]),
                "jac_g": ca.Function("nlp_jac_g", [x, p], [g_all, _joined(jacs, (n_blocks * K, N))], ["x", "p"],
                                     ["g", "jac_g_x"])}

    def hessian():
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_blocks * K)
        values, upper_rows, upper_cols = [], [], []
        for g, Xg, Pg, rows_g in zip(groups, X, P, constraint_rows):
            hess = g.template.derivatives.hessian()
            gr, gc = _triplets(hess.sparsity_out(0), g.variables, g.variables)
            values.append(_nonzeros(g.mapped(hess)(Xg, Pg, lam_f, g.columns(lam_g, rows_g))))
            upper_rows.append(np.minimum(gr, gc))  # the upper triangle, whatever the local order
            upper_cols.append(np.maximum(gr, gc))
        # shared parameters' entries (every subject has them) are added
        H = _summed(ca.vertcat(*values), np.concatenate(upper_rows), np.concatenate(upper_cols), (N, N))
        return ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                           ["triu_hess_gamma_x_x"])

    def pair_inputs():
        outs = [g.mapped(g.template.pair_inputs_fn)(Zg, Dg) for g, Zg, Dg in zip(groups, Z, D)]
        return [_columns_in_order([o[k] for o in outs], pairs, K) for k in range(3)]

    a_row, lm_row, P_pairs = pair_inputs()
    moment, error = rows("moment_fn", points, n_points), rows("error_fn", points, n_points)
    J_error, J_g = jacobian(0, points, n_points), jacobian(1, pairs, K)
    functions = {
        "moment_fn": ca.Function("moments", [x], [moment]),
        "error_fn": ca.Function("errors", [x], [error]),
        "constraint_fn": ca.Function("equilibria", [x], [rows("constraint_fn", pairs, K)]),
        "nlp_g_fn": ca.Function("constraints", [x], [g_all]),
        "parameter_fn": ca.Function("pair_parameters", [z], [P_pairs]),
        "pair_inputs_fn": ca.Function("pair_inputs", [z], [a_row, lm_row, P_pairs]),
        "jacobian_fns": (ca.Function("jerr", [x], [J_error]), ca.Function("jg", [x], [J_g])),
        "derivatives": _Derivatives(first, hessian)}
    free = ident.free
    z0 = np.array([fr.start / fr.scale for fr in free])
    a0, lm0, P0 = (np.asarray(v) for v in functions["pair_inputs_fn"](z0))
    fn = hill.isometric_function(ident.spec.options.force_length, ident.spec.options.parallel_elastic)
    eq = solve_isometric(fn, a0.ravel(), lm0.ravel(), P0)
    muscle, active = np.empty(K, dtype=object), np.zeros(K, dtype=bool)
    for g in groups:
        muscle[g.pairs.ravel(order="F")] = np.tile(g.template.pair_muscle, len(g.members))
        active[g.pairs.ravel(order="F")] = np.tile(g.template.pair_active, len(g.members))
    lbx, ubx = variable_bounds(ident, active)
    lbg, ubg = ident.spec.constraints.constraint_bounds(active, ident.spec.options.parallel_elastic)
    return Assembly(
        nlp=nlp, n_free=n_free, n_lce=K, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, pair_active=active,
        x0=declared_start(z0, eq, lbx, ubx),
        point_subject=np.repeat(np.arange(len(subjects)), [len(s.data) for s in subjects]),
        measured=np.concatenate([np.asarray(s.data.moment_Nm, float) for s in subjects]),
        weights=np.concatenate([task_weights(s, ident.spec.weighting, ident.spec) for s in subjects]),
        pair_a=a0.ravel(), pair_lm=lm0.ravel(), start_converged=bool(eq.converged.all()),
        pair_muscle=muscle.astype(str), **functions)


def _gathered_sum(parts: list, n: int) -> ca.MX:
    """``sum_s E_s' v_s``: every subject's local vector (columns of a part) added into the global one."""
    values = ca.vertcat(*[ca.vec(v) for v, _ in parts])
    rows = np.concatenate([idx.ravel(order="F") for _, idx in parts])
    return _summed(values, rows, np.zeros(rows.size, dtype=np.int64), (n, 1))


def _joined(parts: list, shape) -> ca.MX:
    """Mapped local Jacobians (``J`` of local ``sparsity``; local rows to ``rows``, local variables to
    ``variables``, one column per subject) as one global sparse matrix."""
    values, gr, gc = [], [], []
    for J, sparsity, rows, variables in parts:
        r, c = _triplets(sparsity, rows, variables)
        values.append(_nonzeros(J))
        gr.append(r)
        gc.append(c)
    return _placed(ca.vertcat(*values), np.concatenate(gr), np.concatenate(gc), shape)


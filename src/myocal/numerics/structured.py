"""Exact derivatives of an NLP assembled from many small elements that share a few variables.

A collocation or equilibrium NLP is a sum of small pieces: one backward-Euler step, one posture's
force balance.  Each piece (an *element*) is a small function of its own local variables ``y``
(a few nodes' states and the shared model parameters) and constant data ``d``::

    c_e = c(y_e, d_e)   (constraint rows, imposed = 0),     q_e = q(y_e, d_e)   (outputs),

and the objective is a weighted least-squares fit of linear combinations of the outputs::

    f = sum_i W_i (A q - b)_i^2.

Given the assembled graph, CasADi forms the Hessian of the Lagrangian by star colouring, which
is quadratic in the number of nodes that share the parameters: the dense parameter rows make it
36 s of a 38 s build for 15 000 steps sharing 11 parameters.  Here every derivative is formed
once per element *type* (SX, exact) and mapped over its elements, and the global matrices are
assembled by constant index lists and a sparse summation matrix::

    J_g  = the element Jacobians dc_e/dy_e, placed (each row of g belongs to one element);
    grad f = 2 J_q' A' W (A q - b);
    H_L  = sum_e P_e' Hess_y(lambda_e' c_e + mu_e' q_e) P_e + 2 sigma J_q' A' W A J_q,
           mu = 2 sigma A' W (A q - b),

which is the exact Hessian of ``sigma f + lambda' g`` (f is quadratic in q, so its curvature is
the Gauss-Newton term plus the outputs' own curvature weighted by mu).  Only the upper triangle
is kept, as Ipopt takes it.  Numerics only: what the elements mean is the caller's.

:class:`LiftedElements` is the same idea for elements whose inputs are not variables but cheap
expressions of them (an isometric fit's muscle parameters, activations and lengths as functions
of the fitted parameters and effects): the chain rule through the lifting map's sparse Jacobian,
plus that map's own curvature.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np


@dataclass
class ElementGroup:
    """Elements of one type: ``function(y, d) -> (c, q)`` (SX), mapped over ``count`` elements.

    ``variables`` (m x count, int): the global index of each local variable of each element;
    ``data`` (n_data x count): each element's constants.
    """

    function: ca.Function
    variables: np.ndarray
    data: np.ndarray

    def __post_init__(self):
        self.variables = np.atleast_2d(np.asarray(self.variables, dtype=np.int64))
        self.data = np.atleast_2d(np.asarray(self.data, dtype=float))
        fn = self.function
        if fn.n_in() != 2 or fn.n_out() != 2:
            raise ValueError(f"{fn.name()}: an element function maps (y, d) to (c, q)")
        if self.variables.shape[0] != fn.size1_in(0):
            raise ValueError(f"{fn.name()}: {fn.size1_in(0)} local variables, {self.variables.shape[0]} indices given")
        if self.data.shape != (fn.size1_in(1), self.count):
            raise ValueError(f"{fn.name()}: data must be {fn.size1_in(1)} x {self.count}, got {self.data.shape}")
        ordered = np.sort(self.variables, axis=0)
        if np.any(ordered[1:] == ordered[:-1]):
            raise ValueError(f"{fn.name()}: an element lists one variable twice")

    @property
    def count(self) -> int:
        return self.variables.shape[1]

    @property
    def n_local(self) -> int:
        return self.variables.shape[0]

    @property
    def n_constraints(self) -> int:
        return self.function.size1_out(0)

    @property
    def n_outputs(self) -> int:
        return self.function.size1_out(1)


def _sparse():
    """scipy.sparse, imported on first use: only StructuredNLP needs it, and its import is 0.16 s of
    every isometric fit's start-up otherwise."""
    from scipy import sparse

    return sparse


def _dm(matrix) -> ca.DM:
    """A scipy sparse matrix as a CasADi DM with the same (CCS) sparsity."""
    m = _sparse().csc_matrix(matrix)
    m.sort_indices()
    return ca.DM(ca.Sparsity(m.shape[0], m.shape[1], m.indptr.tolist(), m.indices.tolist()), m.data)


def _nonzeros(X: ca.MX) -> ca.MX:
    """The structural nonzeros of ``X`` as a column (column-major order)."""
    return ca.vec(X.nz[:]) if X.nnz() else ca.MX(0, 1)


def _placed(values: ca.MX, rows: np.ndarray, cols: np.ndarray, shape) -> ca.MX:
    """The sparse MX matrix with ``values[k]`` at ``(rows[k], cols[k])`` (no position twice)."""
    order = np.lexsort((rows, cols))
    r, c = rows[order], cols[order]
    if r.size > 1 and np.any((r[1:] == r[:-1]) & (c[1:] == c[:-1])):
        raise ValueError("an entry of a placed matrix is given twice")
    sp = ca.Sparsity.triplet(int(shape[0]), int(shape[1]), r.tolist(), c.tolist())
    return ca.MX(sp, values[order.tolist()]) if r.size else ca.MX(sp)


def _triplets(sparsity: ca.Sparsity, rows: np.ndarray, cols: np.ndarray) -> tuple:
    """Global (row, column) of every nonzero of a mapped local matrix (``count`` blocks of ``sparsity``
    side by side, nonzeros block by block, as ``Function.map`` returns them): block ``k``'s local row
    ``r`` is ``rows[r, k]``, its local column ``c`` is ``cols[c, k]``."""
    lr, lc = (np.asarray(v, dtype=np.int64) for v in sparsity.get_triplet())
    count = rows.shape[1]
    k = np.repeat(np.arange(count), lr.size)
    return rows[np.tile(lr, count), k], cols[np.tile(lc, count), k]


def _summed(values: ca.MX, rows: np.ndarray, cols: np.ndarray, shape) -> ca.MX:
    """The sparse MX matrix of the sums of ``values[k]`` at ``(rows[k], cols[k])``."""
    sparse = _sparse()
    target = sparse.coo_matrix((np.ones(rows.size), (rows, cols)), shape=shape).tocsc()
    target.sort_indices()
    # every triplet's position among the matrix's nonzeros (column-major), duplicates sharing one
    linear = target.indices.astype(np.int64) + shape[0] * np.repeat(np.arange(shape[1]), np.diff(target.indptr))
    position = np.searchsorted(linear, cols.astype(np.int64) * shape[0] + rows)
    S = sparse.csc_matrix((np.ones(rows.size), (position, np.arange(rows.size))), shape=(linear.size, rows.size))
    sp = ca.Sparsity(int(shape[0]), int(shape[1]), target.indptr.tolist(), target.indices.tolist())
    return ca.MX(sp, ca.mtimes(_dm(S), values)) if rows.size else ca.MX(sp)


class StructuredNLP:
    """``min sum W (A q - b)^2  s.t.  c_e(y_e, d_e) = 0`` over ``n_variables`` variables, with exact
    derivatives assembled from the element groups (see the module docstring).

    ``A`` (scipy sparse, residuals x outputs), ``b`` and ``weights`` (per residual).  Outputs and
    constraints are numbered group by group, element by element (``c`` of element 0, then of
    element 1, ...).  :meth:`nlpsol` gives an Ipopt solver with these derivatives, evaluating the
    element functions compiled to C (:mod:`myocal.runtime.compiled`) unless ``compile_elements`` is
    False; :attr:`f` and :attr:`g` stay interpreted, so that CasADi can differentiate and expand them.
    """

    def __init__(self, n_variables: int, groups: list[ElementGroup], A, b, weights, compile_elements: bool = True):
        self.n = int(n_variables)
        self.compile_elements = compile_elements
        self.groups = list(groups)
        self.A = _sparse().csr_matrix(A)
        self.b = np.asarray(b, dtype=float).ravel()
        self.weights = np.asarray(weights, dtype=float).ravel()
        n_q = sum(g.count * g.n_outputs for g in self.groups)
        if self.A.shape != (self.b.size, n_q) or self.weights.size != self.b.size:
            raise ValueError(f"A must be {self.b.size} x {n_q} (residuals x outputs) with one weight per residual")
        for g in self.groups:
            if g.variables.size and (g.variables.min() < 0 or g.variables.max() >= self.n):
                raise ValueError(f"{g.function.name()}: a variable index is outside 0..{self.n - 1}")
        self.n_outputs = n_q
        self.n_constraints = sum(g.count * g.n_constraints for g in self.groups)
        self._build()

    def _element(self, fn: ca.Function) -> ca.Function:
        """An element function as it is evaluated: compiled to C (:mod:`myocal.runtime.compiled`) unless
        ``compile_elements`` is off."""
        if not self.compile_elements:
            return fn
        from ..runtime.compiled import compiled

        return compiled(fn)

    def _local(self, w, group):
        flat = group.variables.T.ravel().tolist()
        return ca.reshape(w[flat], group.n_local, group.count)

    def _build(self):
        n = self.n
        w = ca.MX.sym("w", n)
        p = ca.MX.sym("p", 0)
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", self.n_constraints)
        gs, qs, fast_gs, fast_qs, jc, jq, hs = [], [], [], [], [], [], []
        row0 = q0 = 0
        # constant triplets of the assembled matrices
        jc_r, jc_c, jq_r, jq_c, h_r, h_c = [], [], [], [], [], []
        locals_ = []
        for group in self.groups:
            Y, D = self._local(w, group), ca.DM(group.data)
            locals_.append((Y, D))
            C, Q = group.function.map(group.count, "serial")(Y, D)
            gs.append(ca.vec(C))
            qs.append(ca.vec(Q))
            y = ca.SX.sym("y", group.n_local)
            d = ca.SX.sym("d", group.function.size1_in(1))
            c, q = group.function(y, d)
            dc, dq = ca.jacobian(c, y), ca.jacobian(q, y)
            name = group.function.name()
            # one function per output, as the solver evaluates them: a call computes every output of its
            # function, and the objective needs only q, the constraints only c, the gradient q and dq,
            # the constraint Jacobian only dc (each output the same operations as before, so the same
            # numbers to the bit)
            fast_c, fast_q, DC, DQ = (
                self._element(ca.Function(f"{name}{suffix}", [y, d], [expression])).map(group.count, "serial")(Y, D)
                for suffix, expression in (("_c", c), ("_q", q), ("_jac_c", dc), ("_jac_q", dq)))
            fast_gs.append(ca.vec(fast_c))
            fast_qs.append(ca.vec(fast_q))
            jc.append(_nonzeros(DC))
            jq.append(_nonzeros(DQ))
            for derivative, rows_out, cols_out, offset, nrow in ((dc, jc_r, jc_c, row0, group.n_constraints),
                                                                  (dq, jq_r, jq_c, q0, group.n_outputs)):
                rows = offset + nrow * np.arange(group.count)[None, :] + np.arange(nrow)[:, None]
                global_rows, global_cols = _triplets(derivative.sparsity(), rows, group.variables)
                rows_out.append(global_rows)
                cols_out.append(global_cols)
            lc_ = ca.SX.sym("lam_c", group.n_constraints)
            mq = ca.SX.sym("mu_q", group.n_outputs)
            hess = ca.tril(ca.hessian(ca.dot(lc_, c) + ca.dot(mq, q), y)[0])
            hfun = ca.Function(f"{name}_hess", [y, d, lc_, mq], [hess])
            hs.append((hfun, hess.sparsity(), row0, q0))
            gi, gj = _triplets(hess.sparsity(), group.variables, group.variables)
            h_r.append(np.minimum(gi, gj))
            h_c.append(np.maximum(gi, gj))
            row0 += group.count * group.n_constraints
            q0 += group.count * group.n_outputs
        cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)  # noqa: E731
        A, W = _dm(self.A), ca.DM(self.weights)

        def assembled(gs, qs):
            g = ca.vertcat(*gs) if gs else ca.MX(0, 1)
            q = ca.vertcat(*qs)
            residual = ca.mtimes(A, q) - ca.DM(self.b)
            return ca.sum1(W * residual ** 2), g, q, residual

        # f and g as CasADi can differentiate and expand them, and as the solver evaluates them
        f, g, _, _ = assembled(gs, qs)
        fast_f, fast_g, fast_q, residual = assembled(fast_gs, fast_qs)
        J_g = _placed(ca.vertcat(*jc), cat(jc_r), cat(jc_c), (self.n_constraints, n))
        J_q = _placed(ca.vertcat(*jq), cat(jq_r), cat(jq_c), (self.n_outputs, n))
        weighted = ca.mtimes(A.T, W * residual)
        grad_f = ca.densify(2 * ca.mtimes(J_q.T, weighted))  # Ipopt's interface reads it dense
        mu = 2 * lam_f * weighted
        values = []
        for (hfun, _, r0, s0), group, (Y, D) in zip(hs, self.groups, locals_):
            LC = ca.reshape(lam_g[r0:r0 + group.count * group.n_constraints], group.n_constraints, group.count)
            MQ = ca.reshape(mu[s0:s0 + group.count * group.n_outputs], group.n_outputs, group.count)
            values.append(_nonzeros(self._element(hfun).map(group.count, "serial")(Y, D, LC, MQ)))
        M = (self.A.T @ _sparse().diags(self.weights) @ self.A).tocsc()
        # the Gauss-Newton term's nonzeros join the elements' in one summation: adding the two
        # sparse matrices (and taking the upper triangle again) cost more than both
        gauss_newton = ca.triu(ca.mtimes(J_q.T, ca.mtimes(_dm(M), J_q)))
        gr, gc = (np.asarray(v, dtype=np.int64) for v in gauss_newton.sparsity().get_triplet())
        values.append(2 * lam_f * _nonzeros(gauss_newton))
        H = _summed(ca.vertcat(*values), cat(h_r + [gr]), cat(h_c + [gc]), (n, n))
        self.w, self.f, self.g = w, f, g  #: (interpreted: CasADi can differentiate and expand them)
        self._solver_f, self._solver_g = fast_f, fast_g
        self.functions = {
            "grad_f": ca.Function("nlp_grad_f", [w, p], [fast_f, grad_f], ["x", "p"], ["f", "grad_f_x"]),
            "jac_g": ca.Function("nlp_jac_g", [w, p], [fast_g, J_g], ["x", "p"], ["g", "jac_g_x"]),
            "hess_lag": ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                                    ["triu_hess_gamma_x_x"]),
        }
        self.outputs = ca.Function("outputs", [w], [fast_q])

    def nlpsol(self, name: str, options: dict) -> ca.Function:
        """An Ipopt solver of this NLP using the assembled derivatives (``options``: nlpsol options)."""
        from .ipopt import single_threaded_blas

        single_threaded_blas()
        # (no gradient of the Lagrangian in x and p: it serves only the multipliers of p, none here)
        return ca.nlpsol(name, "ipopt", {"x": self.w, "f": self._solver_f, "g": self._solver_g},
                         {"no_nlp_grad": True, "calc_lam_p": False, **options, **self.functions})


__all__ = ["ElementGroup", "StructuredNLP"]


# ---------------------------------------------------------------------------
# elements on lifted inputs
# ---------------------------------------------------------------------------

def _block_diagonal(values: ca.SX, local: ca.Sparsity, count: int) -> ca.SX:
    """The ``count`` blocks of ``values`` (each of sparsity ``local``, side by side as a map returns them)
    on a block diagonal; a map's nonzeros are already in that matrix's (column-major) order."""
    lr, lc = (np.asarray(v, dtype=np.int64) for v in local.get_triplet())
    n_rows, n_cols = local.size1(), local.size2()
    k = np.repeat(np.arange(count), lr.size)
    sp = ca.Sparsity.triplet(int(count * n_rows), int(count * n_cols), (k * n_rows + np.tile(lr, count)).tolist(),
                             (k * n_cols + np.tile(lc, count)).tolist())
    if values.sparsity() != ca.Sparsity(n_rows, n_cols * count, *_repeated(local, count)):
        raise ValueError("element blocks do not have the element's sparsity")
    return ca.SX(sp, values.nz[:]) if lr.size else ca.SX(sp)


def _repeated(local: ca.Sparsity, count: int) -> tuple:
    """Column pointers and rows of ``count`` copies of ``local`` side by side."""
    colind, row = np.asarray(local.colind()), np.asarray(local.row(), dtype=np.int64)
    nnz = row.size
    cols = np.concatenate([colind[:-1] + k * nnz for k in range(count)] + [[count * nnz]])
    return cols.astype(np.int64).tolist(), np.tile(row, count).tolist()


def held_hessian(x: ca.SX, expressions: ca.SX, weights: ca.SX, inputs: list) -> ca.SX:
    """``sum_j w_j d2 e_j / dx2`` with the weights held constant (they may depend on ``x``): the
    curvature of the lifting maps.  ``inputs``: every symbol the expressions depend on besides ``x``."""
    if expressions.numel() == 0:
        return ca.SX(x.numel(), x.numel())
    held = ca.SX.sym("held", expressions.numel())
    h = ca.hessian(ca.dot(held, ca.vec(expressions)), x)[0]
    return ca.Function("held_hessian", [x, *inputs, held], [h])(x, *inputs, ca.vec(weights))


class LiftedElements:
    """``count`` elements of one type on inputs that are expressions of the variables:
    ``c_k, q_k = element(y_k)``, ``y_k = Y[:, k](x)`` (an SX matrix, one column per element).

    A least-squares fit of sums of element outputs (an isometric fit: each (posture, muscle) pair an
    equilibrium constraint ``c`` and a moment contribution ``q``, with muscle parameters, activations
    and lengths that are cheap functions of the fitted parameters) has the exact Hessian

        d2/dx2 sum_k (lam_k' c_k + mu_k' q_k) = J_Y' blockdiag(H_k) J_Y + sum_k rho_k' d2 y_k/dx2,

    with ``H_k`` and ``rho_k`` the Hessian and gradient of ``lam_k' c + mu_k' q`` in ``y`` at ``y_k``
    (formed once, symbolically, for the element type and mapped) and ``J_Y = dY/dx`` (sparse, from the
    cheap lifting graph alone).  No colouring of the whole graph: the cost is linear in ``count``.
    Rows of ``Y`` that depend on no variable (constants, or ``inputs`` such as measured data) are the
    elements' data: they take no derivative.
    """

    def __init__(self, x: ca.SX, Y: ca.SX, element: ca.Function, inputs: list):
        self.x, self.inputs = x, list(inputs)
        n_y, self.count = Y.shape
        if element.n_in() != 1 or element.n_out() != 2 or element.size1_in(0) != n_y:
            raise ValueError(f"{element.name()}: an element maps y ({n_y}) to (c, q)")
        self.n_c, self.n_q = element.size1_out(0), element.size1_out(1)
        J = ca.jacobian(ca.vec(Y), x)
        rows = np.asarray(J.sparsity().get_triplet()[0], dtype=np.int64)
        varying = np.unique(rows % n_y).tolist()
        fixed = [r for r in range(n_y) if r not in varying]
        self.Y, self.D = Y[varying, :], Y[fixed, :]
        self.n_y = len(varying)
        y, d = ca.SX.sym("y", self.n_y), ca.SX.sym("d", len(fixed))
        whole = [None] * n_y
        for i, r in enumerate(varying):
            whole[r] = y[i]
        for i, r in enumerate(fixed):
            whole[r] = d[i]
        c, q = element(ca.vertcat(*whole))
        lam, mu = ca.SX.sym("lam", self.n_c), ca.SX.sym("mu", self.n_q)
        phi = ca.dot(lam, c) + ca.dot(mu, q)
        dc, dq = ca.jacobian(c, y), ca.jacobian(q, y)
        hess, grad = ca.hessian(phi, y)
        hess, grad = ca.cse([hess, grad])  # forward-over-reverse repeats subexpressions
        self._local = {"dc": dc.sparsity(), "dq": dq.sparsity(), "hess": hess.sparsity()}
        self._first = ca.Function("element_first", [y, d], [c, q, dc, dq])
        self._second = ca.Function("element_second", [y, d, lam, mu], [hess, ca.densify(grad)])
        C, Q, Dc, Dq = self._first.map(self.count)(self.Y, self.D)
        self.c, self.q = ca.vec(C), ca.vec(Q)  #: element by element
        # the varying rows of J, element by element (vec(Y) runs over elements, then rows)
        self.J_Y = J[(np.arange(self.count)[:, None] * n_y + np.asarray(varying, dtype=np.int64)[None, :]).ravel().tolist(), :] \
            if varying else ca.SX(0, x.numel())
        # rows of element k's c (q) in the global Jacobians, by the chain rule through y_k
        self.J_c = ca.mtimes(_block_diagonal(Dc, self._local["dc"], self.count), self.J_Y)
        self.J_q = ca.mtimes(_block_diagonal(Dq, self._local["dq"], self.count), self.J_Y)

    def hessian(self, lam: ca.SX, mu: ca.SX) -> ca.SX:
        """The exact Hessian in ``x`` of ``sum_k lam_k' c_k + mu_k' q_k`` (``lam``: n_c x count, ``mu``:
        n_q x count, expressions that are held constant)."""
        H, rho = self._second.map(self.count)(self.Y, self.D, lam, mu)
        blocks = _block_diagonal(H, self._local["hess"], self.count)
        return ca.mtimes(self.J_Y.T, ca.mtimes(blocks, self.J_Y)) + held_hessian(self.x, self.Y, rho, self.inputs)


__all__ += ["LiftedElements", "held_hessian"]

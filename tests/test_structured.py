"""The block-assembled derivatives of :mod:`myocal.numerics.structured` against CasADi's own.

A small collocation-like NLP (steps coupling consecutive nodes and three shared parameters, a
rest element, a least-squares objective on interpolated outputs): the assembled gradient,
constraint Jacobian and upper-triangular Hessian of the Lagrangian must equal CasADi's
derivatives of the same f and g at random points (with the element functions compiled to C, as
the solver evaluates them, and interpreted), and Ipopt must take the same iterates with them as
with its own.
"""

import casadi as ca
import numpy as np
import pytest
from scipy import sparse

from myocal.numerics.structured import ElementGroup, StructuredNLP

NZ, NX, N = 3, 2, 12


def _toy(compile_elements=True):
    y, d = ca.SX.sym("y", 2 * NX + NZ), ca.SX.sym("d", 2)
    xk, xp, z = y[:NX], y[NX:2 * NX], y[2 * NX:]
    # an implicit step: x_k - x_{k-1} = h f(x_k, z, d), with a force-like output depending on both nodes
    c = ca.vertcat(xk[0] - xp[0] - 0.1 * (z[0] * ca.sin(xk[1]) - xk[0] + d[0]),
                   xk[1] - xp[1] - 0.1 * (-z[1] * xk[1] ** 3 + z[2] * xk[0] * d[1]))
    q = z[0] * xk[0] ** 2 + xk[1] * xp[0] + ca.exp(0.1 * z[2] * xk[1])
    step = ca.Function("step", [y, d], [c, q])
    y0, d0 = ca.SX.sym("y0", NX + NZ), ca.SX.sym("d0", 1)
    rest = ca.Function("rest", [y0, d0], [y0[:NX] - d0 * ca.vertcat(1.0, y0[NX + 1]),
                                          ca.vertcat(y0[0] * y0[NX + 2], y0[1] ** 2)])
    node = lambda k: NZ + NX * k + np.arange(NX)  # noqa: E731
    variables = np.array([np.r_[node(k), node(k - 1), np.arange(NZ)] for k in range(1, N + 1)]).T
    rng = np.random.default_rng(3)
    groups = [ElementGroup(rest, np.r_[node(0), np.arange(NZ)][:, None], [[0.5]]),
              ElementGroup(step, variables, rng.uniform(0.5, 1.5, (2, N)))]
    n_q = 2 + N
    # interpolation-like residuals: each mixes two neighbouring outputs
    rows = np.repeat(np.arange(n_q - 1), 2)
    cols = np.ravel(np.column_stack([np.arange(n_q - 1), np.arange(1, n_q)]))
    A = sparse.csr_matrix((rng.uniform(0.2, 1.0, rows.size), (rows, cols)), shape=(n_q - 1, n_q))
    return StructuredNLP(NZ + NX * (N + 1), groups, A, rng.normal(size=n_q - 1), rng.uniform(0.5, 2.0, n_q - 1),
                         compile_elements=compile_elements)


@pytest.mark.parametrize("compile_elements", [True, False], ids=["compiled elements", "interpreted elements"])
def test_assembled_derivatives_equal_casadis(compile_elements):
    nlp = _toy(compile_elements)
    w, f, g = nlp.w, nlp.f, nlp.g
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.numel())
    reference = ca.Function("reference", [w, lam_f, lam_g], [
        ca.gradient(f, w), ca.jacobian(g, w), ca.hessian(lam_f * f + ca.dot(lam_g, g), w)[0]])
    rng = np.random.default_rng(4)
    for _ in range(3):
        x, lf, lg = rng.normal(size=nlp.n), rng.uniform(0.1, 2.0), rng.normal(size=g.numel())
        grad, jac, hess = (np.asarray(ca.densify(v)) for v in reference(x, lf, lg))
        mine_grad = np.asarray(nlp.functions["grad_f"](x, [])[1]).ravel()
        mine_jac = np.asarray(ca.densify(nlp.functions["jac_g"](x, [])[1]))
        upper = nlp.functions["hess_lag"](x, [], lf, lg)
        assert upper.sparsity().is_triu()
        upper = np.asarray(ca.densify(upper))
        assert np.allclose(mine_grad, grad.ravel(), rtol=1e-12, atol=1e-12)
        assert np.allclose(mine_jac, jac, rtol=1e-12, atol=1e-12)
        assert np.allclose(upper, np.triu(hess), rtol=1e-12, atol=1e-10)
        assert np.abs(hess).max() > 1.0  # the comparison is not between zeros


def test_ipopt_takes_the_same_iterates_with_the_assembled_derivatives():
    nlp = _toy()
    options = {"print_time": False, "ipopt": {"print_level": 0, "tol": 1e-10}}
    x0 = np.r_[np.ones(NZ), 0.5 * np.ones(NX * (N + 1))]
    bounds = {"lbx": np.r_[0.1 * np.ones(NZ), -5 * np.ones(NX * (N + 1))],
              "ubx": np.r_[5 * np.ones(NZ), 5 * np.ones(NX * (N + 1))], "lbg": 0, "ubg": 0}
    mine = nlp.nlpsol("mine", options)
    theirs = ca.nlpsol("theirs", "ipopt", {"x": nlp.w, "f": nlp.f, "g": nlp.g}, options)
    a, b = mine(x0=x0, **bounds), theirs(x0=x0, **bounds)
    assert mine.stats()["return_status"] == theirs.stats()["return_status"] == "Solve_Succeeded"
    assert mine.stats()["iter_count"] == theirs.stats()["iter_count"]
    assert np.allclose(np.asarray(a["x"]), np.asarray(b["x"]), rtol=1e-8, atol=1e-10)


def test_element_groups_are_checked():
    y, d = ca.SX.sym("y", 2), ca.SX.sym("d", 1)
    fn = ca.Function("e", [y, d], [y[0] - d, y[1]])
    with pytest.raises(ValueError, match="local variables"):
        ElementGroup(fn, np.zeros((3, 4)), np.zeros((1, 4)))
    with pytest.raises(ValueError, match="data must be"):
        ElementGroup(fn, np.zeros((2, 4)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="one variable twice"):
        ElementGroup(fn, np.array([[0, 1, 2, 3], [1, 2, 2, 4]]), np.zeros((1, 4)))
    group = ElementGroup(fn, np.array([[0, 1], [1, 9]]), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="outside"):
        StructuredNLP(3, [group], sparse.eye(2, 2), np.zeros(2), np.ones(2))


def test_lifted_elements_give_casadis_derivatives():
    """Elements on inputs that are expressions of the variables (two constraints and two outputs each; one
    input row constant in some elements, one depending only on a data symbol, one nonlinear in the
    variables): the chained Jacobians and Hessian against CasADi's own of the same expressions."""
    from myocal.numerics.structured import LiftedElements

    K = 7
    x, data = ca.SX.sym("x", 3 + K), ca.SX.sym("data", K)
    z, lce = x[:3], x[3:]
    rng = np.random.default_rng(5)
    width = [z[0] * z[1] if k % 2 else ca.SX(0.8) for k in range(K)]  # varies in some elements only
    Y = ca.vertcat(lce.T, ca.horzcat(*width), data.T, ca.horzcat(*[ca.exp(0.3 * z[2]) * (k + 1) for k in range(K)]))
    y = ca.SX.sym("y", 4)
    element = ca.Function("e", [y], [ca.vertcat(y[0] ** 2 * y[1] - y[2], ca.sin(y[0] * y[3])),
                                     ca.vertcat(y[1] * ca.exp(-y[0]) * y[3], y[0] * y[2])])
    lifted = LiftedElements(x, Y, element, [data])
    lam, mu = ca.SX.sym("lam", 2, K), ca.SX.sym("mu", 2, K)
    c, q = element.map(K)(Y)
    phi = ca.dot(ca.vec(lam), ca.vec(c)) + ca.dot(ca.vec(mu), ca.vec(q))
    f = ca.Function("f", [x, data, lam, mu], [lifted.J_c, lifted.J_q, lifted.hessian(lam, mu),
                                               ca.jacobian(ca.vec(c), x), ca.jacobian(ca.vec(q), x),
                                               ca.hessian(phi, x)[0]])
    for _ in range(3):
        values = [rng.uniform(0.5, 1.5, 3 + K), rng.normal(size=K), rng.normal(size=(2, K)), rng.normal(size=(2, K))]
        jc, jq, h, jc_ref, jq_ref, h_ref = (np.asarray(ca.densify(v)) for v in f(*values))
        assert np.allclose(jc, jc_ref, rtol=1e-12, atol=1e-12)
        assert np.allclose(jq, jq_ref, rtol=1e-12, atol=1e-12)
        assert np.allclose(h, h_ref, rtol=1e-12, atol=1e-12)
        assert np.abs(h_ref[:3, :3]).max() > 0.1  # the lifting map's own curvature is in the comparison

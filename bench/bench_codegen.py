"""Throughput of the eight-muscle leg's state equation + Jacobian, and of the isometric equilibrium.

Side by side in one run: generated C called in a C loop, the CasADi Function from Python
(single calls and map-batched), and a plain numpy implementation; ratios against the numpy
baseline.  Then the isometric equilibrium on a wide 10 000-posture grid: the generated C
driver (batched through ctypes) and myocal's Python batch solver, with failure counts.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from myocal.export import codegen  # noqa: E402
from targets import report  # noqa: E402
from myocal.body.leg import Task, load_leg, state_function  # noqa: E402
from myocal.isometric.moments import equilibrium  # noqa: E402

BENCH_C = r"""
#include <stdio.h>
#include <time.h>
#include "myocal_model.h"
#include "myocal.h"
int main(int argc, char **argv) {
  long n = 2000000, i;
  double x[16], xdot[16], u[8], q[3] = {0.3, 0.5, -0.1}, f[16], force[8], moment[3];
  double jx[64], jxd[64], ju[16];
  const casadi_real *arg[32]; casadi_real *res[32];
  casadi_int iw[64]; static casadi_real w[4096];
  struct timespec t0, t1;
  double acc = 0.0, secs;
  (void)argc; (void)argv;
  for (i = 0; i < 8; ++i) { x[i] = 0.5; x[8 + i] = 1.0; xdot[i] = 0.0; xdot[8 + i] = 0.1; u[i] = 0.5; }
  arg[0] = x; arg[1] = xdot; arg[2] = u; arg[3] = MYOCAL_LEG8_PARAMETERS; arg[4] = q;
  clock_gettime(CLOCK_MONOTONIC, &t0);
  for (i = 0; i < n; ++i) {
    x[8 + (i & 7)] = 0.9 + 1e-9 * (double)(i & 1023);
    res[0] = f; res[1] = force; res[2] = moment;
    myocal_leg8(arg, res, iw, w, 0);
    res[0] = jx; res[1] = jxd; res[2] = ju;
    myocal_leg8_jac(arg, res, iw, w, 0);
    acc += f[9] + jx[3];
  }
  clock_gettime(CLOCK_MONOTONIC, &t1);
  secs = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
  printf("%ld %.9f %.3f\n", n, secs, acc);
  return 0;
}
"""


def numpy_leg(x, xdot, u, P, q):
    """Plain numpy leg state equation + dense Jacobian w.r.t. Lce (the hand-coded baseline)."""
    n = 8
    a, lce, vce = x[:n], x[n:], xdot[n:]
    fmax, lceopt, width, slack, pee_slack, kpee, umax, vmax, A, gmax, b, tact, tdeact = P[:13]
    lm = P[14] - P[15:18].T @ q
    c2 = 1 / tdeact
    c1 = 1 / tact - c2
    f_act = xdot[:n] - (u - a) * (c1 * u + c2)
    xs = lm - lce * lceopt - slack
    ksee = 1 / (umax * slack) ** 2
    fsee = 0.01 * xs + np.where(xs > 0, ksee * xs * xs, 0)
    dfsee = -lceopt * (0.01 + np.where(xs > 0, 2 * ksee * xs, 0))
    z = (lce - 1) / width
    f1 = np.exp(-z * z)
    df1 = -2 * z / width * f1
    c3 = vmax * A * (gmax - 1) / (A + 1)
    f2 = np.where(vce < 0, (vmax + vce) / (vmax - vce / A), (gmax * vce + c3) / (vce + c3))
    y = lce - pee_slack
    fpee = 0.01 * y + np.where(y > 0, kpee * y * y, 0)
    dfpee = 0.01 + np.where(y > 0, 2 * kpee * y, 0)
    f_force = fsee - (a * f1 * f2 + b * vce + fpee)
    jac_lce = dfsee - (a * df1 * f2 + dfpee)
    return np.concatenate([f_act, f_force]), fmax * fsee, jac_lce


def main():
    leg = load_leg()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        codegen.generate(out, leg)
        codegen.build(out)
        (out / "bench.c").write_text(BENCH_C)
        subprocess.run(["cc", "-O2", "-o", str(out / "bench"), str(out / "bench.c"), f"-L{out}", "-lmyocal_model",
                        "-lm", f"-Wl,-rpath,{out}"], check=True, cwd=out)
        n, secs, _ = subprocess.run([str(out / "bench")], capture_output=True, text=True, check=True).stdout.split()
        c_calls = int(n) / float(secs)
        model = codegen.CompiledModel(out)

        f = state_function()
        jac = f.factory("leg_jac", f.name_in(), ["jac:f:x", "jac:f:xdot", "jac:f:u"])
        rng = np.random.default_rng(0)
        x = np.concatenate([rng.uniform(0, 1, 8), rng.uniform(0.7, 1.3, 8)])
        xdot, u, p, q = rng.uniform(-1, 1, 16), rng.uniform(0, 1, 8), leg.parameter_vector(), np.array([0.3, 0.5, -0.1])
        reps = 2000
        t0 = time.perf_counter()
        for _ in range(reps):
            f(x, xdot, u, p, q)
            jac(x, xdot, u, p, q)
        py_single = reps / (time.perf_counter() - t0)
        N = 20000
        fm, jm = f.map(N), jac.map(N)
        X, XD, U = np.tile(x[:, None], N), np.tile(xdot[:, None], N), np.tile(u[:, None], N)
        PP, Q = np.tile(p[:, None], N), np.tile(q[:, None], N)
        args = [ca.DM(v) for v in (X, XD, U, PP, Q)]
        t0 = time.perf_counter()
        fm(*args)
        jm(*args)
        py_map = N / (time.perf_counter() - t0)
        P = p.reshape(8, -1).T
        t0 = time.perf_counter()
        for _ in range(reps):
            numpy_leg(x, xdot, u, P, q)
        np_single = reps / (time.perf_counter() - t0)

        print("eight-muscle leg: state equation + Jacobians w.r.t. x, xdot, u; per call = 8 muscle evaluations")
        rows = [("generated C, C loop", c_calls), ("CasADi Function, single Python calls", py_single),
                ("CasADi Function, map over 20000", py_map), ("plain numpy (f + dF/dLce only), single calls", np_single)]
        for name, rate in rows:
            print(f"  {name:46s}: {rate:14.0f} leg calls/s = {8 * rate / 1e6:9.3f} M muscle evals/s  "
                  f"({rate / np_single:8.1f}x numpy)")

        # isometric equilibrium on a wide grid
        n_post = 10_000
        qg = np.radians(rng.uniform([-30, 0, -50], [120, 140, 40], (n_post, 3)))
        a = leg.activations(Task.KNEE_FLEXION)
        lm = leg.muscle_tendon_lengths(qg).ravel()
        aa = np.tile(a, n_post)
        Pm = np.tile(np.stack([m.parameters.to_vector() for m in leg.muscles]), (n_post, 1))
        model.isometric(Pm[:10], aa[:10], lm[:10])
        t0 = time.perf_counter()
        lce_c, _, fails_c = model.isometric(Pm, aa, lm)
        t_c = time.perf_counter() - t0
        t0 = time.perf_counter()
        eq = equilibrium(leg, a, qg)
        t_py = time.perf_counter() - t0
        pts = lm.size
        print(f"\nisometric equilibrium, {n_post} postures x 8 muscles = {pts} points (wide grid)")
        print(f"  generated C driver, batched : {1e6 * t_c / pts:7.3f} us/point, failures {fails_c}")
        print(f"  myocal Python batch solver  : {1e6 * t_py / pts:7.3f} us/point, failures {eq.n_failed}")
        print(f"  ratio Python / C: {t_py / t_c:.1f}x;  max |Lce_C - Lce_Python| = "
              f"{np.nanmax(np.abs(lce_c - eq.fiber_length)):.1e}")
        print("\ntargets (issue 12):")
        report("12", "C state equation", ">= 10 M muscle evaluations/s", f"{8 * c_calls / 1e6:.1f} M/s",
               8 * c_calls >= 1e7)
        report("12", "C equilibrium", "<= 0.3 us/point, no failures",
               f"{1e6 * t_c / pts:.3f} us/point, {fails_c} failures", t_c / pts <= 0.3e-6 and fails_c == 0)


if __name__ == "__main__":
    main()

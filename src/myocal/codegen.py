"""C code export of the muscle and leg state equations (``myocal codegen``).

CasADi's code generator writes the implicit state equation ``f(x, xdot, u, p) = 0``
of one muscle and of the eight-muscle leg, with Jacobians, from the very Functions
the fit uses; parameters are inputs, or baked in from a parameter set or a fit
result.  A small hand-written C driver (:data:`EQUILIBRIUM_C`) adds the isometric
equilibrium ``(a, Lm) -> Lce, force`` as a bracketed, safeguarded Newton loop over
the generated residual.  Everything is written inside the output folder: the C
sources, a documented header, a Makefile, an example program.
"""

from __future__ import annotations

import ctypes
import json
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import InputError
from .fileio import atomic_write_text
from .leg import LEG_MUSCLE_PARAMETERS, Leg, ModelOptions, load_leg, state_function
from .muscle import hill
from .muscle.hill import HILL_PARAMETER_UNITS, HILL_PARAMETERS
from .prediction import parameter_set

MODEL_C = "myocal_model.c"
LIBRARY = "libmyocal_model.so"
_FN_SIGNATURE = re.compile(r"^(?:static |CASADI_SYMBOL_EXPORT )?[\w\s\*]+?\b(\w+)\(([^()]*)\)\s*\{\s*$")


def _void_unused(source: str) -> str:
    """Mark every parameter of every generated function as possibly unused.

    CasADi's generated functions share one signature whether or not they use the
    work vectors; ``(void)name;`` is the standard C idiom that keeps
    ``-Wall -Wextra`` quiet without disabling any warning.
    """
    out = []
    for line in source.splitlines():
        out.append(line)
        m = _FN_SIGNATURE.match(line)
        if m and m.group(2).strip() not in ("", "void"):
            names = [re.split(r"[\s\*]+", p.strip())[-1] for p in m.group(2).split(",")]
            out.append("  " + " ".join(f"(void){n};" for n in names if n))
    return "\n".join(out) + "\n"


def leg_from_fit(path) -> Leg:
    """The leg of a ``fit.json``: its parameter set with the fitted (shared) muscle values."""
    from .fit_report import JSON_KEYS

    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON: {exc.msg}", line=exc.lineno, column=exc.colno) from None
    if not isinstance(doc, dict) or "muscles" not in doc or "model" not in doc:
        raise InputError(path, "not a myocal fit.json (expected keys 'model' and 'muscles')")
    if doc.get("success") is not True:
        raise InputError(path, "the fit did not converge (success is not true); refusing to bake its parameters")
    _, leg = parameter_set(doc["model"]["parameter_set"])
    inverse = {v: k for k, v in JSON_KEYS.items()}
    per_parameter: dict[str, dict] = {}
    for muscle, entry in doc["muscles"].items():
        for key, value in entry.items():
            if key in ("published", "fitted"):
                continue
            name = inverse.get(key, key)
            if name not in HILL_PARAMETERS:
                raise InputError(path, f"muscles.{muscle}: unknown parameter {key!r}")
            per_parameter.setdefault(name, {})[muscle] = value
    try:
        return leg.with_muscle_parameters(**per_parameter)
    except KeyError as exc:
        raise InputError(path, str(exc.args[0])) from None


def _sparsity_doc(sp: ca.Sparsity) -> str:
    rows, cols = sp.size1(), sp.size2()
    lines = [f"{rows}x{cols}, {sp.nnz()} structural nonzeros (column-compressed; row indices per column):"]
    colind, row = sp.colind(), sp.row()
    for c in range(cols):
        lines.append(f"     col {c:3d}: rows {row[colind[c]:colind[c + 1]]}")
    pattern = np.zeros((rows, cols), dtype=bool)
    for c in range(cols):
        pattern[row[colind[c]:colind[c + 1]], c] = True
    if rows * cols <= 400:
        lines.append("     pattern (rows top to bottom, * = nonzero):")
        lines += ["       " + "".join("*" if v else "." for v in r) for r in pattern]
    return "\n".join(" * " + ln for ln in lines)


def _layout(name: str, size: int, kind: str, n_muscles: int, muscle_names) -> list[str]:
    if kind == "muscle_p":
        return [f"  [{i}] {n} ({HILL_PARAMETER_UNITS[n]})" for i, n in enumerate(HILL_PARAMETERS)]
    if kind == "leg_p":
        units = dict(HILL_PARAMETER_UNITS, muscle_tendon_length_neutral="m", moment_arm_hip="m",
                     moment_arm_knee="m", moment_arm_ankle="m")
        rows = [f"  {len(LEG_MUSCLE_PARAMETERS)} entries per muscle, muscles in the order "
                f"{', '.join(muscle_names)}; entry k of muscle m at index m*{len(LEG_MUSCLE_PARAMETERS)}+k:"]
        rows += [f"  [{i}] {n} ({units[n]})" for i, n in enumerate(LEG_MUSCLE_PARAMETERS)]
        return rows
    return []


_DESCRIPTIONS = {
    "x": "states: muscle = [a (1), Lce (Lceopt)]; leg = [a_1..a_n, Lce_1..Lce_n]",
    "xdot": "state derivatives: [da/dt (1/s), Vce (Lceopt/s, negative = shortening)], same layout as x",
    "u": "neural excitation(s), 0..1",
    "p": "parameters",
    "lm": "muscle-tendon length (m)",
    "q": "joint angles (rad): hip flexion +, knee flexion +, ankle dorsiflexion +",
    "lce": "CE length (Lceopt)",
    "a": "active state(s), 0..1",
    "f": "implicit state equation residuals: activation (1/s) then force balance (Fmax)",
    "force": "muscle force(s) (N)",
    "moment": "joint moments (N m): hip flexion, knee flexion, ankle dorsiflexion",
    "residual": "isometric force balance (Fmax)",
    "dresidual_dlce": "derivative of the residual with respect to Lce (Fmax per Lceopt)",
}


def _function_doc(fn: ca.Function, muscle_names) -> str:
    L = [f"/* {fn.name}: generated by CasADi from the symbolic model.",
         f" *   int {fn.name}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);",
         f" *   work sizes: sz_arg {fn.sz_arg()}, sz_res {fn.sz_res()}, sz_iw {fn.sz_iw()}, sz_w {fn.sz_w()} "
         f"(or query {fn.name}_work)", " * inputs:"]
    for i in range(fn.n_in()):
        n = fn.name_in(i)
        kind = "leg_p" if n == "p" and fn.size1_in(i) > len(HILL_PARAMETERS) else "muscle_p" if n == "p" else ""
        L.append(f" *   arg[{i}] {n} ({fn.size1_in(i)}): {_DESCRIPTIONS.get(n, n)}")
        L += [" *   " + r for r in _layout(n, fn.size1_in(i), kind, 0, muscle_names)]
    L.append(" * outputs:")
    for i in range(fn.n_out()):
        n = fn.name_out(i)
        sp = fn.sparsity_out(i)
        if n.startswith("jac_"):
            _, of, wrt = n.split("_", 2)
            L.append(f" *   res[{i}] {n}: d{of}/d{wrt}, stored column-compressed (nonzeros only)")
            L.append(_sparsity_doc(sp))
        else:
            L.append(f" *   res[{i}] {n} ({sp.size1()}): {_DESCRIPTIONS.get(n, n)}")
    L.append(" */")
    return "\n".join(L)


EQUILIBRIUM_C = r"""/* Isometric equilibrium of myocal Hill muscles: hand-written driver around the
 * CasADi-generated residual myocal_muscle_isometric (part of myocal, not generated).
 *
 * For activation a and muscle-tendon length Lm, find Lce with
 *   g(Lce) = F_SEE(Lm - Lce Lceopt) - (a F1(Lce) + F_PEE(Lce)) = 0   (Vce = 0).
 * Bracket (parallel-fibred muscle): at
 *   lo = min((Lm - SEEslack (1 + umax))/Lceopt, PEEslack) - 0.01  the SEE carries more than Fmax
 *        and the PEE is slack, so g(lo) > 0;
 *   hi = max((Lm - SEEslack)/Lceopt, PEEslack) + 0.01  the SEE is slack and the PEE and CE pull,
 *        so g(hi) < 0.
 * Inside it, Newton steps that leave the bracket or stall are replaced by bisection
 * (Numerical Recipes' rtsafe), so the loop converges for every input.
 */
#include <math.h>
#include "myocal_model.h"
#include "myocal.h"

static int isometric_eval(const double *p, double lce, double a, double lm, double *g, double *dg, double *force) {
  const casadi_real *arg[MYOCAL_ISO_SZ_ARG];
  casadi_real *res[MYOCAL_ISO_SZ_RES];
  casadi_int iw[MYOCAL_ISO_SZ_IW + 1];
  casadi_real w[MYOCAL_ISO_SZ_W + 1];
  arg[0] = &lce; arg[1] = &a; arg[2] = &lm; arg[3] = p;
  res[0] = g; res[1] = dg; res[2] = force;
  return myocal_muscle_isometric(arg, res, iw, w, 0);
}

int myocal_isometric_equilibrium(const double *p, double a, double lm, double tol, int max_iter,
                                 double *lce, double *force, double *residual) {
  const double lceopt = p[MYOCAL_P_OPTIMAL_FIBER_LENGTH];
  const double slack = p[MYOCAL_P_TENDON_SLACK_LENGTH];
  const double umax = p[MYOCAL_P_TENDON_STRAIN_AT_MAX_FORCE];
  const double pee_slack = p[MYOCAL_P_PEE_SLACK_LENGTH];
  double lo = fmin((lm - slack * (1.0 + umax)) / lceopt, pee_slack) - 0.01;
  double hi = fmax((lm - slack) / lceopt, pee_slack) + 0.01;
  double x, g, dg, f, dx, dx_old;
  int it;
  if (a > 0.0) {  /* start where the tendon carries about force a */
    x = (lm - slack * (1.0 + umax * sqrt(a > 1.0 ? 1.0 : a))) / lceopt;
    if (!(x > lo && x < hi)) x = 0.5 * (lo + hi);
  } else {
    x = (lm - slack) / lceopt;
    if (!(x > lo && x < hi)) x = 0.5 * (lo + hi);
  }
  dx_old = hi - lo;
  dx = dx_old;
  for (it = 1; it <= max_iter; ++it) {
    if (isometric_eval(p, x, a, lm, &g, &dg, &f)) return -2;
    if (fabs(g) <= tol) {
      *lce = x; *force = f; *residual = g;
      return it;
    }
    if (g > 0.0) lo = x; else hi = x;
    if (!(dg < 0.0 || dg > 0.0) || fabs(2.0 * g) > fabs(dx_old * dg) ||
        x - g / dg <= lo || x - g / dg >= hi) {
      dx_old = dx;
      dx = 0.5 * (hi - lo);
      x = lo + dx;
    } else {
      dx_old = dx;
      dx = g / dg;
      x -= dx;
    }
    if (hi - lo <= 4.0 * 2.220446049250313e-16 * fmax(1.0, fabs(x))) break;
  }
  if (isometric_eval(p, x, a, lm, &g, &dg, &f)) return -2;
  *lce = x; *force = f; *residual = g;
  return fabs(g) <= 1e-10 ? it : -1;
}

int myocal_isometric_batch(int n, const double *p, int p_stride, const double *a, const double *lm,
                           double *lce, double *force) {
  int i, failures = 0;
  double residual;
  for (i = 0; i < n; ++i) {
    if (myocal_isometric_equilibrium(p + (long)i * p_stride, a[i], lm[i], 1e-12, 200, lce + i, force + i,
                                     &residual) < 0) ++failures;
  }
  return failures;
}

int myocal_leg8_isometric(const double *p, const double *q, const double *a,
                          double *lce, double *force, double *moment) {
  int m, failures = 0;
  double residual;
  moment[0] = moment[1] = moment[2] = 0.0;
  for (m = 0; m < MYOCAL_N_MUSCLES; ++m) {
    const double *pm = p + m * MYOCAL_N_LEG_MUSCLE_PARAMETERS;
    const double *path = pm + MYOCAL_N_HILL_PARAMETERS;
    const double lm = path[0] - path[1] * q[0] - path[2] * q[1] - path[3] * q[2];
    if (myocal_isometric_equilibrium(pm, a[m], lm, 1e-12, 200, lce + m, force + m, &residual) < 0) ++failures;
    moment[0] += path[1] * force[m];
    moment[1] += path[2] * force[m];
    moment[2] += path[3] * force[m];
  }
  return failures;
}
"""


EXAMPLE_C = r"""/* Example: evaluate the eight-muscle leg's state equation and its Jacobian, and
 * solve the isometric equilibrium, from C.  Build with `make`, run with ./example. */
#include <stdio.h>
#include "myocal_model.h"
#include "myocal.h"

int main(void) {
  double x[16], xdot[16], u[8], q[3] = {0.3, 0.5, -0.1};
  double f[16], force[8], moment[3], lce[8], a[8];
  const casadi_real *arg[MYOCAL_LEG_SZ_ARG];
  casadi_real *res[MYOCAL_LEG_SZ_RES];
  casadi_int iw[MYOCAL_LEG_SZ_IW + 1];
  casadi_real w[MYOCAL_LEG_SZ_W + 1];
  int i;
  for (i = 0; i < 8; ++i) {
    x[i] = 0.1 + 0.1 * i;       /* active states */
    x[8 + i] = 0.8 + 0.05 * i;  /* normalised CE lengths */
    xdot[i] = 0.0;
    xdot[8 + i] = -0.5 + 0.15 * i; /* CE velocities, Lceopt/s */
    u[i] = 0.5;
    a[i] = (i % 2 == 0) ? 1.0 : 0.0;
  }
  arg[0] = x; arg[1] = xdot; arg[2] = u; arg[3] = MYOCAL_LEG8_PARAMETERS; arg[4] = q;
  res[0] = f; res[1] = force; res[2] = moment;
  if (myocal_leg8(arg, res, iw, w, 0)) return 1;
  for (i = 0; i < 16; ++i) printf("f[%d] = %.17g\n", i, f[i]);
  for (i = 0; i < 8; ++i) printf("force[%d] = %.17g\n", i, force[i]);
  for (i = 0; i < 3; ++i) printf("moment[%d] = %.17g\n", i, moment[i]);
  if (myocal_leg8_isometric(MYOCAL_LEG8_PARAMETERS, q, a, lce, force, moment) != 0) return 2;
  for (i = 0; i < 8; ++i) printf("equilibrium lce[%d] = %.17g\n", i, lce[i]);
  for (i = 0; i < 3; ++i) printf("equilibrium moment[%d] = %.17g\n", i, moment[i]);
  return 0;
}
"""

MAKEFILE = """# Build the generated myocal model: a shared library and the example program.
CC ?= cc
CFLAGS ?= -O2 -Wall -Wextra
all: libmyocal_model.so example
libmyocal_model.so: myocal_model.c myocal_equilibrium.c myocal_model.h myocal.h
\t$(CC) $(CFLAGS) -fPIC -shared -o $@ myocal_model.c myocal_equilibrium.c -lm
example: example.c libmyocal_model.so
\t$(CC) $(CFLAGS) -o $@ example.c -L. -lmyocal_model -lm -Wl,-rpath,'$$ORIGIN'
clean:
\trm -f libmyocal_model.so example
.PHONY: all clean
"""


@dataclass
class Generated:
    out: Path
    functions: list[str]
    leg: Leg
    options: ModelOptions


def _c_array(values) -> str:
    return "{" + ", ".join(repr(float(v)) for v in values) + "}"


def generate(out, leg: Leg | None = None, options: ModelOptions = ModelOptions(), muscles=None) -> Generated:
    """Write C sources, header, Makefile and example into ``out`` (nothing outside it)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    leg = leg or load_leg()
    muscle_fn = hill.state_function(options.force_length, options.parallel_elastic)
    muscle = _renamed(muscle_fn, "myocal_muscle")
    # Simulators need df/d(x, xdot, u) at every step; identification also df/dp.
    # Two functions, so that a simulator does not pay for the parameter Jacobian.
    muscle_jac = muscle.factory("myocal_muscle_jac", muscle.name_in(), ["jac:f:x", "jac:f:xdot", "jac:f:u"])
    muscle_jac_p = muscle.factory("myocal_muscle_jac_p", muscle.name_in(), ["jac:f:p", "jac:force:p"])
    iso = hill.isometric_function(options.force_length, options.parallel_elastic)
    iso = _renamed(iso, "myocal_muscle_isometric")
    n = len(leg.muscles)
    legf = state_function(n, options)
    leg_fn = _renamed(legf, "myocal_leg8")
    leg_jac = leg_fn.factory("myocal_leg8_jac", leg_fn.name_in(), ["jac:f:x", "jac:f:xdot", "jac:f:u"])
    leg_jac_p = leg_fn.factory("myocal_leg8_jac_p", leg_fn.name_in(), ["jac:f:p", "jac:moment:p"])
    # baked: the parameter vector is a constant of the generated code
    pvec = leg.parameter_vector()
    xs, xds, us, qs = (ca.MX.sym(nm, leg_fn.size1_in(nm)) for nm in ("x", "xdot", "u", "q"))
    baked_out = leg_fn(x=xs, xdot=xds, u=us, p=ca.DM(pvec), q=qs)
    baked = ca.Function("myocal_leg8_baked", [xs, xds, us, qs], [baked_out["f"], baked_out["force"],
                        baked_out["moment"]], ["x", "xdot", "u", "q"], ["f", "force", "moment"]).expand()
    baked_jac = baked.factory("myocal_leg8_baked_jac", baked.name_in(), ["jac:f:x", "jac:f:xdot", "jac:f:u"])
    functions = [muscle, muscle_jac, muscle_jac_p, iso, leg_fn, leg_jac, leg_jac_p, baked, baked_jac]
    for name in muscles or []:
        i = leg.index(name)
        pm = leg.muscles[i].parameters.to_vector()
        sx, sxd, su, slm = (ca.MX.sym(nm, muscle.size1_in(nm)) for nm in ("x", "xdot", "u", "lm"))
        o = muscle(x=sx, xdot=sxd, u=su, p=ca.DM(pm), lm=slm)
        fm = ca.Function(f"myocal_{name}", [sx, sxd, su, slm], [o["f"], o["force"]], ["x", "xdot", "u", "lm"],
                         ["f", "force"]).expand()
        functions += [fm, fm.factory(f"myocal_{name}_jac", fm.name_in(), ["jac:f:x", "jac:f:xdot", "jac:f:u"])]

    cg = ca.CodeGenerator(MODEL_C, {"with_header": True})
    for fn in functions:
        cg.add(fn)
    tmp = out / ".codegen"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    cg.generate(str(tmp) + "/")
    atomic_write_text(out / MODEL_C, _void_unused((tmp / MODEL_C).read_text()))
    atomic_write_text(out / "myocal_model.h", (tmp / "myocal_model.h").read_text())
    shutil.rmtree(tmp)

    defines = [f"#define MYOCAL_P_{name.upper()} {i}" for i, name in enumerate(HILL_PARAMETERS)]
    header = [
        "/* myocal generated model: documentation of every function, argument and Jacobian sparsity.",
        f" * Muscle model: three-element Hill (gait2d), force-length {options.force_length.value}, "
        f"PEE {'on' if options.parallel_elastic else 'off'}.",
        f" * Baked parameters: {leg.name} ({leg.source}), height {leg.height_m} m.",
        " * Units: SI; Lce in optimal CE lengths, forces in Fmax inside residuals, N outside. */",
        "#ifndef MYOCAL_H", "#define MYOCAL_H", '#include "myocal_model.h"',
        f"#define MYOCAL_N_MUSCLES {n}", f"#define MYOCAL_N_HILL_PARAMETERS {len(HILL_PARAMETERS)}",
        f"#define MYOCAL_N_LEG_MUSCLE_PARAMETERS {len(LEG_MUSCLE_PARAMETERS)}", *defines,
        f"#define MYOCAL_ISO_SZ_ARG {iso.sz_arg()}", f"#define MYOCAL_ISO_SZ_RES {iso.sz_res()}",
        f"#define MYOCAL_ISO_SZ_IW {iso.sz_iw()}", f"#define MYOCAL_ISO_SZ_W {iso.sz_w()}",
        f"#define MYOCAL_LEG_SZ_ARG {leg_fn.sz_arg()}", f"#define MYOCAL_LEG_SZ_RES {leg_fn.sz_res()}",
        f"#define MYOCAL_LEG_SZ_IW {leg_fn.sz_iw()}", f"#define MYOCAL_LEG_SZ_W {leg_fn.sz_w()}",
        "",
        f"/* Muscles, in order: {', '.join(leg.muscle_names)}. */",
        f"/* The baked leg parameter vector ({pvec.size} entries, layout as the p input of myocal_leg8). */",
        f"static const double MYOCAL_LEG8_PARAMETERS[{pvec.size}] = {_c_array(pvec)};",
        "",
    ]
    for fn in functions:
        header.append(_function_doc(fn, leg.muscle_names))
        header.append("")
    header += [
        "/* Isometric equilibrium of one muscle (Vce = 0): p is a myocal_muscle parameter vector (or a",
        " * muscle's block of the leg vector), a the active state, lm the muscle-tendon length (m).",
        " * On return lce (Lceopt), force (N) and the residual (Fmax). Returns the number of iterations,",
        " * -1 if not converged to 1e-10 Fmax, -2 on an evaluation error. Parallel-fibred muscles. */",
        "int myocal_isometric_equilibrium(const double *p, double a, double lm, double tol, int max_iter,",
        "                                 double *lce, double *force, double *residual);",
        "/* n equilibria; point i uses p + i*p_stride (p_stride 0: one parameter vector for all).",
        " * Returns the number of failures. */",
        "int myocal_isometric_batch(int n, const double *p, int p_stride, const double *a, const double *lm,",
        "                           double *lce, double *force);",
        "/* Maximal isometric state of the leg: q (3, rad), a (8); p the leg parameter vector. Writes lce (8),",
        " * force (8, N) and moment (3, N m). Returns the number of muscles whose equilibrium failed. */",
        "int myocal_leg8_isometric(const double *p, const double *q, const double *a,",
        "                          double *lce, double *force, double *moment);",
        "#endif",
    ]
    atomic_write_text(out / "myocal.h", "\n".join(header) + "\n")
    atomic_write_text(out / "myocal_equilibrium.c", EQUILIBRIUM_C)
    atomic_write_text(out / "example.c", EXAMPLE_C)
    atomic_write_text(out / "Makefile", MAKEFILE)
    meta = {"functions": [f.name() for f in functions], "parameter_set": leg.name, "height_m": leg.height_m,
            "force_length": options.force_length.value, "parallel_elastic": options.parallel_elastic,
            "muscles": list(leg.muscle_names), "library": LIBRARY}
    atomic_write_text(out / "myocal_codegen.json", json.dumps(meta, indent=2) + "\n")
    return Generated(out, meta["functions"], leg, options)


def _renamed(fn: ca.Function, name: str) -> ca.Function:
    """``fn`` under a new C name (an SX function again after expansion)."""
    ins = fn.mx_in()
    return ca.Function(name, ins, fn.call(ins), fn.name_in(), fn.name_out()).expand()


def compiler() -> str | None:
    for cc in ("cc", "gcc", "clang"):
        if shutil.which(cc):
            return cc
    return None


def build(out, cflags: str = "-O2 -Wall -Wextra") -> subprocess.CompletedProcess:
    """Compile the library and the example with the system C compiler (via the generated Makefile)."""
    out = Path(out)
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (tried cc, gcc, clang)")
    if shutil.which("make"):
        cmd = ["make", "-C", str(out), f"CC={cc}", f"CFLAGS={cflags}"]
    else:
        raise RuntimeError("make not found")
    return subprocess.run(cmd, capture_output=True, text=True, check=True)


class CompiledModel:
    """Python access to a compiled library: CasADi ``external`` functions and the C equilibrium."""

    def __init__(self, out):
        self.out = Path(out)
        self.library = self.out / LIBRARY
        if not self.library.is_file():
            raise FileNotFoundError(f"{self.library} not found: run build() first")
        self.meta = json.loads((self.out / "myocal_codegen.json").read_text())
        self._c = ctypes.CDLL(str(self.library))
        d = ctypes.POINTER(ctypes.c_double)
        self._c.myocal_isometric_batch.argtypes = [ctypes.c_int, d, ctypes.c_int, d, d, d, d]
        self._c.myocal_isometric_batch.restype = ctypes.c_int
        self._c.myocal_leg8_isometric.argtypes = [d, d, d, d, d, d]
        self._c.myocal_leg8_isometric.restype = ctypes.c_int

    def function(self, name: str) -> ca.Function:
        if name not in self.meta["functions"]:
            raise KeyError(f"{name} is not in the library; it has {', '.join(self.meta['functions'])}")
        return ca.external(name, str(self.library))

    @staticmethod
    def _ptr(a):
        return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def isometric(self, parameters, activation, muscle_tendon_length):
        """Equilibria of a batch: parameters (n_p,) or (N, n_p); returns lce, force, number of failures."""
        lm = np.ascontiguousarray(np.atleast_1d(muscle_tendon_length), dtype=float)
        a = np.ascontiguousarray(np.broadcast_to(activation, lm.shape), dtype=float)
        P = np.ascontiguousarray(parameters, dtype=float)
        stride = 0 if P.ndim == 1 else P.shape[1]
        lce, force = np.zeros(lm.size), np.zeros(lm.size)
        failures = self._c.myocal_isometric_batch(lm.size, self._ptr(P), stride, self._ptr(a), self._ptr(lm),
                                                  self._ptr(lce), self._ptr(force))
        return lce, force, failures

    def leg_isometric(self, parameters, q, a):
        p, q, a = (np.ascontiguousarray(v, dtype=float) for v in (parameters, q, a))
        lce, force, moment = np.zeros(8), np.zeros(8), np.zeros(3)
        failures = self._c.myocal_leg8_isometric(self._ptr(p), self._ptr(q), self._ptr(a), self._ptr(lce),
                                                 self._ptr(force), self._ptr(moment))
        return lce, force, moment, failures


__all__ = ["generate", "build", "CompiledModel", "leg_from_fit", "compiler"]

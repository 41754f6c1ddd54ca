"""The precision a result is stated to, and whether two results make the same decisions within it.

Two runs of one problem on different machines (another CPU make, BLAS kernel, MUMPS ordering) or on
data that differ in the last bits follow different rounding, so Ipopt's iterates part after a few
iterations and two converged optima agree only to what the solver's tolerance resolves.  A result is
therefore compared, never to the bit, as:

* **decisions, exactly**: converged or not, which parameters sit at a bound, which warnings (code and
  muscle) are raised; for the loop, which effects were added and which rejected;
* **costs** within :data:`COST_RTOL` relative: Ipopt stops at a scaled KKT error of ``tol`` (1e-10 in
  the shipped problems), where the cost is stationary, so two optima of one basin differ in cost by
  ``O(tol x |gradient| x step)``, far below 1e-6; distinct local optima of the shipped problems differ by
  5-50 % (0.8166 against 1.252 on the shipped subjects);
* **parameters** within :data:`SE_FRACTION` of their standard error (a difference no statistic could
  see), or :data:`VALUE_RTOL` relative where no standard error exists (at a bound, not identifiable);
* **moments** within :data:`MOMENT_ATOL_NM` N m at every data point (the data resolve 0.1 N m).

``make bench`` (``bench/bench_precision.py``) reruns the shipped fit, loop and stretch calibration with
the data perturbed at 1e-12 relative and with another MUMPS ordering and checks them against these.
"""

from __future__ import annotations

import math

#: relative cost difference of two converged optima of the same basin
COST_RTOL = 1e-6
#: parameter difference, as a fraction of its standard error
SE_FRACTION = 0.01
#: relative parameter difference where there is no standard error
VALUE_RTOL = 1e-5
#: moment difference at a data point, N m
MOMENT_ATOL_NM = 1e-3


def _close(a, b, rtol: float, atol: float = 0.0) -> bool:
    if a is None or b is None:
        return a is b
    return abs(a - b) <= max(atol, rtol * max(abs(a), abs(b)))


def _warning_keys(doc: dict) -> set:
    return {(w.get("code"), w.get("muscle")) for w in doc.get("warnings") or ()}


def fit_differences(a: dict, b: dict) -> list[str]:
    """How the fit.json documents ``a`` and ``b`` differ beyond the stated precision (empty: the same
    result)."""
    out = []
    if a.get("success") != b.get("success"):
        out.append(f"success {a.get('success')} vs {b.get('success')}")
        return out
    if not _close(a.get("cost"), b.get("cost"), COST_RTOL):
        out.append(f"cost {a.get('cost')!r} vs {b.get('cost')!r} (relative {COST_RTOL:g})")
    pa = {p["label"]: p for p in a.get("parameters") or ()}
    pb = {p["label"]: p for p in b.get("parameters") or ()}
    if set(pa) != set(pb):
        out.append(f"parameters {sorted(set(pa) ^ set(pb))} in one only")
    for label in sorted(set(pa) & set(pb)):
        x, y = pa[label], pb[label]
        if x.get("at_bound") != y.get("at_bound"):
            out.append(f"{label}: at bound {x.get('at_bound')!r} vs {y.get('at_bound')!r}")
        se = [s for s in (x.get("standard_error"), y.get("standard_error")) if isinstance(s, (int, float))
              and math.isfinite(s) and s > 0]
        tol = SE_FRACTION * min(se) if se else VALUE_RTOL * max(abs(x["value"]), abs(y["value"]))
        if abs(x["value"] - y["value"]) > tol:
            out.append(f"{label}: {x['value']!r} vs {y['value']!r} (allowed {tol:.3g}"
                       + (f" = {SE_FRACTION:g} SE)" if se else f" = {VALUE_RTOL:g} relative)"))
    if _warning_keys(a) != _warning_keys(b):
        out.append(f"warnings {sorted(map(str, _warning_keys(a) ^ _warning_keys(b)))} in one only")
    return out


def moment_differences(a, b) -> list[str]:
    """Predicted moments (N m, the same points) that differ by more than :data:`MOMENT_ATOL_NM`."""
    if len(a) != len(b):
        return [f"{len(a)} vs {len(b)} points"]
    worst = max((abs(x - y) for x, y in zip(a, b)), default=0.0)
    return [] if worst <= MOMENT_ATOL_NM else [f"moments differ by up to {worst:.3g} N m (allowed {MOMENT_ATOL_NM:g})"]


def loop_differences(a: dict, b: dict) -> list[str]:
    """How two loop.json documents differ: the effects added and rejected exactly, the final fit's RMS
    within :data:`MOMENT_ATOL_NM`."""
    out = []
    if a.get("effects_added") != b.get("effects_added"):
        out.append(f"effects added {a.get('effects_added')} vs {b.get('effects_added')}")
    rejected = [sorted((r["effect"], r["round"]) for r in d.get("rejected") or ()) for d in (a, b)]
    if rejected[0] != rejected[1]:
        out.append(f"rejected {rejected[0]} vs {rejected[1]}")
    for stage in ("baseline", "final"):
        x, y = (a.get(stage) or {}).get("rms_Nm"), (b.get(stage) or {}).get("rms_Nm")
        if not _close(x, y, 0.0, MOMENT_ATOL_NM):
            out.append(f"{stage} RMS {x!r} vs {y!r} N m (allowed {MOMENT_ATOL_NM:g})")
    return out


__all__ = ["COST_RTOL", "SE_FRACTION", "VALUE_RTOL", "MOMENT_ATOL_NM", "fit_differences", "moment_differences",
           "loop_differences"]

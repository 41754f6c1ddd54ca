"""Ipopt options given by a user, checked before any work is done.

Ipopt (Waechter & Biegler 2006, Math Program 106:25-57) rejects unknown options and invalid
values only when a solver is created, and writes its explanation to the C-level standard
output.  :func:`ipopt_option_error` creates a solver for a one-variable problem with the
options, captures that output, and returns the explanation (or None if the options are valid).
"""

from __future__ import annotations

import functools
import math
import os
import sys
import tempfile

import casadi as ca


def _captured_stdout(action):
    """Run ``action()``; return its result (or exception) and what C code wrote to file descriptor 1."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+b") as capture:
        os.dup2(capture.fileno(), 1)
        try:
            result = action()
        except RuntimeError as exc:
            result = exc
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        capture.seek(0)
        return result, capture.read().decode("utf-8", "replace")


#: options that make Ipopt open files: refused (an option check or a fit would write or read there)
FILE_OPTIONS = {"output_file", "option_file_name", "print_options_documentation"}
#: integer options of Ipopt that users set (Ipopt would truncate 30.9 to 30 without a word)
INTEGER_OPTIONS = {"max_iter", "print_level", "file_print_level", "acceptable_iter", "print_frequency_iter",
                   "max_soc", "watchdog_shortened_iter_trigger", "limited_memory_max_history",
                   "max_resto_iter", "max_refinement_steps", "min_refinement_steps"}


def _one_error(key, value) -> str | None:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        return f"{key} = {value!r}: expected a number or a string"
    if key in FILE_OPTIONS:
        return f"{key}: not supported (it makes Ipopt read or write files); the iteration log is printed " \
               "unless --quiet"
    if isinstance(value, float) and not math.isfinite(value):
        return f"{key} = {value!r}: expected a finite number"
    if key in INTEGER_OPTIONS and isinstance(value, float) and not value.is_integer():
        return f"{key} = {value!r}: expected a whole number"
    x = ca.SX.sym("x")

    def create():
        solver = ca.nlpsol("check", "ipopt", {"x": x, "f": (x - 1) ** 2},
                           {"ipopt": {key: value, "print_level": 0, "sb": "yes"}, "print_time": False})
        solver(x0=0)  # some invalid settings (an absent linear solver) show only when solving
        return solver

    result, printed = _captured_stdout(create)
    if not isinstance(result, RuntimeError):
        status = result.stats().get("return_status")
        if status == "Invalid_Option":
            said = [line.strip() for line in printed.splitlines() if line.strip()]
            return f"{key} = {value!r}: Ipopt cannot use it (an option for a solver or library not installed?)"
        return None
    said = [line.strip() for line in printed.splitlines() if line.strip().startswith("Setting:")]
    if said:
        return f"{key} = {value!r}: " + said[0].replace(" Check the option documentation.", "")
    reason = str(result).strip().splitlines()[-1].split(": ", 1)[-1]
    if "is_int" in str(result) or "is_double" in str(result) or "type mismatch" in reason:
        reason = "wrong type (e.g. text where Ipopt expects a number)"
    return f"{key} = {value!r}: {reason}"


#: loosest convergence tolerances that still describe an optimum (Ipopt's defaults: tol 1e-8,
#: acceptable_tol 1e-6, constr_viol_tol 1e-4, dual_inf_tol 1, compl_inf_tol 1e-4, all on the
#: scaled problem): a looser value lets Ipopt stop at or near its start and call that solved
LOOSEST_TOLERANCES = {"tol": 1e-3, "acceptable_tol": 1e-2, "constr_viol_tol": 1e-2, "acceptable_constr_viol_tol": 1e-1,
                      "compl_inf_tol": 1e-2, "acceptable_compl_inf_tol": 1e-1, "dual_inf_tol": 1e3,
                      "acceptable_dual_inf_tol": 1e10}


def ipopt_option_error(options: dict) -> str | None:
    """Why Ipopt rejects ``options`` (the first offending one), or None if it accepts them; also a
    tolerance too loose for the result to be an optimum (:data:`LOOSEST_TOLERANCES`)."""
    for key, value in options.items():
        error = _one_error(key, value)
        if error is not None:
            return error
        loosest = LOOSEST_TOLERANCES.get(key)
        if loosest is not None and isinstance(value, (int, float)) and value > loosest:
            return (f"{key} = {value!r}: a tolerance this loose lets Ipopt stop near its start and call it solved; "
                    f"at most {loosest:g} gives an optimum (Ipopt's default is "
                    f"{IPOPT_OWN_DEFAULTS.get(key, 'smaller')})")
    return None


#: Ipopt's own defaults of the tolerances above (for the refusal's message)
IPOPT_OWN_DEFAULTS = {"tol": 1e-8, "acceptable_tol": 1e-6, "constr_viol_tol": 1e-4, "acceptable_constr_viol_tol": 1e-2,
             "compl_inf_tol": 1e-4, "acceptable_compl_inf_tol": 1e-2, "dual_inf_tol": 1.0,
             "acceptable_dual_inf_tol": 1e10}


#: Ipopt's options for every NLP myocal solves, unless a problem file (``[ipopt]``), the command line
#: (``--ipopt``) or the caller says otherwise: one table, each row on top of ``"all"``, a row
#: ``"KIND:FAMILY"`` on top of ``"KIND"`` (:func:`ipopt_defaults`).  Why each setting differs from
#: Ipopt's own is said here; what it was measured to do is in bench/README.md.
IPOPT_DEFAULTS = {
    # MUMPS with the QAMD ordering, which sets dense rows and columns aside: the fitted parameters
    # couple every data point (isometric) or collocation step (stretch), and the default ordering spends
    # most of a factorisation on them; no banner
    "all": {"sb": "yes", "mumps_pivot_order": 6},
    # the isometric identification: its distinct local optima differ by percent in cost, and the
    # uncertainty analysis, profiles and score tests differentiate at the optimum, so converge tightly;
    # Ipopt's table every iteration when verbose (the solver sets print_level 0 otherwise)
    "isometric": {"tol": 1e-10, "max_iter": 1000, "print_level": 5, "print_frequency_iter": 1},
    # stretch calibrations: Ipopt's tolerance, or its acceptable level (KKT error 1e-5, the objective
    # changing by less than 1e-6 relative over 10 iterations), since the objective is a mean squared error
    # whose last digits the recorded trials cannot tell apart; the adaptive barrier, and starts kept close
    # to their bounds (a start on the simulator's trajectory is already feasible)
    "stretch": {"tol": 1e-8, "acceptable_tol": 1e-5, "acceptable_iter": 10, "acceptable_obj_change_tol": 1e-6,
                "mu_strategy": "adaptive", "bound_push": 1e-6, "bound_frac": 1e-6},
    # the Hill family's stretch calibrations: the watchdog (a tentative full step) after 3 shortened
    # line-search steps instead of 10: in the flat valley near the optimum the filter rejects the full
    # Newton step again and again, and the watchdog's step is what gets through.  DM keeps Ipopt's
    # default (its line search rarely shortens a step, and it took more iterations with the option)
    "stretch:hill": {"watchdog_shortened_iter_trigger": 3},
}


def ipopt_defaults(kind: str) -> dict:
    """The options of :data:`IPOPT_DEFAULTS` for ``kind`` (``isometric``, ``stretch``, ``stretch:hill``, ...):
    a fresh dict of ``"all"``, updated by ``kind``'s parent row and its own (rows that do not exist add
    nothing, so every model family of a kind has options)."""
    options = dict(IPOPT_DEFAULTS["all"])
    parts = kind.split(":")
    if parts[0] not in IPOPT_DEFAULTS:
        raise KeyError(f"no Ipopt defaults for {kind!r}; expected one of "
                       f"{', '.join(k for k in IPOPT_DEFAULTS if k != 'all' and ':' not in k)}")
    for k in range(1, len(parts) + 1):
        options.update(IPOPT_DEFAULTS.get(":".join(parts[:k]), {}))
    return options


@functools.cache
def single_threaded_blas() -> bool:
    """Run the OpenBLAS that CasADi ships (the BLAS of MUMPS, Ipopt's linear solver) on one thread,
    unless ``OPENBLAS_NUM_THREADS``, ``GOTO_NUM_THREADS`` or ``OMP_NUM_THREADS`` says otherwise; True if
    it was set.  Called when myocal creates a solver, once per process; never raises.

    myocal already runs its solves in one process per core (multistart, folds, refits); MUMPS's BLAS
    threads on top of those only contend for the same cores: a 300-iteration solve of the loop spent
    7.5 of its 9.7 s in system time (thread hand-offs), 6.9 s in all with one thread.  The KKT systems
    here (thousands of rows) are far too small to gain from threaded BLAS.  numpy's own BLAS is
    another library and is left alone; CasADi solvers of the caller's own in the same process share
    this setting.
    """
    if any(os.environ.get(k, "").strip() for k in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")):
        return False
    try:
        import ctypes

        blas = ctypes.CDLL(os.path.join(os.path.dirname(ca.__file__), "libcasadi-tp-openblas.so.0"))
        blas.openblas_set_num_threads(1)
    except Exception:  # another CasADi build (system BLAS, Windows, macOS), no ctypes: nothing to do
        return False
    return True


__all__ = ["IPOPT_DEFAULTS", "ipopt_defaults", "ipopt_option_error", "single_threaded_blas"]

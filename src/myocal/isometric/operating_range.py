"""The physiological operating range a fitted muscle must stay in (``[constraints]`` of a problem file).

An isometric fit that may put any equilibrium at any fibre length can reach a small error with a
model no physiologist would accept: a SEE slack length near or above the muscle-tendon length puts
the fibre at a negative length, and the force there comes from an extrapolated curve.  So every
(data point, muscle) pair of the NLP is held inside a declared range of normalised fibre length
``Lce / Lceopt`` and on the stable branch of its force balance:

- ``active_fiber_length`` (default 0.5..1.8) for pairs whose muscle is active in the task (an
  agonist).  The lower end follows Falisse et al. (2017, IEEE Trans Biomed Eng 64:2253-2262), who bound
  the normalised fibre length to 0.5..1.5 when calibrating muscle-tendon parameters with CasADi and
  Ipopt; thick filaments abut the Z-discs near 0.46 Lceopt (1.27 of 2.76 um; van den Bogert et al.
  1998).  The upper end is where the active force-length curve of Millard et al. (2013, J Biomech Eng
  135:021005) ends (1.8 Lceopt): beyond it a fibre produces no active force.
- ``passive_fiber_length`` (default 0.5..2.0) for pairs whose muscle is inactive and carries force
  through its PEE only (antagonists, passive trials); 2 Lceopt (5.5 um) is where the filaments no
  longer overlap.  Only its upper end bounds the NLP: an inactive muscle shorter than its slack lengths
  carries no force, and its "fibre length" is then where the slack elements' small linear stiffnesses
  balance (:mod:`myocal.muscle.elastic`), not a length the fibre has; a passive pair below the lower
  end that carries force is reported (``fiber_length_outside_range``), as an active one would be.
- ``max_passive_force`` (default 1.0 Fmax): the PEE force of any pair at most this (the PEE of
  gait2d reaches 1 Fmax at 1 Lceopt beyond its slack length, the end of the physiological range
  of passive tension; Zajac 1989).

The stable branch: ``dg/dLce <= 0``, with ``g = F_SEE - cos(phi) (a F1 + F_PEE)`` the force balance
(:func:`myocal.muscle.hill.force_balance`).  A force balance with three roots has two on its stable
branch and one between them on which a perturbation of the fibre grows; the forward solver
(:mod:`myocal.numerics.equilibrium`) never finds that one, so the NLP may not use it either.  Of the two
stable roots the forward solver takes one; where the NLP's optimum holds a pair on the other, the fit
moves it onto the forward solver's (:func:`myocal.isometric.solve._onto_forward_branch`).  A
margin (``dg/dLce <= -0.01`` or ``-0.1`` Fmax/Lceopt for active pairs) was tried and left out: the
shipped fit's optimum has slopes well below it anyway, but the margin led its starts to worse optima.

Each bound may be ``"none"`` (the extrapolating fit of earlier versions, whose results then carry the
``fiber_length_outside_range`` warnings).  Physics-free numerics: the bounds on the NLP's
variables and the rows of its constraint vector, by pair.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: normalised fibre lengths of an active muscle (Falisse et al. 2017: 0.5; Millard et al. 2013: 1.8)
DEFAULT_ACTIVE_FIBER_LENGTH = (0.5, 1.8)
#: normalised fibre lengths of a muscle carrying passive force only (no filament overlap beyond 2)
DEFAULT_PASSIVE_FIBER_LENGTH = (0.5, 2.0)
#: largest PEE force of any pair, Fmax
DEFAULT_MAX_PASSIVE_FORCE = 1.0
#: a pair counts as sitting at a bound of its range within this many Lceopt of it
AT_BOUND_TOLERANCE = 1e-4


@dataclass(frozen=True)
class OperatingRange:
    """The ``[constraints]`` of a problem: None where ``"none"`` was declared."""

    active_fiber_length: tuple[float, float] | None = DEFAULT_ACTIVE_FIBER_LENGTH
    passive_fiber_length: tuple[float, float] | None = DEFAULT_PASSIVE_FIBER_LENGTH
    max_passive_force: float | None = DEFAULT_MAX_PASSIVE_FORCE

    @property
    def bounded(self) -> bool:
        """Whether any pair is bounded (and so held on the stable branch)."""
        return self.active_fiber_length is not None or self.passive_fiber_length is not None

    def pair_range(self, active: bool) -> tuple[float, float] | None:
        return self.active_fiber_length if active else self.passive_fiber_length

    def fiber_bounds(self, pair_active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of every pair's normalised fibre length (``-inf``/``inf`` where free)."""
        active = np.asarray(pair_active, dtype=bool)
        lower, upper = np.full(active.size, -np.inf), np.full(active.size, np.inf)
        if self.active_fiber_length is not None:
            lower[active], upper[active] = self.active_fiber_length
        if self.passive_fiber_length is not None:  # the upper end only (module docstring)
            upper[~active] = self.passive_fiber_length[1]
        return lower, upper

    def declared_bounds(self, pair_active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each pair's declared range (both ends, ``-inf``/``inf`` where ``"none"``): what warnings check."""
        active = np.asarray(pair_active, dtype=bool)
        lower, upper = self.fiber_bounds(active)
        if self.passive_fiber_length is not None:
            lower[~active] = self.passive_fiber_length[0]
        return lower, upper

    def rows(self, parallel_elastic: bool) -> tuple[str, ...]:
        """The constraint rows of every pair, in order: its force balance, then (if bounded) the slope
        of its force balance, then (with a PEE and a force limit) its PEE force."""
        rows = ("force_balance",)
        if self.bounded:
            rows += ("stable_branch",)
        if parallel_elastic and self.max_passive_force is not None:
            rows += ("passive_force",)
        return rows

    def constraint_bounds(self, pair_active: np.ndarray, parallel_elastic: bool) -> tuple[np.ndarray, np.ndarray]:
        """``lbg, ubg`` of the NLP's constraint vector: the rows of :meth:`rows`, each a block over the pairs."""
        active = np.asarray(pair_active, dtype=bool)
        K = active.size
        lower, upper = [np.zeros(K)], [np.zeros(K)]
        if self.bounded:
            held = np.array([self.pair_range(bool(a)) is not None for a in active], dtype=bool)
            lower.append(np.full(K, -np.inf))
            upper.append(np.where(held, 0.0, np.inf))
        if parallel_elastic and self.max_passive_force is not None:
            lower.append(np.full(K, -np.inf))
            upper.append(np.full(K, self.max_passive_force))
        return np.concatenate(lower), np.concatenate(upper)

    def as_dict(self) -> dict:
        """The declared range as fit.json's ``constraints`` record it (None: ``"none"``)."""
        return {"active_fiber_length": None if self.active_fiber_length is None else list(self.active_fiber_length),
                "passive_fiber_length": None if self.passive_fiber_length is None
                else list(self.passive_fiber_length),
                "max_passive_force": self.max_passive_force, "stable_branch": self.bounded}


def at_bounds(fiber_length: np.ndarray, pair_active: np.ndarray, pair_muscle: np.ndarray,
              limits: OperatingRange) -> dict:
    """Per muscle, how many pairs sit at the lower and at the upper end of their range."""
    lower, upper = limits.fiber_bounds(pair_active)
    out = {}
    for muscle in dict.fromkeys(pair_muscle):
        sel = pair_muscle == muscle
        out[str(muscle)] = {"lower": int(np.count_nonzero(sel & (fiber_length - lower <= AT_BOUND_TOLERANCE))),
                            "upper": int(np.count_nonzero(sel & (upper - fiber_length <= AT_BOUND_TOLERANCE)))}
    return out


#: a pair counts as carrying force from this fraction of its Fmax on
LOADED_FRACTION = 0.01


def per_muscle(state: dict) -> dict:
    """Per muscle: ``fiber_length_at_data`` ([min, max] Lceopt over its active pairs; None if it is never
    active) and ``passive_force_max_fmax`` (its largest PEE force over all its pairs, Fmax)."""
    out = {}
    for muscle in dict.fromkeys(state["muscle"]):
        sel = state["muscle"] == muscle
        act = sel & state["active"]
        lengths = state["fiber_length"][act]
        out[str(muscle)] = {
            "fiber_length_at_data": [float(lengths.min()), float(lengths.max())] if lengths.size else None,
            "passive_force_max_fmax": float(max(state["passive_force"][sel].max(), 0.0))}
    return out


def outside_warnings(state: dict, file: str) -> list[dict]:
    """``fiber_length_outside_range`` warnings: muscles carrying force (above :data:`LOADED_FRACTION` Fmax) at
    fibre lengths outside the default physiological range of their pairs."""
    lower, upper = OperatingRange().declared_bounds(state["active"])
    lce, force = state["fiber_length"], state["force"]
    bad = ((lce < lower - AT_BOUND_TOLERANCE) | (lce > upper + AT_BOUND_TOLERANCE)) & \
        (force > LOADED_FRACTION * state["fmax"])
    out = []
    for muscle in dict.fromkeys(state["muscle"][bad]):
        sel = bad & (state["muscle"] == muscle)
        ranges = sorted({f"{lo:g}..{hi:g}" for lo, hi in zip(lower[sel], upper[sel])})
        cause = ("a SEE slack length near or above the muscle-tendon length does this" if np.any(lce[sel] < lower[sel])
                 else "a fibre stretched beyond the end of its force-length curve")
        out.append({"code": "fiber_length_outside_range", "file": file, "muscle": str(muscle),
                    "message": f"{muscle}: the fitted model carries force at fibre lengths outside the "
                               f"physiological range ({lce[sel].min():.2f} to {lce[sel].max():.2f} Lceopt, outside "
                               f"{' / '.join(ranges)}) at {int(sel.sum())} of {int((state['muscle'] == muscle).sum())}"
                               f" of its data points, up to {force[sel].max():.0f} N; its parameters fit the moments "
                               f"through an extrapolated curve ({cause}); fit it with the default [constraints]"})
    heavy = state["passive_force"] > DEFAULT_MAX_PASSIVE_FORCE * (1 + 1e-6)
    for muscle in dict.fromkeys(state["muscle"][heavy]):
        sel = heavy & (state["muscle"] == muscle)
        out.append({"code": "passive_force_above_range", "file": file, "muscle": str(muscle),
                    "message": f"{muscle}: its PEE carries up to {state['passive_force'][sel].max():.2f} Fmax at "
                               f"{int(sel.sum())} of its data points, beyond the {DEFAULT_MAX_PASSIVE_FORCE:g} Fmax of "
                               "a physiological passive muscle: the fit asks the PEE for what other structures (or a "
                               "stiffer tendon) carry; fit it with the default [constraints]"})
    return out


__all__ = ["OperatingRange", "at_bounds", "per_muscle", "outside_warnings", "DEFAULT_ACTIVE_FIBER_LENGTH", "DEFAULT_PASSIVE_FIBER_LENGTH",
           "DEFAULT_MAX_PASSIVE_FORCE"]

"""Candidate effects: declared, parametrised extensions of the leg model.

Each effect adds a few free parameters and changes the model through one or more
hooks of the identification NLP (:func:`myocal.isometric.identification.assemble`): the
true joint angles, the muscle--tendon path (length and moment arms), the
activations, the muscle parameters, or an additive joint moment.  With its
parameters at their neutral values every effect leaves the model unchanged, which
is what the loop's score test (:mod:`myocal.isometric.loop`) needs.  There is no separate
code path per effect: the same NLP, the same equilibrium constraints.

Every hook receives CasADi expressions and returns CasADi expressions.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..body.leg import JOINTS

DEG = np.pi / 180.0


@dataclass(frozen=True)
class EffectParameter:
    name: str
    neutral: float
    lower: float
    upper: float
    scale: float
    unit: str
    score: bool = True  #: tested by the score test (False: a shape parameter, fixed while testing)
    #: one value per subject (the physics differs between subjects, e.g. a dynamometer re-aligned for
    #: each), not one shared by all
    per_subject: bool = False
    muscle: str | None = None  #: the muscle the parameter belongs to (a per-muscle effect)


class Effect:
    """Base class: every hook is the identity."""

    name = "effect"
    #: a typical size in human data, parameter name -> value, for planting the effect in generated data
    #: (``myocal synth --effect NAME=M`` plants M times it; parameters not listed plant their neutral value)
    typical: dict = {}
    #: what the effect predicts in the residual (its sensitivity), for reports
    predicts = ""
    #: why some of its directions may be aliased with free muscle parameters, and what would separate them
    aliasing_hint = ("its effect on the moments is what a change of the named free parameters would do; fix those "
                     "parameters, or add data where the two differ")

    def parameters(self, leg) -> list[EffectParameter]:
        """The effect's parameters for ``leg`` (:class:`myocal.body.leg.Leg`), neutral values included."""
        raise NotImplementedError

    def activates_antagonists(self) -> bool:
        """Does the effect give inactive (antagonist) muscles an activation?  Then the NLP must
        keep their equilibria even without a PEE."""
        return False

    def changes_path(self) -> bool:
        return type(self).path is not Effect.path

    def true_posture(self, q, theta, ctx):
        return q

    def path(self, L0, r0, q, theta, ctx):
        """Muscle--tendon length and moment arms (3) at true joint angles ``q``."""
        return L0 - ca.dot(r0, q), r0

    def activation(self, a, theta, ctx):
        return a

    def muscle_parameters(self, p: dict, theta, ctx) -> dict:
        return p

    def extra_moment(self, q, theta, ctx):
        return 0


#: The candidate effects of the residual loop, by name, in the order they were registered
#: (:func:`register_effect`).
CANDIDATES: dict[str, type[Effect]] = {}


def register_effect(cls: type[Effect]) -> type[Effect]:
    """Make ``cls`` a candidate effect of the loop, of ``myocal synth --effect`` and of every result file
    (a class decorator, like :func:`myocal.muscle.model.register` for muscle models).

    ``cls`` subclasses :class:`Effect` with a new ``name`` and a ``typical`` size: parameter name ->
    value for planting it in generated data (parameters not listed plant their neutral value).  An
    effect declared anywhere (a user's module, a test file) is then a candidate like the shipped ones.
    """
    if not (isinstance(cls, type) and issubclass(cls, Effect)):
        raise TypeError(f"{cls!r} is not a subclass of myocal.isometric.effects.Effect")
    name = cls.__dict__.get("name")
    if not isinstance(name, str) or not name.isidentifier() or name == Effect.name:
        raise ValueError(f"{cls.__name__} needs a name of its own (an identifier, as in files and on the command "
                         f"line), not {name!r}")
    existing = CANDIDATES.get(name)
    if existing is not None and existing is not cls:
        raise ValueError(f"an effect named {name!r} is already registered "
                         f"({existing.__module__}.{existing.__qualname__})")
    if not isinstance(cls.typical, dict) or not all(isinstance(k, str) and isinstance(v, (int, float))
                                                    for k, v in cls.typical.items()):
        raise ValueError(f"{cls.__name__}.typical must map parameter names to typical values")
    CANDIDATES[name] = cls
    return cls


@dataclass
class Context:
    """Where a hook is evaluated: the subject, task, muscle and its role."""

    subject: object = None
    task: object = None
    muscle: str | None = None
    agonist: bool = False
    joint_ranges: dict | None = None  #: per joint (lo, hi) of the data, rad
    q: object = None  #: true joint angles of the point (CasADi, rad)


@register_effect
class PassiveJointMoment(Effect):
    """``passive_joint_moment``: passive elastic joint moments that grow at the ends of the range.

    Physiology: stretched muscles (PEE), ligaments and joint capsules resist motion
    near the ends of the range; dynamometers measure them with the active moment
    (e.g. the passive terms ``B1 exp(k1 theta) + B2 exp(k2 theta)`` of Anderson et al.
    2007; Riener & Edrich 1999, J Biomech 32:539-544).  Per joint, in the flexion
    direction: ``M_p = b_lo exp(-k (q - q_lo)) - b_hi exp(k (q - q_hi))``, with
    ``q_lo, q_hi`` the ends of the joint range seen in the data and ``k`` a shape
    parameter (1/rad).  Added to the task moment with the task's sign.
    """

    name = "passive_joint_moment"
    typical = {"hip_low_end_Nm": 25.0, "hip_high_end_Nm": 25.0, "knee_low_end_Nm": 8.0, "knee_high_end_Nm": 15.0,
               "ankle_low_end_Nm": 10.0, "ankle_high_end_Nm": 15.0, "stiffness_per_rad": 6.0}
    predicts = "residual growing exponentially towards the ends of a joint's range, of opposite sign at the two ends"

    def parameters(self, leg):
        out = []
        for j in JOINTS:
            out.append(EffectParameter(f"{j}_low_end_Nm", 0.0, -500.0, 500.0, 10.0, "N m"))
            out.append(EffectParameter(f"{j}_high_end_Nm", 0.0, -500.0, 500.0, 10.0, "N m"))
        out.append(EffectParameter("stiffness_per_rad", 5.0, 1.0, 25.0, 5.0, "1/rad", score=False))
        return out

    def extra_moment(self, q, theta, ctx):
        j = ctx.task.joint_index
        lo, hi = ctx.joint_ranges[JOINTS[j]]
        k = theta["stiffness_per_rad"]
        flexion = (theta[f"{JOINTS[j]}_low_end_Nm"] * ca.exp(-k * (q[j] - lo))
                   - theta[f"{JOINTS[j]}_high_end_Nm"] * ca.exp(k * (q[j] - hi)))
        return ctx.task.direction * flexion


@register_effect
class AngleOffset(Effect):
    """``angle_offset``: a constant offset between measured and true joint angle, per joint.

    Physiology/measurement: the dynamometer axis is never exactly on the joint's
    axis, and soft tissue lets the limb rotate against the attachment, so the true
    angle differs from the recorded one (Arampatzis et al. 2004, J Biomech
    37:1817-1822 report several degrees at the ankle).  ``q_true = q_measured + delta``.
    The dynamometer is aligned anew for every subject, so each subject has its own offsets
    (one per joint).
    """

    name = "angle_offset"
    typical = {"hip_offset_rad": 6 * DEG, "knee_offset_rad": -6 * DEG, "ankle_offset_rad": 5 * DEG}
    predicts = "residual proportional to the slope of the moment-angle curve: of opposite sign on its two flanks"
    aliasing_hint = ("with constant moment arms an angle offset common to all subjects shifts every muscle-tendon "
                     "length crossing the joint, exactly as a change of those muscles' SEE slack lengths does; fix "
                     "the slack lengths, or measure the joint at two or more postures of the other joints (the "
                     "bi-articular muscles then tell the two apart)")

    def parameters(self, leg):
        return [EffectParameter(f"{j}_offset_rad", 0.0, -25 * DEG, 25 * DEG, 0.1, "rad", per_subject=True)
                for j in JOINTS]

    def true_posture(self, q, theta, ctx):
        return q + ca.vertcat(*[theta[f"{j}_offset_rad"] for j in JOINTS])


@register_effect
class Coactivation(Effect):
    """``coactivation``: antagonists partly active during a maximal effort.

    Physiology: antagonist muscles are co-activated in maximal voluntary efforts,
    typically 5-20 % of their maximum, more in older adults (Macaluso et al. 2002,
    Muscle Nerve 25:858-863).  Per joint, antagonists spanning the task's joint get
    activation ``c_joint`` instead of 0; bi-articular antagonists then carry the
    posture of their other joint into the residual.
    """

    name = "coactivation"
    typical = {"hip_antagonist_activation": 0.12, "knee_antagonist_activation": 0.15,
               "ankle_antagonist_activation": 0.12}
    predicts = "moments below the model where the antagonists are strong, depending also on the other joint"

    def parameters(self, leg):
        return [EffectParameter(f"{j}_antagonist_activation", 0.0, 0.0, 0.6, 0.1, "1") for j in JOINTS]

    def activates_antagonists(self) -> bool:
        return True

    def activation(self, a, theta, ctx):
        if ctx.agonist or ctx.task.passive:  # a relaxed (passive) sweep has no antagonists
            return a
        return theta[f"{JOINTS[ctx.task.joint_index]}_antagonist_activation"]


@register_effect
class OptimalLengthScale(Effect):
    """``optimal_length_scale``: effective optimal CE length differing from morphology.

    Physiology: fibres partly in series, non-uniform sarcomere lengths and
    aponeurosis compliance make the muscle's effective optimal length differ from
    2.76 um x sarcomere count; van den Bogert et al. (1998) proposed it for the
    plantarflexors.  ``Lceopt = s_m Lceopt,morphology`` per muscle.
    """

    name = "optimal_length_scale"
    typical = {"soleus_scale": 1.5, "gastrocnemius_scale": 1.4, "vasti_scale": 0.85}
    predicts = "moment-angle curves wider or narrower than the model, shifted for the muscles concerned"

    def parameters(self, leg):
        return [EffectParameter(f"{m}_scale", 1.0, 0.5, 2.5, 1.0, "1") for m in leg.muscle_names]

    def muscle_parameters(self, p, theta, ctx):
        p = dict(p)
        p["optimal_fiber_length"] = p["optimal_fiber_length"] * theta[f"{ctx.muscle}_scale"]
        return p


@register_effect
class MomentArmVariation(Effect):
    """``moment_arm_variation``: moment arms that change with joint angle.

    Physiology: moment arms of real muscles vary over the range (e.g. the patellar
    tendon's with knee angle; Spoor & van Leeuwen 1992; Maganaris 2004), whereas the
    gait2d model's are constant.  Per joint ``r(q) = r0 (1 + c (q - q_mid))``, ``q_mid``
    the middle of the data's range; the length is its integral,
    ``Lm = L0 - sum_j r0_j [q_j + c_j ((q_j - q_mid)^2 - q_mid^2) / 2]``.
    """

    name = "moment_arm_variation"
    typical = {"hip_relative_slope_per_rad": -0.3, "knee_relative_slope_per_rad": 0.35,
               "ankle_relative_slope_per_rad": 0.3}
    predicts = "residual that grows linearly with the distance from mid-range, and curves shifted"

    def parameters(self, leg):
        return [EffectParameter(f"{j}_relative_slope_per_rad", 0.0, -1.2, 1.2, 0.2, "1/rad") for j in JOINTS]

    def path(self, L0, r0, q, theta, ctx):
        c = ca.vertcat(*[theta[f"{j}_relative_slope_per_rad"] for j in JOINTS])
        mid = ca.DM([np.mean(ctx.joint_ranges[j]) for j in JOINTS])
        length = L0 - ca.dot(r0, q + c * ((q - mid) ** 2 - mid**2) / 2)
        return length, r0 * (1 + c * (q - mid))


@register_effect
class ActivationDeficit(Effect):
    """``activation_deficit``: incomplete voluntary activation, possibly depending on joint angle.

    Physiology: interpolated-twitch studies show that maximal voluntary efforts
    activate 80-100 % of the muscle, less at some joint angles (e.g. knee extensors
    at short lengths; Becker & Awiszus 2001, Eur J Appl Physiol 85:404-410).  Per
    joint ``a = 1 - d0 - d1 (q - q_mid)`` for the agonists.
    """

    name = "activation_deficit"
    typical = {"hip_deficit": 0.08, "knee_deficit": 0.12, "ankle_deficit": 0.06, "knee_deficit_slope_per_rad": -0.1}
    predicts = "moments below the model by a fraction that is constant or changes linearly along the range"

    def parameters(self, leg):
        out = []
        for j in JOINTS:
            out.append(EffectParameter(f"{j}_deficit", 0.0, 0.0, 0.6, 0.1, "1"))
            out.append(EffectParameter(f"{j}_deficit_slope_per_rad", 0.0, -0.8, 0.8, 0.1, "1/rad"))
        return out

    def activation(self, a, theta, ctx):
        if not ctx.agonist:
            return a
        j = JOINTS[ctx.task.joint_index]
        mid = float(np.mean(ctx.joint_ranges[j]))
        return a * (1 - theta[f"{j}_deficit"] - theta[f"{j}_deficit_slope_per_rad"] * (ctx.q[ctx.task.joint_index] - mid))


@register_effect
class MuscleStrength(Effect):
    """``muscle_strength``: the distribution of strength over the muscles differs from morphology.

    Physiology: Fmax = sigma_max x PCSA takes one maximal stress for every muscle and PCSAs from a few
    cadavers, while specific tension varies between muscles (fibre-type mix, architecture) and PCSAs
    vary between people by muscle, not by one factor (Ward et al. 2009, Clin Orthop Relat Res 467:1074;
    Handsfield et al. 2014, J Biomech 47:631).  Measured task peaks over the model's summed Fmax x
    moment arm differ by task (1.51 for hip flexion, 0.39-0.61 for the others on the shipped subjects):
    one strength scale per subject cannot serve both.  ``Fmax_m = s_m Fmax_m,morphology`` per muscle,
    shared by the subjects (whose own strength scales multiply it).

    A factor common to every muscle is each subject's strength scale: the muscle with the largest Fmax
    (the vasti in gait2d) is the reference, its scale fixed at 1, so that the other scales are the
    ratios the data can show.
    """

    name = "muscle_strength"
    typical = {"fmax_scale[glutei]": 1.4, "fmax_scale[hamstrings]": 0.75}
    predicts = "the tasks a muscle serves too strong or too weak by that muscle's share of their moment"
    aliasing_hint = ("a factor common to every muscle's Fmax is each subject's strength scale; only the ratios "
                     "between muscles (relative to the reference muscle) are identifiable")

    @staticmethod
    def reference_muscle(leg) -> str:
        forces = [m.parameters.max_isometric_force for m in leg.muscles]
        return leg.muscles[int(np.argmax(forces))].name

    def parameters(self, leg):
        reference = self.reference_muscle(leg)
        return [EffectParameter(f"fmax_scale[{m}]", 1.0, 0.25, 4.0, 1.0, "1", muscle=m)
                for m in leg.muscle_names if m != reference]

    def muscle_parameters(self, p, theta, ctx):
        key = f"fmax_scale[{ctx.muscle}]"
        if key not in theta:  # the reference muscle
            return p
        p = dict(p)
        p["max_isometric_force"] = p["max_isometric_force"] * theta[key]
        return p


def make_effect(name: str) -> Effect:
    try:
        return CANDIDATES[name]()
    except KeyError:
        raise KeyError(f"unknown effect {name!r}; expected one of {', '.join(CANDIDATES)}") from None


def planted_values(name: str, magnitude: float, leg, strict: bool = False) -> dict:
    """Parameter values of effect ``name`` at ``magnitude`` x its typical size (shape parameters unscaled).

    Values beyond the effect's bounds are clipped to them, or, with ``strict``, refused (ValueError)."""
    effect = make_effect(name)
    values = {}
    for p in effect.parameters(leg):
        typical = effect.typical.get(p.name, p.neutral)
        v = typical if not p.score else p.neutral + magnitude * (typical - p.neutral)
        if strict and not p.lower <= v <= p.upper:
            raise ValueError(f"puts {p.name} at {v:g}, outside its range {p.lower:g}..{p.upper:g} {p.unit}")
        values[p.name] = float(np.clip(v, p.lower, p.upper))
    return values

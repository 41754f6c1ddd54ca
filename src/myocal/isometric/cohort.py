"""Cohort calibration: a population stage, then every subject on its own with the population as prior.

1. **Population stage**: the problem's shared fit (on every subject, or on the declared subset
   ``[cohort] population_subjects``), the parameters marked ``sharing = "personal"`` taken as
   one population value; shared parameters are fixed at their estimates from here on.
2. **Personal stage**: each subject fitted alone, its personal parameters with the population
   prior (MAP, empirical Bayes): ``ln theta_i ~ N(mu, tau^2)`` for positive parameters (a
   log-normal population), ``theta_i ~ N(mu, tau^2)`` for others; ``per_subject`` parameters
   are the subject's own without a prior.  ``mu`` starts at the population stage's value, ``tau``
   at ``[cohort] initial_spread``.
3. **Hierarchical rounds** (``[cohort] rounds``): the population prior re-estimated from the
   personal estimates and the personal fits repeated until it settles, a two-stage method in the
   spirit of the iterative two-stage method (Steimer et al. 1984, Drug Metab Rev 15:265-292).  Each
   subject's Laplace posterior is inverted to its data-only estimate ``y_i`` of variance ``s_i^2``
   (:func:`data_only`), and the population is the normal random-effects model
   ``y_i ~ N(mu, tau^2 + s_i^2)`` of meta-analysis: ``tau`` by REML (Viechtbauer 2005, J Educ Behav
   Stat 30:261-293; the iterative two-stage EM would converge to the ML estimate, smaller by about
   (n-1)/n), ``mu`` its GLS mean.  The 95 % interval of the population mean is the modified
   Hartung-Knapp-Sidik-Jonkman one (a t quantile with n-1 degrees of freedom, the SE at least the GLS
   one ``1 / sqrt(sum 1 / (tau^2 + s_i^2))``), so that an estimated ``tau`` does not make it too
   narrow for small cohorts; it is conditional on the shared parameters and on the linearisation.
   A subject whose data say nothing adds nothing; a personal estimate at a bound has no data-only
   estimate and is left out (counted in population.json).  Shrinkage (Savic & Karlsson 2009, AAPS J
   11:558-569) is ``1 - SD(m_i) / omega``, ``omega`` the prior SD of the last round: near 0 the
   subjects' data determine their values, near 1 the prior does.

The personal fits run on Dask (:mod:`dask.distributed`): a ``LocalCluster`` with one worker process
per core by default, or an existing scheduler.  Each subject's result is written as it arrives
(``DIR/subjects/<id>.json``), with the round and the prior it was fitted under, so a killed run
resumes where it stopped (``--resume``) and gives the same numbers.  The shared parameters'
uncertainty is not propagated into the personal intervals (they are conditional on it).
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..body.leg import ALL_TASKS, Leg
from ..errors import ConvergenceError, InputError
from ..fileio import atomic_write_json, open_growing_folder
from ..runtime import progress
from ..runtime.cluster import DaskRunner
from .hierarchical import (initial_prior, parameter_key, parameter_label, population_summary, posterior,
                           prior_change, prior_key, update_prior)
from .nlp import compiled_from_template, equilibrium_start
from .resolution import FreeParameter, Identification, resolve
from .solve import result_warnings, solve
from .problem import ProblemSpec, is_positive, line_of
from .subjects import Subject, file_digest, load_subjects, subject_digest

Z95 = 1.959963984540054  #: the personal (Wald) intervals
COHORT_KIND = "cohort"
STATE_FILE = "state.json"


# ---------------------------------------------------------------------------------------------
# the population stage


def population_spec(spec: ProblemSpec) -> ProblemSpec:
    """The problem of the population stage: personal parameters per subject, without a prior.

    Not one shared value: a strength or a slack length forced equal across subjects leaves a misfit that
    the shared parameters would absorb (biased), and makes a slow, badly conditioned NLP."""
    return replace(spec, parameters=tuple(replace(p, sharing="per_subject") if p.sharing == "personal" else p
                                          for p in spec.parameters))


def check_cohort_problem(spec: ProblemSpec) -> None:
    text = spec.path.read_text(encoding="utf-8-sig")
    if not any(p.sharing == "personal" for p in spec.parameters):
        raise InputError(spec.path, "a cohort needs at least one parameter with sharing = \"personal\" (each "
                                    "subject's own value, with the population as prior); this problem has none")
    if not spec.noise_declared and spec.weighting == "task_peak":
        raise InputError(spec.path, "a cohort weighs each subject's data against the population prior with one "
                                    "noise variance; with weighting = \"task_peak\" the weights differ between "
                                    "subjects and so would their noise: declare the noise ([objective] noise_sd_Nm, "
                                    "noise_sd_relative or noise_sd_from_data) or use weighting = \"none\" (one noise "
                                    "SD in N m for every subject, estimated in the population stage)",
                         line=line_of(text, "weighting", "objective"))
    for p in spec.parameters:
        if p.sharing == "personal" and p.prior is not None:
            raise InputError(spec.path, f"[parameters.{p.name}] a personal parameter's prior is the population; "
                                        "remove its prior (or make it shared)",
                             line=line_of(text, "prior", f"parameters.{p.name}"))
        if p.reference_subject is not None:
            raise InputError(spec.path, f"[parameters.{p.name}] reference_subject has no meaning in a cohort: the "
                                        "population prior sets the scale; remove it",
                             line=line_of(text, "reference_subject", f"parameters.{p.name}"))


def population_subjects(spec: ProblemSpec, subjects: list[Subject]) -> list[Subject]:
    """The subjects of the population stage: all, a seeded sample, or the declared ids."""
    chosen = spec.cohort.population_subjects
    if chosen is None:
        return subjects
    text = spec.path.read_text(encoding="utf-8-sig")
    line = line_of(text, "population_subjects", "cohort")
    if isinstance(chosen, int):
        if chosen > len(subjects):
            raise InputError(spec.path, f"[cohort] population_subjects = {chosen}, but the cohort has "
                                        f"{len(subjects)} subjects", line=line)
        pick = np.sort(np.random.default_rng(spec.seed).choice(len(subjects), chosen, replace=False))
        return [subjects[i] for i in pick]
    by_id = {s.id: s for s in subjects}
    missing = [i for i in chosen if i not in by_id]
    if missing:
        raise InputError(spec.path, f"[cohort] population_subjects names {', '.join(missing)}, not among the "
                                    "cohort's subjects", line=line)
    return [by_id[i] for i in chosen]


def _bake(leg: Leg, free, values) -> Leg:
    """The leg with the population values of the shared (and population-stage personal) muscle parameters."""
    muscles = list(leg.muscles)
    strength = 1.0
    for f, v in zip(free, values):
        if f.subject is None and f.effect is None:
            if f.muscle is None:  # a shared strength scale: every Fmax
                strength = float(v)
                continue
            k = leg.index(f.muscle)
            muscles[k] = replace(muscles[k], parameters=replace(muscles[k].parameters, **{f.name: float(v)}))
    muscles = [replace(m, parameters=replace(m.parameters, max_isometric_force=m.parameters.max_isometric_force
                                             * strength)) for m in muscles]
    return replace(leg, muscles=tuple(muscles))


def run_population_stage(spec: ProblemSpec, subjects: list[Subject], workers=None, verbose=False) -> dict:
    """Solve the population stage; its record (JSON-able) for ``state.json`` and the report."""
    pop = population_subjects(spec, subjects)
    ident = resolve(population_spec(spec), [s.path for s in pop])
    result = solve(ident, verbose=verbose, workers=workers)
    if not result.success:
        raise ConvergenceError(f"the population stage did not converge ({result.status} after {result.iterations} "
                               "iterations); no cohort without it. Raise [ipopt] max_iter, try more [multistart] "
                               "starts, or declare [cohort] population_subjects (a subset)")
    info = result.information
    noise_variance = None if spec.noise_declared else float(info.noise_variance)
    return {
        "status": result.status, "iterations": result.iterations, "wall_time_s": result.wall_time_s,
        "cost": result.cost, "subjects": [s.id for s in pop], "noise_variance": noise_variance,
        "subject_paths": [str(s.path) for s in pop],  # in the stage's order: its labels follow it
        "n_starts_at_best": result.n_starts_at_best, "warnings": result_warnings(result),
        "parameters": [{"label": e.parameter.label, "name": e.parameter.name, "muscle": e.parameter.muscle,
                        "subject": e.parameter.subject, "value": e.value, "standard_error": e.standard_error,
                        "at_bound": e.at_bound, "reason": e.reason, **{k: v for k, v in e.interval().items()}}
                       for e in result.estimates],
    }


@dataclass(frozen=True)
class Template:
    """What every subject's personal identification is made of (picklable: sent to the workers)."""

    spec: ProblemSpec  #: the problem, one start
    leg: Leg  #: the population values baked in
    personal: tuple  #: FreeParameter of each personal parameter (subject None; start: population value)
    own: tuple  #: FreeParameter of each per_subject parameter (subject None)
    noise_variance: float | None  #: s^2 of the weighted errors (population stage), None when declared


def template(spec: ProblemSpec, stage: dict, subjects: list[Subject] | None = None) -> Template:
    """The personal identification's parts, rebuilt from the population stage's record (so a resumed
    run needs only ``state.json``); the stage's subjects found among ``subjects`` by id when given."""
    pspec = population_spec(spec)
    by_id = {s.id: s.path for s in subjects or ()}
    paths = [by_id.get(sid, Path(p)) for sid, p in zip(stage["subjects"], stage["subject_paths"])] \
        if "subjects" in stage else [Path(p) for p in stage["subject_paths"]]
    ident = resolve(pspec, paths)
    values = [p["value"] for p in stage["parameters"]]
    if [f.label for f in ident.free] != [p["label"] for p in stage["parameters"]]:
        raise InputError(spec.path, "the population stage on record does not match this problem's parameters; "
                                    "run without --resume")
    personal_names = {p.name for p in spec.parameters if p.sharing == "personal"}
    own_names = {p.name for p in spec.parameters if p.sharing == "per_subject"}
    by_key: dict = {}
    for f, v in zip(ident.free, values):
        if f.subject is not None and f.effect is None:
            by_key.setdefault(parameter_key(f), (f, []))[1].append(v)
    personal, own = [], []
    for key, (f, vs) in by_key.items():
        if f.name in personal_names:
            # the population centre to start from: the median over the stage's subjects (log scale for
            # positive parameters, where a mean would be pulled by a subject at a bound)
            centre = float(np.exp(np.median(np.log(vs)))) if is_positive(f.name) else float(np.median(vs))
            personal.append(replace(f, subject=None, start=float(np.clip(centre, f.lower, f.upper))))
        elif f.name in own_names:
            own.append(replace(f, subject=None))
    return Template(replace(spec, starts=1), _bake(ident.leg, ident.free, values), tuple(personal), tuple(own),
                    stage["noise_variance"])


# ---------------------------------------------------------------------------------------------
# the population prior


# ---------------------------------------------------------------------------------------------
# one subject (runs on a worker)


def personal_free(tmpl: Template, subject_id: str, prior: dict | None) -> list[FreeParameter]:
    free = []
    for f in tmpl.personal:
        f = replace(f, subject=subject_id)
        if prior is not None:
            pr = prior[parameter_label(f)]
            centre = math.exp(pr["mean"]) if pr["log"] else pr["mean"]
            f = replace(f, start=float(np.clip(centre, f.lower, f.upper)), prior_mean=pr["mean"], prior_sd=pr["sd"],
                        prior_source="population", prior_log=pr["log"])
        free.append(f)
    return free + [replace(f, subject=subject_id) for f in tmpl.own]


#: seeded starts tried when a subject's fit from the population centre does not converge, and their
#: log-scale spread around it; Ipopt's cold-start settings for them (``solve`` warm-starts a given x0)
EXTRA_STARTS, EXTRA_START_SPREAD = 3, 0.05
COLD_START = {"mu_init": 0.1, "bound_push": 0.01, "bound_frac": 0.01}

#: this process's template NLPs (a Dask worker keeps them for every subject and round it is given)
_TEMPLATES: dict = {}
_LOCK = threading.Lock()


def _finite(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _failed(subject_id: str, prior: dict | None, round_: int, exc: BaseException) -> dict:
    return {"subject": subject_id, "round": round_, "prior_key": prior_key(prior) if prior else None, "prior": prior,
            "status": "failed", "reason": f"{type(exc).__name__}: {exc}"}


def failed_job(job: tuple, exc: BaseException) -> dict:
    """The record of a job ``(subject, prior, round)`` whose task failed (a worker that died)."""
    subject, prior, round_ = job
    return _failed(getattr(subject, "id", "?"), prior, round_, exc)


def fit_subjects(tmpl: Template, jobs: list[tuple]) -> list[dict]:
    """:func:`fit_subject` for each job ``(subject, prior, round)`` (one Dask task of
    :class:`~myocal.runtime.cluster.DaskRunner`); an unexpected error fails only its subject."""
    progress.configure(quiet=True)  # a Dask worker's terminal, if it has one, is not the user's
    records = []
    for job in jobs:
        try:
            records.append(fit_subject(tmpl, *job))
        except Exception as exc:  # a bug or broken data in one subject must not take the others with it
            records.append(failed_job(job, exc))
    return records


def fit_subject(tmpl: Template, subject: Subject, prior: dict | None, round_: int) -> dict:
    """Fit one subject under the population ``prior`` (None: without it, the independent fit); its record
    (JSON-able; a fit that raised or gave non-finite numbers is ``failed`` with the reason)."""
    # a worker process with several threads shares its templates and their Ipopt solvers (whose
    # statistics are per solver): one fit at a time
    with _LOCK:
        return _finite(_fit_subject(tmpl, subject, prior, round_))


def _fit_subject(tmpl: Template, subject: Subject, prior: dict | None, round_: int) -> dict:
    start = time.perf_counter()
    record = {"subject": subject.id, "round": round_, "prior_key": prior_key(prior) if prior else None,
              "prior": prior}
    try:
        ident = Identification(tmpl.spec, tmpl.leg, [subject], personal_free(tmpl, subject.id, prior))
        asm = compiled_from_template(ident, _TEMPLATES)
        result = solve(ident, verbose=False, workers=1, noise_variance=tmpl.noise_variance)
        starts = 1
        if not result.success:
            # from the population centre Ipopt can stall (infeasible steps, the iteration limit) where a
            # nearby start converges: seeded starts around it (by the subject's id: reproducible anywhere),
            # the lowest converged cost kept
            rng = np.random.default_rng(int(hashlib.sha256(subject.id.encode()).hexdigest()[:12], 16))
            n = asm.n_free
            for _ in range(EXTRA_STARTS):
                z = np.clip(asm.x0[:n] * np.exp(EXTRA_START_SPREAD * rng.standard_normal(n)), asm.lbx[:n],
                            asm.ubx[:n])
                x0 = equilibrium_start(ident, asm, z, projected=True)
                if x0 is None:
                    continue
                starts += 1
                other = solve(ident, COLD_START, verbose=False, workers=1, noise_variance=tmpl.noise_variance,
                              x0=x0)
                if other.success and (not result.success or other.cost < result.cost):
                    result = other
        record["starts"] = starts
    except (ConvergenceError, InputError, RuntimeError, ValueError, np.linalg.LinAlgError) as exc:
        return {**record, "status": "failed", "reason": f"{type(exc).__name__}: {exc}",
                "wall_time_s": time.perf_counter() - start}
    if not (math.isfinite(result.cost) and all(math.isfinite(e.value) for e in result.estimates)):
        return {**record, "status": "failed", "reason": f"non-finite result ({result.status})",
                "wall_time_s": time.perf_counter() - start}
    personal = {parameter_key(f) for f in tmpl.personal}
    parameters = {}
    for e in result.estimates:
        f = e.parameter
        interval = e.interval()
        if f.prior_log and e.standard_error is not None and e.value > 0:
            # the posterior is Gaussian in ln(value): its interval is symmetric there
            half = Z95 * e.standard_error / e.value
            interval = {"ci95_lower": e.value * math.exp(-half), "ci95_upper": e.value * math.exp(half),
                        "ci_method": "wald_log", "open_at": None}
        parameters[parameter_label(f)] = {
            "name": f.name, "muscle": f.muscle, "value": e.value, "standard_error": e.standard_error,
            "at_bound": e.at_bound, "reason": e.reason,
            "sharing": "personal" if parameter_key(f) in personal else "per_subject", **interval}
    laplace = posterior(result, prior) if prior is not None else None
    rms = {}
    for task in ALL_TASKS:
        if task in subject.data.task_set:
            rms[task.value] = result.rms_Nm(0, task)
    info = result.information
    s2 = tmpl.noise_variance if tmpl.noise_variance is not None else 1.0
    chi2 = info.chi2 / (s2 * len(subject.data)) if info is not None else None
    return {**record, "status": "converged" if result.success else "not_converged",
            "chi2_per_point": chi2,
            "reason": None if result.success else result.status, "ipopt_status": result.status,
            "iterations": result.iterations, "cost": result.cost, "wall_time_s": time.perf_counter() - start,
            "parameters": parameters, "posterior": laplace, "rms_Nm": rms,
            "identifiable_from_data_alone": bool(info.identifiable) if info is not None else None,
            "not_identifiable_alone": [d["combination"] for d in (info.directions if info else [])
                                       if not d["identifiable"]]}


# ---------------------------------------------------------------------------------------------
# distribution


class _Progress:
    """Subjects done / failed / running with an ETA (tqdm on a terminal; one line per round otherwise)."""

    def __init__(self, total: int, label: str, running: int, quiet: bool):
        self.total, self.label, self.running, self.quiet = total, label, running, quiet
        self.done = self.failed = 0
        self.start = time.perf_counter()
        self.bar = None
        if total and not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=label, unit="subject", leave=True, dynamic_ncols=True)

    def update(self, record: dict) -> None:
        self.done += 1
        self.failed += record["status"] != "converged"
        if self.bar is not None:
            left = self.total - self.done
            self.bar.set_postfix_str(f"failed {self.failed}, running {min(left, self.running)}")
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if not self.quiet and self.total:
            print(f"{self.label}: {self.done} subjects fitted ({self.failed} not converged or failed) in "
                  f"{time.perf_counter() - self.start:.1f} s", flush=True)


# ---------------------------------------------------------------------------------------------
# the whole run


@dataclass
class CohortResult:
    folder: Path
    state: dict
    records: list  #: the last round's subject records, in subject order
    population: dict  #: population.json's content
    inputs: list = field(default_factory=list)  #: the problem (and leg) file and the subject folders
    template: object = None  #: the personal identification's parts (:class:`Template`)
    subjects: list = field(default_factory=list)  #: the cohort's subjects, in id order


def _subject_file(folder: Path, sid: str) -> Path:
    return folder / "subjects" / f"{sid}.json"


def _read_record(folder: Path, sid: str) -> dict | None:
    """A subject's record, or None where it is absent or damaged (it is then fitted again)."""
    try:
        doc = json.loads(_subject_file(folder, sid).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("subject") == sid else None


STATE_FORMAT = 1  #: the layout of state.json; another one is not resumed
#: a subject whose squared errors average more than this many noise variances misfits (named in the report)
MISFIT_CHI2 = 4.0


def _read_state(path: Path) -> dict:
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(path, f"unreadable ({type(exc).__name__}: {exc}); run without --resume to start over") \
            from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT or \
            not isinstance(state.get("rounds"), list) or not isinstance(state.get("subjects"), dict):
        raise InputError(path, "not the state of a cohort run of this myocal version; run without --resume to "
                               "start over")
    return state


def _is_record(path: Path) -> bool:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return path.name.startswith(".")  # a temporary file cut short by a kill
    return isinstance(doc, dict) and doc.get("subject") == path.stem


def _clear(out: Path) -> None:
    """Remove an earlier run's results (only myocal's own: subject records, the run's files)."""
    for name in (STATE_FILE, "cohort.csv", "population.json", "report.md", "report.html", "population.png"):
        (out / name).unlink(missing_ok=True)
    if (out / "subjects").is_dir():
        for f in (out / "subjects").glob("*.json"):
            if _is_record(f):
                f.unlink()


def run_cohort(spec: ProblemSpec, subject_paths, out: Path, workers: int | None = None,
               scheduler: str | None = None, resume: bool = False, quiet: bool = False,
               verbose: bool = False) -> CohortResult:
    """Population stage and personal rounds in ``out`` (see the module docstring): the run's own files
    there, ``state.json`` and ``subjects/<id>.json`` (what ``--resume`` continues from); the result files,
    ``population.json`` and ``cohort.csv``, are written from the returned result by
    :func:`myocal.reports.cohort.write_report` (an earlier run's are removed when this one starts over).

    Every input is checked, and a scheduler connected, before anything in ``out`` changes; an earlier
    run's results there are replaced only once the population stage has succeeded."""
    check_cohort_problem(spec)
    paths = subject_paths or spec.subject_folders
    if not paths:
        raise InputError(spec.path, "no subjects: give [subjects] folders or --subjects")
    # in id order: the seeded population sample and the result do not depend on how they were listed
    subjects = sorted(load_subjects(paths), key=lambda s: s.id)
    if len(subjects) < 2:
        raise InputError(spec.path, f"a cohort needs at least 2 subjects, found {len(subjects)}")
    chosen = population_subjects(spec, subjects)
    data_warnings = [w for s in subjects for w in s.warnings]
    for w in data_warnings:  # as `fit` does, before the long work (also with --quiet)
        print(f"myocal: warning: {w['file']}: {w['message']}", file=sys.stderr, flush=True)
    out = Path(out)
    leg_file = [Path(spec.parameter_set)] if Path(spec.parameter_set).is_file() else []
    identity = {"format": STATE_FORMAT, "problem": str(spec.path),
                "problem_sha256": file_digest([spec.path, *leg_file]),
                "subjects": {s.id: subject_digest(s) for s in subjects}}
    state = None
    if resume and (out / STATE_FILE).is_file():
        state = _read_state(out / STATE_FILE)
        if state.get("problem_sha256") != identity["problem_sha256"]:
            raise InputError(out / STATE_FILE, "--resume: the problem file (or its leg file) differs from the run "
                                               "on record; run without --resume to start over")
        before, now = state["subjects"], identity["subjects"]
        changed = sorted(i for i in set(before) | set(now) if before.get(i) != now.get(i))
        if changed:
            raise InputError(out / STATE_FILE, f"--resume: subjects {', '.join(changed[:5])}"
                                               f"{' ...' if len(changed) > 5 else ''} are new, gone or have other "
                                               "data files than in the run on record; run without --resume")
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    runner = DaskRunner(workers, scheduler) if scheduler is not None else None  # a bad address fails first
    try:
        if state is None or "population_stage" not in state:
            say(f"population stage: {spec.name} on {len(chosen)} subjects")
            stage = run_population_stage(spec, subjects, workers, verbose)
            _clear(out)
            state = {**identity, "population_stage": stage, "rounds": []}
            open_growing_folder(out, COHORT_KIND)
            atomic_write_json(out / STATE_FILE, state)
            say(f"population stage: {stage['status']}, {stage['iterations']} iterations, "
                f"{stage['wall_time_s']:.1f} s")
        else:
            say(f"resuming: population stage and {len(state['rounds'])} finished rounds on record")
        open_growing_folder(out / "subjects", "cohort-subjects")
        tmpl = template(spec, state["population_stage"], subjects)
        settings = spec.cohort
        rounds = state["rounds"]
        prior = rounds[-1]["next_prior"] if rounds else initial_prior(tmpl, settings.initial_spread)
        finished = bool(rounds) and (rounds[-1]["settled"] or rounds[-1]["round"] >= settings.rounds)

        def fit_round(r: int, prior: dict) -> list:
            """Every subject's record of round ``r`` under ``prior``: those on record kept, the others fitted."""
            nonlocal runner
            key = prior_key(prior)
            records, jobs = {}, []
            for s in subjects:
                old = _read_record(out, s.id)
                # kept: fitted in this round, under this prior, on these data; a failure (a worker that died,
                # say) is tried again
                if old is not None and old.get("round") == r and old.get("prior_key") == key and \
                        old.get("data_sha256") == identity["subjects"][s.id] and old.get("status") != "failed":
                    records[s.id] = old
                else:
                    jobs.append((s, prior, r))
            progress = _Progress(len(jobs), f"round {r}", runner.n_workers if runner else (workers or 1), quiet)
            if jobs:
                runner = runner or DaskRunner(workers, scheduler)
                progress.running = runner.n_workers

                def arrived(record):
                    record["data_sha256"] = identity["subjects"][record["subject"]]
                    atomic_write_json(_subject_file(out, record["subject"]), record)
                    records[record["subject"]] = record
                    progress.update(record)

                runner.map(fit_subjects, tmpl, jobs, arrived, failed_job)
            progress.close()
            return [records[s.id] for s in subjects]

        # a resumed run damps its next step as the uninterrupted one would: from the last change on record
        previous_change = rounds[-1]["change_in_sd"] if rounds else None
        while not finished:
            r = len(rounds)
            ordered = fit_round(r, prior)
            new, estimate = update_prior(prior, ordered)
            change = prior_change(prior, new, estimate)
            settled = change < settings.tolerance
            # no contraction (the prior swinging between two states): take half the step from here
            damped = not settled and previous_change is not None and change > 0.8 * previous_change
            if damped:
                new = {label: {**n, "mean": 0.5 * (n["mean"] + prior[label]["mean"]),
                               "sd": 0.5 * (n["sd"] + prior[label]["sd"])} for label, n in new.items()}
            rounds.append({"round": r, "prior": prior, "estimate": estimate, "change_in_sd": change,
                           "settled": settled, "damped": damped, "next_prior": new,
                           "failed": [x["subject"] for x in ordered if x["status"] != "converged"]})
            state["rounds"] = rounds
            atomic_write_json(out / STATE_FILE, state)
            say(f"round {r}: population moved {change:.3g} SD" + (" (settled)" if settled else
                                                                   " (next step halved)" if damped else ""))
            finished = settled or r >= settings.rounds
            previous_change, prior = change, new
        # the last round's records, refitted under its prior where one is missing or damaged
        ordered = fit_round(rounds[-1]["round"], rounds[-1]["prior"])
    finally:
        if runner is not None:
            runner.close()
    population = population_summary(spec, state, tmpl)
    population["subjects"]["misfit"] = [{"subject": r["subject"], "chi2_per_point": r["chi2_per_point"]}
                                        for r in ordered if (r.get("chi2_per_point") or 0) > MISFIT_CHI2]
    misfit = [{"code": "subject_misfit", "file": str(next(s.path for s in subjects if s.id == m["subject"])),
               "subject": m["subject"], "message": f"subject {m['subject']} misfits the population model: its squared "
               f"errors average {m['chi2_per_point']:.3g} noise variances per point (more than {MISFIT_CHI2:g}); "
               "its data may be in another sign or unit, or the model misses something in it"}
              for m in population["subjects"]["misfit"]]
    # a calibration that extrapolates (as its prior), the subjects' data, and the subjects that misfit
    population["warnings"] = list(tmpl.leg.warnings) + data_warnings + misfit
    return CohortResult(out, state, ordered, population, [spec.path, *leg_file, *[s.path for s in subjects]],
                        tmpl, subjects)


__all__ = ["run_cohort", "CohortResult", "fit_subject", "template", "update_prior", "initial_prior",
           "population_spec", "population_subjects"]

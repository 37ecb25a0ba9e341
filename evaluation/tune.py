"""`hil tune`: optimise a strategy's controller parameters against the paper's indices and the passing speed.

Search space. Parameter names, bounds and types come from the parameter store (`controller_svc.params.store`),
so every candidate is a value the store accepts. Per strategy a default subset (`DEFAULT_PARAMS`): the MPC's
Table 4 weights Q = diag(q_β, q_ω) and R; Dyn's Table 4 SMC gains c, d, ε, λ; Proposed's SMC gains plus its
coordination thresholds (the feedforward switching boundary ω_r_tran, eqs. (21)–(22), and the tyre
linear-zone threshold that decides the coordination weights). `--param NAME` chooses others. Each parameter is
searched within the store's range intersected with [default / span, default · span] (span 10: one decade each
side of Table 4), on a log scale when that box is positive (weights and gains act multiplicatively), linearly
otherwise; candidates are rounded to 4 significant digits (ints to whole numbers). A candidate the store refuses
as a whole (a cross-field rule, e.g. λ·T_s < 1) scores `INVALID_OBJECTIVE` without a run.

Objective (`Objective`, minimised). Over the objective's cases (manoeuvre, speed, μ) and seeds:

    J = mean over cases c and the five Table 5 indices i of ln(mean_seeds J_i(c) / J_i,ref(c))
        + w_fail · (share of the runs at the cases' speeds that fail)
        − w_speed · mean over cases of (v_pass(c) − v_c) / Δv_c

J_i,ref is the default (Table 4) parameters' value, which is always trial 0, so the default scores
w_fail·(its failures) − w_speed·(its speed gain); a log ratio weighs a halving of any index alike and keeps one
exploding index (a spin) from swamping the others, which the failure term then punishes. v_pass(c) is the
passing speed on a ladder v_c, v_c + Δv, …, v_c + K·Δv (the rule of `evaluation.stats` on pass rates: the top of
the band of speeds with pass rate ≥ 0.5 starting at v_c; v_c − Δv when v_c itself fails); ladder runs stop at
the first cone strike or spin and a ladder stops climbing at its first failing speed.
`QUICK` (HDLC 90 km/h μ 0.85 and LDLC 50 km/h μ 0.35, one seed, two ladder steps) fits a 40-trial budget in
≈ 10 min on two loaded cores; `FULL` adds the slalom, three seeds and four steps.

Optimisers: nevergrad (`METHODS`): PSO as in the paper's [38], CMA-ES and differential evolution. Why nevergrad:
maintained, PSO and CMA/DE/… behind one API, ask/tell so a whole generation is evaluated as one `Batch` on our
executors (local pool or Dask) and cache, and the optimiser is plain pickle-able state, so a study resumes.

Study folder (`--out`): `study.json` (settings), `state.pkl` (optimiser + trial log, rewritten atomically after
every generation; `--resume` continues from it, so an interrupted study loses at most the generation in
flight and never evaluates a trial twice), `trials.jsonl` (one line per trial), and at the end
`best_params.json` (the store's file format: `hil controller run --params-file`, the calibration plane's load),
`best_params.dcm` (ASAM DCM 2.0, as `hil dcm` writes), `convergence.png`, `summary.json`, `README.md`.
The best set is also re-run on held-out seeds (1000 + …) beside the default, so an improvement that is only
one noise realisation's luck shows as such.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from controller_svc.params.store import ParameterStore, overrides_from_file, write_text_atomic
from controller_svc.xcp.core.dcm import DcmValue, dcm_text
from evaluation.figures import pyplot
from evaluation.metrics import INDEX_NAMES
from evaluation.runner import RunConfig
from evaluation.stats import passes, seeds_from

TUNABLE_STRATEGIES = ("mpc", "dyn", "proposed")
SMC_GAINS = ("smc.c_yaw_rate_weight_s_per_deg", "smc.d_sideslip_weight_per_rad", "smc.reaching_gain_lambda_1ps",
             "smc.switching_gain_epsilon_1ps")
DEFAULT_PARAMS = {
    "mpc": ("mpc.q_sideslip", "mpc.q_yaw_rate", "mpc.r_yaw_moment_per_knm2"),
    "dyn": SMC_GAINS,
    "proposed": (*SMC_GAINS, "feedforward.yaw_rate_transition_radps", "tyre.linear_zone_threshold"),
}
METHODS = ("pso", "cma", "de")
INVALID_OBJECTIVE = 100.0
INDEX_FLOOR = 1e-2          # added to both sides of every index ratio (an index of 0 stays finite)
STUDY_FORMAT = "hil4ws-tune-study"
VALIDATION_SEED_OFFSET = 1000


# ----------------------------------------------------------------------------------------------- objective
@dataclass(frozen=True, kw_only=True)
class ObjectiveCase:
    manoeuvre: str
    speed_kmh: float
    mu: float
    step_kmh: float

    @property
    def label(self) -> str:
        return f"{self.manoeuvre} {self.speed_kmh:g} km/h μ {self.mu:g}"


@dataclass(frozen=True, kw_only=True)
class Objective:
    name: str
    cases: tuple[ObjectiveCase, ...]
    seeds: tuple[int, ...] = (0,)
    ladder: int = 2
    fail_weight: float = 1.0
    speed_weight: float = 0.25
    grip: str = "physical"   # the plant's grip calibration (RunConfig.grip); a study saved before it had physical

    def with_seeds(self, seeds: Sequence[int]) -> Objective:
        return replace(self, seeds=tuple(seeds))

    def describe(self) -> str:
        return (f"{self.name}: {', '.join(c.label for c in self.cases)}; seeds {list(self.seeds)}; ladder "
                f"{self.ladder} step(s) of {', '.join(f'{c.step_kmh:g}' for c in self.cases)} km/h; "
                f"w_fail {self.fail_weight:g}, w_speed {self.speed_weight:g} per step"
                + ("" if self.grip == "physical" else f"; grip {self.grip}"))

    @classmethod
    def from_dict(cls, d: dict) -> Objective:
        return cls(**{**d, "cases": tuple(ObjectiveCase(**c) for c in d["cases"]), "seeds": tuple(d["seeds"])})


QUICK = Objective(name="quick", cases=(ObjectiveCase(manoeuvre="hdlc", speed_kmh=90.0, mu=0.85, step_kmh=10.0),
                                       ObjectiveCase(manoeuvre="ldlc", speed_kmh=50.0, mu=0.35, step_kmh=5.0)),
                  seeds=(0,), ladder=2)
FULL = Objective(name="full", cases=(ObjectiveCase(manoeuvre="slalom", speed_kmh=75.0, mu=0.85, step_kmh=5.0),
                                     ObjectiveCase(manoeuvre="hdlc", speed_kmh=90.0, mu=0.85, step_kmh=5.0),
                                     ObjectiveCase(manoeuvre="ldlc", speed_kmh=50.0, mu=0.35, step_kmh=5.0)),
                 seeds=(0, 1, 2), ladder=4)


@dataclass
class TrialStats:
    """What a candidate's runs measured (before the reference turns it into an objective)."""

    indices: dict[str, dict[str, float]]    # case label -> index -> mean over seeds
    fail_rate: float                        # of the runs at the cases' own speeds
    passing_kmh: dict[str, float]           # case label -> ladder passing speed
    runs: int


def _round_sig(v: float, sig: int = 4) -> float:
    return 0.0 if v == 0 else float(f"{v:.{sig - 1}e}")


def _config(strategy: str, case: ObjectiveCase, params: dict[str, float], seed: int, speed: float,
            grip: str = "physical") -> RunConfig:
    return RunConfig(manoeuvre=case.manoeuvre, speed_kmh=speed, mu=case.mu, strategy=strategy, seed=seed,
                     controller_params=tuple(sorted(params.items())), grip=grip)


def valid(params: dict[str, float]) -> str | None:
    """None when the store accepts the set, else its reason."""
    try:
        RunConfig(controller_params=tuple(sorted(params.items())))
    except ValueError as exc:
        return str(exc)
    return None


def measure(batch, objective: Objective, strategy: str, candidates: Sequence[dict[str, float]], *,
            on_round: Callable[[str], None] | None = None) -> list[TrialStats | None]:
    """Run every valid candidate's cases (one `Batch.run` per round: the cases' speeds, then each ladder step
    for the (candidate, case) pairs still passing). None for a candidate the store refuses."""
    ok = [i for i, c in enumerate(candidates) if valid(c) is None]
    seeds = objective.seeds
    n_s = len(seeds)
    jobs = [(i, c) for i in ok for c in objective.cases]
    if on_round:
        on_round(f"{len(jobs) * n_s} runs at the cases' speeds")
    cfgs = [_config(strategy, case, candidates[i], s, case.speed_kmh, objective.grip) for i, case in jobs
            for s in seeds]
    out = batch.run(cfgs, label="tune") if cfgs else []
    runs = {i: len(objective.cases) * n_s for i in ok}
    indices: dict[int, dict[str, dict[str, float]]] = {i: {} for i in ok}
    fails: dict[int, int] = dict.fromkeys(ok, 0)
    steps: dict[tuple[int, ObjectiveCase], int] = {}
    for j, (i, case) in enumerate(jobs):
        group = out[j * n_s:(j + 1) * n_s]
        indices[i][case.label] = {n: sum(getattr(r.metrics, n) for r in group) / n_s for n in INDEX_NAMES}
        fails[i] += sum(not r.passed for r in group)
        steps[(i, case)] = 0 if passes(sum(r.passed for r in group) / n_s) else -1
    for k in range(1, objective.ladder + 1):
        climbing = [(i, case) for (i, case), st in steps.items() if st == k - 1]
        if not climbing:
            break
        if on_round:
            on_round(f"ladder step {k}: {len(climbing) * n_s} runs")
        cfgs = [_config(strategy, case, candidates[i], s, case.speed_kmh + k * case.step_kmh, objective.grip)
                for i, case in climbing for s in seeds]
        out = batch.run(cfgs, stop_on_failure=True, label="tune ladder")
        for j, (i, case) in enumerate(climbing):
            runs[i] += n_s
            if passes(sum(r.passed for r in out[j * n_s:(j + 1) * n_s]) / n_s):
                steps[(i, case)] = k
    stats: list[TrialStats | None] = [None] * len(candidates)
    for i in ok:
        stats[i] = TrialStats(indices=indices[i], fail_rate=fails[i] / (len(objective.cases) * n_s),
                              passing_kmh={c.label: c.speed_kmh + steps[(i, c)] * c.step_kmh for c in objective.cases},
                              runs=runs[i])
    return stats


def score(objective: Objective, stats: TrialStats | None, reference: TrialStats) -> dict:
    """The objective and its parts for one candidate against the reference (the default parameters)."""
    if stats is None:
        return {"objective": INVALID_OBJECTIVE, "perf": None, "fail_rate": None, "speed_steps": None}
    logs = []
    for c in objective.cases:
        for n in INDEX_NAMES:
            v, ref = stats.indices[c.label][n], reference.indices[c.label][n]
            logs.append(math.log((v + INDEX_FLOOR) / (ref + INDEX_FLOOR)) if math.isfinite(v) else math.inf)
    perf = sum(logs) / len(logs)
    speed = sum((stats.passing_kmh[c.label] - c.speed_kmh) / c.step_kmh for c in objective.cases) / len(objective.cases)
    value = perf + objective.fail_weight * stats.fail_rate - objective.speed_weight * speed
    if not math.isfinite(value):
        value = INVALID_OBJECTIVE
    return {"objective": value, "perf": perf if math.isfinite(perf) else None, "fail_rate": stats.fail_rate,
            "speed_steps": speed}


# ----------------------------------------------------------------------------------------------- search space
@dataclass(frozen=True)
class Dimension:
    name: str
    lo: float
    hi: float
    log: bool
    default: float
    integer: bool

    def clip(self, v: float) -> float | int:
        v = min(max(v, self.lo), self.hi)
        return round(v) if self.integer else min(max(_round_sig(v), self.lo), self.hi)


def search_space(names: Sequence[str], span: float = 10.0) -> list[Dimension]:
    """Store range ∩ [default / span, default · span] per parameter (log scale when positive)."""
    if span < 1.0:
        raise ValueError("span must be ≥ 1")
    if len(set(names)) != len(names):
        raise ValueError("a parameter is named twice")
    dims = []
    for name in names:
        spec = ParameterStore.spec(name)  # ParameterError (a ValueError) for an unknown name
        d = float(spec.default)
        if d > 0:
            lo, hi = max(spec.min, d / span), min(spec.max, d * span)
        else:
            lo, hi = spec.min, spec.max
        if not lo < hi:
            raise ValueError(f"{name}: nothing to search (range [{spec.min}, {spec.max}], default {spec.default})")
        dims.append(Dimension(name=name, lo=float(lo), hi=float(hi), log=lo > 0, default=d,
                              integer=spec.type == "int"))
    return dims


def parametrization(dims: Sequence[Dimension], seed: int):
    import nevergrad as ng  # why: ~1.3 s; only a tuning study needs it, not `hil tune --help` or the report

    params = {}
    for d in dims:
        p = (ng.p.Log(lower=d.lo, upper=d.hi, init=d.default) if d.log
             else ng.p.Scalar(lower=d.lo, upper=d.hi, init=d.default))
        params[d.name] = p.set_integer_casting() if d.integer else p
    space = ng.p.Dict(**params)
    space.random_state = np.random.RandomState(seed)
    return space


def make_optimizer(method: str, dims: Sequence[Dimension], popsize: int, seed: int):
    import nevergrad as ng  # why: as in parametrization

    factories = {"pso": lambda: ng.optimizers.ConfPSO(popsize=popsize),
                 "cma": lambda: ng.optimizers.ParametrizedCMA(popsize=popsize),
                 "de": lambda: ng.optimizers.DifferentialEvolution(popsize=popsize)}
    if method not in factories:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    opt = factories[method]()(parametrization=parametrization(dims, seed), budget=None, num_workers=popsize)
    opt.suggest({d.name: d.default for d in dims})  # trial 0 is Table 4: the reference, and never lost
    return opt


# ----------------------------------------------------------------------------------------------- study
@dataclass
class Study:
    strategy: str
    method: str
    dims: list[Dimension]
    objective: Objective
    budget: int
    popsize: int
    seed: int = 0
    span: float = 10.0
    trials: list[dict] = field(default_factory=list)
    reference: TrialStats | None = None
    optimizer: object = None
    wall_s: float = 0.0      # evaluation time so far, over all sessions

    def settings(self) -> dict:
        return {"format": STUDY_FORMAT, "strategy": self.strategy, "method": self.method,
                "params": [d.name for d in self.dims], "space": [asdict(d) for d in self.dims],
                "objective": asdict(self.objective), "popsize": self.popsize, "seed": self.seed, "span": self.span,
                "budget": self.budget}

    @property
    def default_trial(self) -> dict | None:
        return next((t for t in self.trials if t.get("default")), None)

    @property
    def best_trial(self) -> dict | None:
        return min(self.trials, key=lambda t: (t["objective"], t["trial"]), default=None)

    @property
    def generations(self) -> int:
        return 1 + max((t["generation"] for t in self.trials), default=-1)


def _dump_atomic(path: Path, obj) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            pickle.dump(obj, fh)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_state(study: Study, out: Path) -> None:
    """Optimiser and trial log in one atomic pickle (always consistent), plus readable copies."""
    _dump_atomic(out / "state.pkl", {"optimizer": study.optimizer, "trials": study.trials,
                                     "reference": study.reference, "wall_s": study.wall_s,
                                     "settings": study.settings()})
    write_text_atomic(out / "trials.jsonl", "".join(json.dumps(t) + "\n" for t in study.trials))
    write_text_atomic(out / "study.json", json.dumps(study.settings(), indent=2) + "\n")


def new_study(out: Path, *, strategy: str, method: str, params: Sequence[str], objective: Objective, budget: int,
              popsize: int, seed: int = 0, span: float = 10.0) -> Study:
    if strategy not in TUNABLE_STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r}; choose from {', '.join(TUNABLE_STRATEGIES)}")
    if (out / "state.pkl").exists():
        raise ValueError(f"{out} already holds a study; continue it with --resume or choose another --out")
    if budget < 1 or popsize < 1:
        raise ValueError("budget and popsize must be ≥ 1")
    dims = search_space(params, span)
    default = {d.name: d.default for d in dims}
    reason = valid(default)
    if reason:
        raise ValueError(f"the default parameters are refused: {reason}")
    study = Study(strategy=strategy, method=method, dims=dims, objective=objective, budget=budget, popsize=popsize,
                  seed=seed, span=span, optimizer=make_optimizer(method, dims, popsize, seed))
    out.mkdir(parents=True, exist_ok=True)
    save_state(study, out)
    return study


def load_study(out: Path, *, budget: int | None = None, expect: dict | None = None) -> Study:
    """The study saved in `out`; `budget` raises (or keeps) its trial budget; `expect` (settings such as
    strategy, method, params) must match what was saved."""
    path = out / "state.pkl"
    if not path.exists():
        raise ValueError(f"{out} holds no study to resume (no state.pkl)")
    with open(path, "rb") as fh:   # our own file, written by save_state
        state = pickle.load(fh)
    s = state["settings"]
    if s.get("format") != STUDY_FORMAT:
        raise ValueError(f"{path}: not a {STUDY_FORMAT} state")
    for key, want in (expect or {}).items():
        have = s["objective"].get("grip", "physical") if key == "grip" else s.get(key)
        if want is not None and have != want:
            raise ValueError(f"--resume: the study in {out} has {key} = {have!r}, not {want!r}")
    study = Study(strategy=s["strategy"], method=s["method"], dims=[Dimension(**d) for d in s["space"]],
                  objective=Objective.from_dict(s["objective"]), budget=s["budget"] if budget is None else budget,
                  popsize=s["popsize"], seed=s["seed"], span=s["span"], trials=list(state["trials"]),
                  reference=state["reference"], optimizer=state["optimizer"], wall_s=state.get("wall_s", 0.0))
    if study.optimizer.num_tell != len(study.trials):
        raise ValueError(f"{path}: optimiser state ({study.optimizer.num_tell} told) and trial log "
                         f"({len(study.trials)}) disagree")
    return study


def run_study(study: Study, batch, out: Path, *, progress: bool = True,
              measure_fn: Callable = measure, stop_after_generations: int | None = None) -> Study:
    """Generations of ask → one Batch → tell until the budget is spent; state saved after each generation.

    `measure_fn(batch, objective, strategy, candidates, on_round=...)` is `measure` (tests may count calls);
    `stop_after_generations` stops early (as an interruption would) after that many generations this session."""
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    done_here = 0
    with Progress(*columns, disable=not progress, transient=True) as bar:
        task = bar.add_task(f"tune {study.strategy} ({study.method})", total=study.budget,
                            completed=len(study.trials))
        while len(study.trials) < study.budget:
            if stop_after_generations is not None and done_here >= stop_after_generations:
                break
            gen = study.generations
            n = min(study.popsize, study.budget - len(study.trials))
            asked = [study.optimizer.ask() for _ in range(n)]
            dims = {d.name: d for d in study.dims}
            cands = [{k: dims[k].clip(float(v)) for k, v in c.value.items()} for c in asked]
            t0 = time.perf_counter()

            def on_round(text, gen=gen):
                bar.update(task, description=f"tune {study.strategy} ({study.method}) gen {gen}: {text}")

            stats = measure_fn(batch, study.objective, study.strategy, cands, on_round=on_round)
            if study.reference is None:
                default = {d.name: d.clip(d.default) for d in study.dims}
                i0 = next((i for i, c in enumerate(cands) if c == default), None)
                if i0 is None or stats[i0] is None:
                    raise RuntimeError("the default parameters were not evaluated first")
                study.reference = stats[i0]
            wall = time.perf_counter() - t0
            study.wall_s += wall
            for i, (c, cand, st) in enumerate(zip(asked, cands, stats, strict=True)):
                sc = score(study.objective, st, study.reference)
                study.optimizer.tell(c, sc["objective"])
                study.trials.append({
                    "trial": len(study.trials), "generation": gen, "params": cand, **sc,
                    "default": len(study.trials) == 0, "error": valid(cand),
                    "passing_kmh": None if st is None else st.passing_kmh,
                    "indices": None if st is None else st.indices, "runs": 0 if st is None else st.runs,
                    "generation_wall_s": round(wall, 2), "index_in_generation": i})
            save_state(study, out)
            done_here += 1
            bar.update(task, completed=len(study.trials))
    return study


# ----------------------------------------------------------------------------------------------- outputs
def write_params(values: dict[str, float], out: Path, stem: str = "best_params") -> tuple[Path, Path]:
    """The full working page with `values` applied, as the store's JSON and as ASAM DCM 2.0."""
    store = ParameterStore()
    for name, v in values.items():
        store.stage(name, v, source="tune")
    result = store.commit()
    if result.error:
        raise ValueError(f"the tuned set is refused by the store: {result.error}")
    js, dcm = out / f"{stem}.json", out / f"{stem}.dcm"
    store.save_json(js)
    page = store.values()
    write_text_atomic(dcm, dcm_text((DcmValue(name=s.name, value=page[s.name], unit=s.unit, description=s.description)
                                     for s in store.specs()), header="hil4ws controller parameters, tuned by hil tune"))
    return js, dcm


def plot_convergence(study: Study, path: Path) -> None:
    plt = pyplot()

    xs = [t["trial"] for t in study.trials]
    ys = [t["objective"] for t in study.trials]
    best, run = [], math.inf
    for y in ys:
        run = min(run, y)
        best.append(run)
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    shown = [y if y < INVALID_OBJECTIVE else math.nan for y in ys]
    ax.plot(xs, shown, "o", ms=3.5, alpha=0.6, label="trial")
    ax.step(xs, best, where="post", color="tab:green", lw=1.8, label="best so far")
    d = study.default_trial
    if d is not None:
        ax.axhline(d["objective"], color="tab:red", ls="--", lw=1.0, label="Table 4 default")
    for g in range(1, study.generations):
        first = next(t["trial"] for t in study.trials if t["generation"] == g)
        ax.axvline(first - 0.5, color="grey", lw=0.4, alpha=0.5)
    ax.set_xlabel("trial (grey lines: generations)")
    ax.set_ylabel("objective (smaller is better)")
    ax.set_title(f"hil tune {study.strategy} --method {study.method}: {study.objective.name} objective, "
                 f"{len(study.trials)} trials", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def validate(batch, study: Study, n_seeds: int) -> dict:
    """Default and best re-measured on held-out seeds (1000 + …), scored against the default there."""
    best, default = study.best_trial, study.default_trial
    seeds = seeds_from(VALIDATION_SEED_OFFSET + study.objective.seeds[0], n_seeds)
    obj = study.objective.with_seeds(seeds)
    stats = measure(batch, obj, study.strategy, [default["params"], best["params"]])
    ref = stats[0]
    return {"seeds": list(seeds), "default": score(obj, ref, ref), "best": score(obj, stats[1], ref),
            "best_passing_kmh": stats[1].passing_kmh if stats[1] else None, "default_passing_kmh": ref.passing_kmh}


IMPROVEMENT_TOL = 1e-6


def ladder_text(objective: Objective, passing: dict[str, float] | None) -> str:
    """Ladder passing speeds in words: "fails at 90" (below the ladder), "≥ 110" (its top passed), "100"."""
    if not passing:
        return "—"
    out = []
    for c in objective.cases:
        v = passing[c.label]
        top = c.speed_kmh + objective.ladder * c.step_kmh
        word = (f"fails at {c.speed_kmh:g}" if v < c.speed_kmh else f"≥ {v:g}" if v >= top else f"{v:g}")
        out.append(f"{c.manoeuvre.upper()} {word} km/h")
    return ", ".join(out)


def finish(study: Study, out: Path, validation: dict | None = None) -> dict:
    """best_params.json/.dcm, convergence.png, summary.json and README.md from the study so far."""
    best, default = study.best_trial, study.default_trial
    improved = best["objective"] < default["objective"] - IMPROVEMENT_TOL
    js, dcm = write_params(best["params"], out)
    plot_convergence(study, out / "convergence.png")
    verdict = (f"improved the objective from {default['objective']:.4f} (Table 4) to {best['objective']:.4f} "
               f"(trial {best['trial']})" if improved else
               f"found nothing better than Table 4 ({default['objective']:.4f}) in {len(study.trials)} trials: the "
               "default is already at the optimum found")
    summary = {
        "strategy": study.strategy, "method": study.method, "objective": study.objective.describe(),
        "objective_name": study.objective.name, "budget": study.budget, "trials": len(study.trials),
        "generations": study.generations, "popsize": study.popsize, "seed": study.seed,
        "params": [d.name for d in study.dims], "default_objective": default["objective"],
        "best_objective": best["objective"], "best_trial": best["trial"], "improved": improved,
        "default_params": default["params"], "best_params": best["params"],
        "default_passing_kmh": default["passing_kmh"], "best_passing_kmh": best["passing_kmh"],
        "evaluation_wall_s": round(study.wall_s, 1), "verdict": verdict,
        "files": {"params_json": js.name, "params_dcm": dcm.name, "convergence": "convergence.png"},
        "validation": validation,
    }
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    rows = "\n".join(f"| `{d.name}` | {default['params'][d.name]:g} | {best['params'][d.name]:g} | "
                     f"[{d.lo:g}, {d.hi:g}]{' log' if d.log else ''} |" for d in study.dims)
    val = ""
    if validation:
        val = (f"\n\nHeld-out seeds {validation['seeds']}: default {validation['default']['objective']:.4f}, best "
               f"{validation['best']['objective']:.4f} (passing speeds: default "
               f"{ladder_text(study.objective, validation['default_passing_kmh'])}; best "
               f"{ladder_text(study.objective, validation['best_passing_kmh'])}).")
    md = (f"# hil tune {study.strategy} --method {study.method}\n\n{verdict}.\n\n"
          f"Objective ({study.objective.describe()}); "
          f"{len(study.trials)} trials in {study.generations} generations of {study.popsize}, "
          f"{study.wall_s:.0f} s of evaluation.\n\n| Parameter | Table 4 | best | searched |\n|---|---|---|---|\n"
          f"{rows}\n\nPassing speeds on the objective's ladder: default "
          f"{ladder_text(study.objective, default['passing_kmh'])}; best "
          f"{ladder_text(study.objective, best['passing_kmh'])}. Objective parts (default → best): index log ratio "
          f"{default['perf']:+.3f} → {best['perf']:+.3f}, failing share {default['fail_rate']:.2f} → "
          f"{best['fail_rate']:.2f}, ladder steps {default['speed_steps']:+.2f} → {best['speed_steps']:+.2f}.{val}"
          f"\n\n![convergence](convergence.png)\n\nFiles: `{js.name}` (load with "
          f"`hil controller run --params-file {js.name}` or the calibration plane), `{dcm.name}` (ASAM DCM 2.0).\n")
    write_text_atomic(out / "README.md", md)
    return summary


@dataclass
class TunedSets:
    """Per strategy, a tuned parameter set read from `hil tune` folders (`<dir>/<strategy>/`)."""

    overrides: dict[str, tuple[tuple[str, float], ...]]
    summaries: dict[str, dict]
    root: Path


def load_tuned(root: str | Path, strategies: Sequence[str] = TUNABLE_STRATEGIES) -> TunedSets:
    """Read `<root>/<strategy>/summary.json` + `best_params.json`; refuse sets tuned on different budgets or
    objectives (the comparison is only fair on equal terms)."""
    root = Path(root)
    overrides, summaries = {}, {}
    for s in strategies:
        d = root / s
        if not (d / "summary.json").exists() or not (d / "best_params.json").exists():
            raise ValueError(f"--tuned {root}: no finished `hil tune {s}` study in {d} (run `hil tune {s} --out {d}`)")
        summaries[s] = json.loads((d / "summary.json").read_text())
        overrides[s] = overrides_from_file(d / "best_params.json")
    terms = {s: (v["trials"], v["objective"]) for s, v in summaries.items()}
    if len(set(terms.values())) > 1:
        raise ValueError("--tuned: the studies differ in budget or objective ("
                         + "; ".join(f"{s}: {t} trials, {o}" for s, (t, o) in terms.items())
                         + "); tune every strategy with the same --budget and objective")
    return TunedSets(overrides=overrides, summaries=summaries, root=root)

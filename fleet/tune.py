"""``fleet tune``: tune the controller's gains and the estimator's parameters in the lab.

The optimiser is CMA-ES (the ``cma`` package, in the ``[fleet]`` extra) over the logarithms of
the chosen parameters (``lead_s`` linearly), each within fixed bounds. A candidate is flown in
``fleet lab`` on ``--seeds`` seeds (the scenario's seed, +1, ...: bearing noise and random
disturbances differ) and scored by a robust objective (lower is better)::

    J = median over seeds of the e_m median  +  w_max · max over seeds of the e_m max
        + w_effort · mean u_rms  +  w_tv · mean total variation

with the minimum separation a hard constraint: a candidate whose agents come closer than the
safety radius (``safety.min_separation_m``) on any seed, or that diverges, scores
``PENALTY + shortfall`` and can never beat a feasible one. Everything is seeded: the same
command gives the same result (``--jobs`` only changes the wall time). The result is a scenario
overlay (``--out``) that ``--conditions`` accepts, with the before/after table in its header.

The pure parts (parameter space, objective, overlay) are separate from the loop so that they
are tested without flying.
"""

from __future__ import annotations

import copy
import math
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from formation.errors import ConfigError
from formation.scenario import Scenario, merge_overlay, parse_scenario

PENALTY = 1.0e3
# parameter bounds: (low, high, scale); "log" parameters are searched as their logarithm
BOUNDS: dict[str, tuple[float, float, str]] = {
    "k0": (0.02, 20.0, "log"),
    "k1": (0.05, 30.0, "log"),
    "k2": (1e-4, 3.0, "log"),
    "q": (1e-8, 10.0, "log"),
    "q_bias": (1e-7, 10.0, "log"),
    "q_jerk": (1e-4, 1000.0, "log"),
    "sigma": (1e-4, 0.05, "log"),
    "lipschitz": (0.01, 100.0, "log"),
    "lead_s": (0.0, 0.6, "lin"),
    "tau_s": (0.0, 1.0, "lin"),
    "leader_weight": (0.2, 10.0, "log"),
}
ESTIMATOR_PARAMS = {
    "fd": (),
    "levant": ("lipschitz",),
    "kalman": ("q",),
    "input_kalman": ("q", "q_bias", "lead_s"),
}


@dataclass(frozen=True)
class Param:
    """One tuned parameter: its dotted path in the scenario and its search scale."""

    path: str
    low: float
    high: float
    scale: str  # "log" | "lin"

    def to_x(self, value: float) -> float:
        v = min(max(value, self.low), self.high)
        if self.scale == "log":
            return math.log(max(v, 1e-300))
        return v

    def from_x(self, x: float) -> float:
        v = math.exp(x) if self.scale == "log" else x
        return float(min(max(v, self.low), self.high))

    @property
    def x_bounds(self) -> tuple[float, float]:
        return self.to_x(self.low), self.to_x(self.high)


def default_params(sc: Scenario, controller: str) -> list[str]:
    """The parameters ``fleet tune`` searches by default: every gain of ``controller`` and the
    estimator's main parameters (``input_kalman``'s ``q_jerk`` where the scenario has it on:
    it is searched on a log scale, which cannot reach 0)."""
    names = ("k0", "k1", "k2") if controller == "sta" else ("k0", "k1")
    out = [f"controller.{controller}.{ax}.{k}" for ax in ("xy", "z") for k in names]
    out += [f"estimator.{p}" for p in ESTIMATOR_PARAMS.get(sc.estimator.kind, ())]
    if float(getattr(sc.estimator, "q_jerk", 0.0)) > 0:  # the jerk state, where it is on
        out.append("estimator.q_jerk")
    return out


def param_space(sc: Scenario, paths: Sequence[str]) -> list[Param]:
    """The search space of ``paths`` (dotted keys of numeric scenario fields)."""
    out = []
    for p in paths:
        leaf = p.rsplit(".", 1)[-1]
        if leaf not in BOUNDS:
            raise ConfigError("--params", f"{p!r}: cannot tune {leaf!r} (tunable: {list(BOUNDS)})")
        if get_value(sc, p) is None:
            raise ConfigError("--params", f"{p!r} is not a numeric field of this scenario")
        lo, hi, scale = BOUNDS[leaf]
        out.append(Param(p, lo, hi, scale))
    return out


def get_value(sc: Scenario, path: str) -> float | None:
    node: Any = sc
    for part in path.split("."):
        node = getattr(node, part, None)
        if node is None:
            return None
    if isinstance(node, bool) or not isinstance(node, int | float):
        return None
    return float(node)


def overlay_of(values: Mapping[str, float], sc: Scenario) -> dict[str, Any]:
    """The scenario overlay that sets ``values`` (dotted path -> number). An estimator
    parameter carries its whole section as tuned (its ``kind`` and every field, e.g. those of a
    ``--set estimator={...}`` of the tune), so that the overlay flies the estimator that was
    tuned over any scenario, not that kind with its defaults or the scenario's own values."""
    out: dict[str, Any] = {}
    for path, v in values.items():
        parts = path.split(".")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = float(f"{v:.6g}")
    if "estimator" in out:
        # a field left to its default (None) is a null, which deletes the base's value
        section = sc.estimator.model_dump()
        out["estimator"] = {"kind": section.pop("kind"), **section, **out["estimator"]}
    return out


@dataclass(frozen=True)
class Weights:
    max: float = 0.25  # on the worst seed's e_m max
    effort: float = 1e-3  # on u_rms [m/s²]
    tv: float = 1e-5  # on the total variation [m/s²/s]


@dataclass(frozen=True)
class Score:
    """A candidate's result over the seeds."""

    j: float
    feasible: bool
    median: float  # median over seeds of the e_m median
    max: float  # max over seeds of the e_m max
    min_sep_m: float  # min over seeds
    u_rms: float
    tv_per_s: float
    per_seed: tuple[dict[str, Any], ...] = field(default=(), compare=False)


def score(runs: Sequence[Mapping[str, Any]], w: Weights, safety_radius_m: float) -> Score:
    """The robust objective (module docstring) of one candidate's runs (``Summary.to_dict()``
    of each seed)."""
    med = [float(r["table_ii"]["median"]) for r in runs]
    mx = [float(r["table_ii"]["max"]) for r in runs]
    sep = [float(r["min_separation_m"]) for r in runs]
    u = [float(r["u_rms"]) for r in runs]
    tv = [float(r["tv_per_s"]) for r in runs]
    vals = med + mx + sep + u + tv
    min_sep = min(sep) if all(math.isfinite(x) for x in sep) else float("nan")
    bad = (
        any(bool(r["diverged"]) for r in runs)
        or not all(math.isfinite(x) for x in vals)
        or not min_sep >= safety_radius_m
    )
    m, x = statistics.median(med), max(mx)
    ur, tvm = statistics.fmean(u), statistics.fmean(tv)
    if bad:
        short = safety_radius_m - min_sep if math.isfinite(min_sep) else safety_radius_m
        j = PENALTY + max(short, 0.0) + (min(m, 10.0) if math.isfinite(m) else 10.0)
        return Score(j, False, m, x, min_sep, ur, tvm, tuple(dict(r) for r in runs))
    j = m + w.max * x + w.effort * ur + w.tv * tvm
    return Score(j, True, m, x, min_sep, ur, tvm, tuple(dict(r) for r in runs))


# -- flying one candidate ------------------------------------------------------------------------


def _fly(job: tuple[dict[str, Any], int, str]) -> dict[str, Any]:
    """One lab run (a worker process can run it: plain data in, plain data out)."""
    from fleet.lab import simulate

    raw, seed, controller = job
    sc = parse_scenario({**raw, "seed": seed}, check_formation=False)
    return simulate(sc, controller).summary.to_dict()


def evaluate(
    raw: Mapping[str, Any],
    overlays: Sequence[Mapping[str, Any]],
    seeds: Sequence[int],
    controller: str,
    mapper: Callable[[Callable[[Any], Any], Iterable[Any]], Iterable[Any]] = map,
) -> list[list[dict[str, Any]]]:
    """Fly every overlay over ``raw`` on every seed; returns the summaries per overlay."""
    jobs = [(merge_overlay(raw, ov), s, controller) for ov in overlays for s in seeds]
    flat = list(mapper(_fly, jobs))
    n = len(seeds)
    return [flat[k * n : (k + 1) * n] for k in range(len(overlays))]


@dataclass
class TuneResult:
    params: list[Param]
    start: dict[str, float]
    best: dict[str, float]
    before: Score
    after: Score
    evaluations: int
    runs: int
    seeds: list[int]
    history: list[tuple[int, float]]  # (candidate number, best J so far)
    overlay: dict[str, Any]


def tune(
    sc: Scenario,
    controller: str = "sta",
    params: Sequence[str] | None = None,
    n_seeds: int = 3,
    budget_runs: int = 120,
    seed: int = 1,
    weights: Weights = Weights(),
    jobs: int = 1,
    sigma0: float = 0.5,
    progress: Callable[[str], None] | None = None,
) -> TuneResult:
    """CMA-ES over ``params`` (default: ``default_params``) with ``budget_runs`` lab runs in
    all (``n_seeds`` per candidate, the starting point included). Deterministic for a given
    ``seed``; ``jobs`` > 1 flies the runs of a generation in worker processes."""
    try:
        import cma
    except ModuleNotFoundError as exc:
        raise ModuleNotFoundError(
            "fleet tune needs the cma package (the [fleet] extra)", name="cma"
        ) from exc
    if n_seeds < 1:
        raise ConfigError("--seeds", f"must be >= 1, got {n_seeds}")
    space = param_space(sc, list(params) if params else default_params(sc, controller))
    if not space:
        raise ConfigError("--params", "nothing to tune")
    if budget_runs < 2 * n_seeds:
        raise ConfigError(
            "--budget", f"needs at least 2 candidates ({2 * n_seeds} runs), got {budget_runs}"
        )
    raw = copy.deepcopy(sc.raw)
    seeds = [sc.seed + k for k in range(n_seeds)]
    radius = sc.safety.min_separation_m
    say = progress or (lambda s: None)
    start = {p.path: float(get_value(sc, p.path) or 0.0) for p in space}
    pool = None
    mapper: Callable[[Callable[[Any], Any], Iterable[Any]], Iterable[Any]] = map
    if jobs > 1:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(jobs)
        mapper = pool.map
    t_start = time.monotonic()
    try:
        (before_runs,) = evaluate(raw, [overlay_of(start, sc)], seeds, controller, mapper)
        before = score(before_runs, weights, radius)
        runs = n_seeds
        best_vals, best = dict(start), before
        history = [(1, before.j)]
        say(f"start: {_describe(before)}")
        x0 = [p.to_x(start[p.path]) for p in space]
        lo = [p.x_bounds[0] for p in space]
        hi = [p.x_bounds[1] for p in space]
        x0 = [min(max(x, a + 1e-9), b - 1e-9) for x, a, b in zip(x0, lo, hi, strict=True)]
        opts = {
            "seed": seed,
            "bounds": [lo, hi],
            "CMA_stds": [1.0 if p.scale == "log" else 0.4 * (p.high - p.low) for p in space],
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
        }
        es = cma.CMAEvolutionStrategy(x0, sigma0, opts)
        n_cand = 1
        gen = 0
        while runs + n_seeds <= budget_runs:
            xs = es.ask()
            room = (budget_runs - runs) // n_seeds
            xs = xs[:room]
            vals = [{p.path: p.from_x(x) for p, x in zip(space, xv, strict=True)} for xv in xs]
            results = evaluate(raw, [overlay_of(v, sc) for v in vals], seeds, controller, mapper)
            scores = [score(r, weights, radius) for r in results]
            runs += n_seeds * len(xs)
            gen += 1
            for v, s_ in zip(vals, scores, strict=True):
                n_cand += 1
                if s_.j < best.j:
                    best, best_vals = s_, v
                history.append((n_cand, best.j))
            if len(xs) == es.popsize:
                es.tell(xs, [s_.j for s_ in scores])
            el = time.monotonic() - t_start
            say(
                f"generation {gen}: {n_cand} candidates, {runs}/{budget_runs} runs, "
                f"{el:.0f} s; best {_describe(best)}"
            )
            if len(xs) < es.popsize:
                break
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    overlay = overlay_of(best_vals, sc)
    return TuneResult(space, start, best_vals, before, best, n_cand, runs, seeds, history, overlay)


def _describe(s: Score) -> str:
    flag = "" if s.feasible else " INFEASIBLE"
    return (
        f"J {s.j:.5f}{flag} (e_m median {s.median:.4f}, max {s.max:.4f}, min separation "
        f"{s.min_sep_m:.3f} m, u_rms {s.u_rms:.3f}, TV {s.tv_per_s:.1f})"
    )


def table_lines(result: TuneResult) -> list[str]:
    """The before/after table (Markdown), also written into the overlay's header."""
    b, a = result.before, result.after
    rows = [
        "| | J | e_m median (median of seeds) | e_m max (worst seed) | min separation [m] "
        "| u_rms [m/s²] | TV [m/s²/s] |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, s in (("before", b), ("after", a)):
        rows.append(
            f"| {name}{'' if s.feasible else ' (infeasible)'} | {s.j:.5f} | {s.median:.4f} | "
            f"{s.max:.4f} | {s.min_sep_m:.3f} | {s.u_rms:.3f} | {s.tv_per_s:.1f} |"
        )
    rows += ["", "| parameter | before | after |", "|---|---:|---:|"]
    for p in result.params:
        rows.append(f"| {p.path} | {result.start[p.path]:.6g} | {result.best[p.path]:.6g} |")
    return rows


def overlay_text(result: TuneResult, command: str) -> str:
    head = [
        f"# fleet tune result: {command}",
        f"# {result.evaluations} candidates, {result.runs} lab runs, seeds {result.seeds}.",
        "# Apply with --conditions THIS_FILE (an overlay: deep-merged over the scenario).",
        "#",
    ]
    head += [f"# {ln}" if ln else "#" for ln in table_lines(result)]
    return "\n".join(head) + "\n" + yaml.safe_dump(result.overlay, sort_keys=False)


def tune_command(args: Any) -> int:
    from formation.scenario import load_scenario

    sc = load_scenario(args.scenario, args.overrides, conditions=args.conditions)
    controller = args.controller or sc.controller.kind
    params = [p.strip() for p in args.params.split(",") if p.strip()] if args.params else None

    def progress(line: str) -> None:
        if not args.quiet:
            print(f"tune: {line}", file=sys.stderr, flush=True)

    weights = Weights(args.w_max, args.w_effort, args.w_tv)
    res = tune(
        sc,
        controller,
        params,
        n_seeds=args.seeds,
        budget_runs=args.budget,
        seed=args.seed,
        weights=weights,
        jobs=args.jobs,
        sigma0=args.sigma,
        progress=progress,
    )
    out = Path(args.out) if args.out else Path("out") / f"tuned-{sc.name}.yaml"
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = "fleet tune " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["tune"] else sc.name
    out.write_text(overlay_text(res, cmd))
    print("\n".join(table_lines(res)))
    print(f"\noverlay written to {out} (use it with --conditions {out})")
    return 0 if res.after.feasible else 1

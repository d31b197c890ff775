"""Planning benchmark against its targets: build + solve a campus CAS, a dense baseline, and a replan.

Measures, on the large campus (``reference`` if ``large`` does not exist) and on ``reference``; every
timing is reported as the median and the minimum over its runs (``*_ms`` / ``*_min_ms``): the VM this
runs on is shared, so the minimum is the steadier estimate of the cost and the median of what a caller
sees.

* ``build_solve_ms``: end to end from the parsed campus: build_domain + feedback_array + build_cas +
  plan; target <= 50 ms. ``validate`` is timed apart.
* ``plan_ms``: the planner from scratch: build_cas + plan from a built domain and feedback array, on a
  fresh DomainModel object each run, so the per-domain pattern cache of :mod:`multicas._cas_fast` is rebuilt
  every time (nothing is reused between runs). This is what the dense baseline does too.
* ``cold_plan_ms``: build_cas + plan without a warm start on the domain already built (what an agent
  does at the start of an episode: the per-domain pattern is cached, the value iteration starts at 0).
* ``dense_baseline_ms``: a straightforward dense value iteration on the same augmented model, in this
  process: a dense ``states x (actions * levels) x states`` tensor built from T and tau with Eq. (1)
  (vectorised numpy, not the reference's Python loops), then plain synchronous Bellman backups (one
  BLAS matrix-vector product per sweep, no self-loop trick) until max |dV| < 1e-10; timed including
  the dense build, over ``--dense-runs`` runs after a first run that is reported apart as
  ``dense_cold_ms`` (it pays the page faults of a fresh 157 MB tensor, as a rebuild per replan would).
  The sparse runs of ``plan_ms`` are split before and after the dense runs so both see the same load.
* ``ratio`` = dense_baseline_ms / plan_ms (both medians; same inputs: domain + feedback + kappa),
  target >= 100; ``ratio_min`` uses both minima. ``ratio_end_to_end`` = dense_baseline_ms /
  build_solve_ms also charges the sparse side with build_domain + feedback_array, which the dense side
  does not do (kept for comparison with earlier reports). ``max_abs_diff`` = max |V_dense - V_sparse|
  must be <= 1e-6.
* ``replan_ms``: after the feedback of a few obstacle states changes: build_cas + warm-started plan
  (over several changes); target <= 10 ms.
* ``solver_ratio_cold`` / ``solver_ratio_replan``: the solve alone (on a prepared grid) by the
  default solver (compiled Gauss-Seidel sweeps with exact policy evaluation, :mod:`multicas._sweeps`)
  against the synchronous numpy sweeps it replaced (``method="jacobi"``; ``jacobi_*``), on the same
  models in this process, interleaved: from scratch, and warm-started after a feedback change.

The feedback profile is a CountsProfile fitted on synthetic, seeded feedback (no operator rules are
read). Usage: ``python benchmarks/planning.py [--runs 15] [--seed 0]``. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources

import numpy as np

from multicas.autonomy import CostModel, initial_allowed_levels, level_mask
from multicas.campus import Campus, load_campus
from multicas.cas import CASModel, Plan, build_cas, plan
from multicas.domain import DomainModel, build_domain
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackProfile, FeedbackRecord, feedback_array
from multicas.planning import solve_prepared
from multicas.types import N_ACTIONS, N_LEVELS, OBSTACLE_ACTION

TARGET_BUILD_SOLVE_MS = 50.0
TARGET_RATIO = 100.0
TARGET_REPLAN_MS = 10.0
DENSE_TOLERANCE = 1e-10
#: (start, goal) offices per campus; the reference pair is the pyCAS b -> t task.
TASKS = {"reference": ("b", "t")}


def times_ms(fn: Callable[[], object], runs: int, warm_up: bool = True) -> tuple[list[float], object]:
    """Wall times of ``runs`` calls of ``fn`` in ms (after one untimed warm-up call) and its last result."""
    result = fn() if warm_up else None
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        result = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return times, result


def median_ms(fn: Callable[[], object], runs: int) -> tuple[float, object]:
    """Median wall time of ``fn`` in ms over ``runs`` calls (after one warm-up call) and its last result."""
    times, result = times_ms(fn, runs)
    return statistics.median(times), result


def synthetic_profiles(campus: Campus, rng: np.random.Generator, n_rows: int = 400) -> dict[str, FeedbackProfile]:
    """CountsProfiles on the initial active features, fitted on random feedback (levels 1 and 2)."""
    log = FeedbackLog(campus)
    for action, kind in ((a, k) for k, a in OBSTACLE_ACTION.items()):
        columns = campus.kind_features(kind)
        for i in range(n_rows):
            features = {f: str(rng.choice(campus.feature_values(kind, f))) for f in columns}
            level = int(rng.integers(1, 3))
            yes = bool(rng.random() < 0.6)
            signal = ("approve" if yes else "disapprove") if level == 1 else ("none" if yes else "override")
            log.add(
                FeedbackRecord(
                    record_id=f"{action}-{i}",
                    robot="bench",
                    operator="synthetic",
                    episode=0,
                    step=i,
                    action=action,
                    level=level,
                    signal=signal,
                    features=features,
                )
            )
    return {
        action: CountsProfile().fit(log.table(action), campus.active_features(kind))
        for kind, action in OBSTACLE_ACTION.items()
    }


@dataclass(frozen=True, slots=True)
class Task:
    """What one from-scratch build needs besides the domain: profiles and the start/goal cells."""

    campus: Campus
    profiles: dict[str, FeedbackProfile]
    start_cell: tuple[int, int]
    goal_cell: tuple[int, int]


@dataclass(frozen=True, slots=True)
class Built:
    """The result of one from-scratch build + solve."""

    domain: DomainModel
    feedback: np.ndarray
    allowed: np.ndarray
    ssp: CASModel
    plan: Plan


def build_and_solve(task: Task) -> Built:
    """From scratch: the domain, lambda, initial kappa, the augmented SSP of Eq. (1), and its plan."""
    domain = build_domain(task.campus)
    feedback = feedback_array(domain, task.profiles)
    allowed = level_mask(initial_allowed_levels(domain.flagged))
    goals = domain.goal_states(*task.goal_cell)
    ssp = build_cas(domain, feedback, allowed, goals, domain.cell_state(*task.start_cell))
    return Built(domain, feedback, allowed, ssp, plan(ssp))


def dense_value_iteration(
    domain: DomainModel, feedback: np.ndarray, allowed: np.ndarray, goals: np.ndarray, costs: CostModel = CostModel()
) -> tuple[np.ndarray, int, float]:
    """The baseline: dense Eq. (1) tensor + plain synchronous value iteration. Returns (V, sweeps, build ms)."""
    t0 = time.perf_counter()
    n = domain.n_states
    t = domain.transitions.toarray().reshape(n, N_ACTIONS, n)
    tau = domain.human_transitions.toarray().reshape(n, N_ACTIONS, n)
    approve = feedback[..., 0:1]
    no_override = feedback[..., 1:2]
    stay = np.eye(n)[:, None, :]
    dense = np.empty((n, N_ACTIONS, N_LEVELS, n))
    dense[:, :, 0] = tau
    dense[:, :, 1] = approve * t + (1.0 - approve) * stay
    dense[:, :, 2] = no_override * t + (1.0 - no_override) * tau
    dense[:, :, 3] = t
    matrix = dense.reshape(n * N_ACTIONS * N_LEVELS, n)
    level_cost = costs.level_costs()
    cost = domain.costs[:, :, None] + level_cost[None, None, :] + np.zeros((1, 1, N_LEVELS))
    cost[:, :, 2] += costs.override_cost * (1.0 - feedback[..., 1])
    cost = np.where(allowed, cost, np.inf).reshape(-1)
    build_ms = (time.perf_counter() - t0) * 1e3
    values = np.zeros(n)
    sweeps = 0
    while True:
        sweeps += 1
        new = (cost + matrix @ values).reshape(n, N_ACTIONS * N_LEVELS).min(axis=1)
        new[goals] = 0.0
        residual = float(np.max(np.abs(new - values)))
        values = new
        if residual < DENSE_TOLERANCE:
            return values, sweeps, build_ms


def changed_feedback(built: Built, rng: np.random.Generator, n_states: int = 5) -> np.ndarray:
    """The feedback array with new P(approve) / P(no override) at a few obstacle states."""
    feedback = built.feedback.copy()
    states = rng.choice(built.domain.obstacle_states, n_states, replace=False)
    feedback[states, built.domain.obstacle_action[states]] = rng.uniform(0.05, 1.0, (n_states, 2))
    return feedback


def measure(name: str, runs: int, dense_runs: int, seed: int) -> dict[str, float | int | str]:
    """Every figure for one campus."""
    campus = load_campus(name)
    rng = np.random.default_rng(seed)
    offices = sorted(campus.offices)
    start, goal = TASKS.get(name, (offices[0], offices[-1]))
    task = Task(campus, synthetic_profiles(campus, rng), campus.offices[start], campus.offices[goal])

    build_times, built = times_ms(lambda: build_and_solve(task), runs)
    assert isinstance(built, Built)
    validate_ms, _ = median_ms(built.ssp.validate, runs)
    sparse = built.plan.values
    if not np.isfinite(sparse).all():
        raise SystemExit(f"{name}: some states cannot reach the goal; the dense baseline needs finite values")
    goals, start_state = built.ssp.goals, built.ssp.start

    def plan_from_scratch() -> Plan:
        # A fresh DomainModel object (same arrays): the per-domain pattern cache is rebuilt, as for a new domain.
        domain = dataclasses.replace(built.domain)
        return plan(build_cas(domain, built.feedback, built.allowed, goals, start_state))

    plan_times, _ = times_ms(plan_from_scratch, runs - runs // 2)
    dense_times, dense_builds = [], []
    for _ in range(dense_runs + 1):  # the first run (fresh 157 MB pages) is reported apart as "cold"
        t0 = time.perf_counter()
        dense, sweeps, dense_build_ms = dense_value_iteration(
            built.domain, built.feedback, built.allowed, built.ssp.goals
        )
        dense_times.append((time.perf_counter() - t0) * 1e3)
        dense_builds.append(dense_build_ms)
    dense_cold_ms = dense_times.pop(0)
    dense_builds.pop(0)
    more, scratch = times_ms(plan_from_scratch, runs // 2, warm_up=False)
    plan_times += more
    assert isinstance(scratch, Plan)
    if not (np.array_equal(scratch.values, sparse) and np.array_equal(scratch.level, built.plan.level)):
        raise SystemExit(f"{name}: planning on a fresh domain object gave a different plan")
    cold_times, _ = times_ms(
        lambda: plan(build_cas(built.domain, built.feedback, built.allowed, goals, start_state)), runs
    )
    dense_ms, dense_build_ms = statistics.median(dense_times), statistics.median(dense_builds)
    plan_ms, build_ms = statistics.median(plan_times), statistics.median(build_times)
    max_abs_diff = float(np.max(np.abs(dense - sparse)))

    replans: list[float] = []
    replan_sweeps: list[int] = []
    for _ in range(runs):
        feedback = changed_feedback(built, rng)
        t0 = time.perf_counter()
        ssp = build_cas(built.domain, feedback, built.allowed, goals, start_state)
        result = plan(ssp, warm_start=built.plan.values)
        replans.append((time.perf_counter() - t0) * 1e3)
        replan_sweeps.append(result.solution.iterations)
    cold = plan(build_cas(built.domain, feedback, built.allowed, goals, start_state))
    warm_diff = float(np.max(np.abs(cold.values - result.values)))
    # The solve alone, by the compiled solver and by the synchronous numpy sweeps it replaced, on the same
    # models (interleaved): from scratch, and warm-started after a feedback change.
    solve_times: dict[str, list[float]] = {"new-cold": [], "jacobi-cold": [], "new-warm": [], "jacobi-warm": []}
    for _ in range(runs):
        cold_ssp = build_cas(built.domain, built.feedback, built.allowed, goals, start_state)
        warm_ssp = build_cas(built.domain, changed_feedback(built, rng), built.allowed, goals, start_state)
        cold_grid, warm_grid = cold_ssp._prepared(), warm_ssp._prepared()
        assert cold_grid is not None
        assert warm_grid is not None
        for method, key in (("gauss-seidel", "new"), ("jacobi", "jacobi")):
            t0 = time.perf_counter()
            got = solve_prepared(cold_grid, method=method)
            solve_times[f"{key}-cold"].append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            got_warm = solve_prepared(warm_grid, warm_start=built.plan.values, method=method)
            solve_times[f"{key}-warm"].append((time.perf_counter() - t0) * 1e3)
            if method == "jacobi":
                jacobi, jacobi_warm = got, got_warm
            else:
                new_warm = got_warm
    solve_ms = {key: statistics.median(times) for key, times in solve_times.items()}
    jacobi_diff = float(np.max(np.abs(jacobi.values - sparse)))

    return {
        "campus": name,
        "task": f"{start}->{goal}",
        "states": built.domain.n_states,
        "cas_actions": built.ssp.n_actions,
        "nnz": int(built.ssp.transitions.nnz),
        "build_solve_ms": round(build_ms, 3),
        "build_solve_min_ms": round(min(build_times), 3),
        "plan_ms": round(plan_ms, 3),
        "plan_min_ms": round(min(plan_times), 3),
        "cold_plan_ms": round(statistics.median(cold_times), 3),
        "cold_plan_min_ms": round(min(cold_times), 3),
        "validate_ms": round(validate_ms, 3),
        "sweeps": built.plan.solution.iterations,
        "dense_baseline_ms": round(dense_ms, 1),
        "dense_baseline_min_ms": round(min(dense_times), 1),
        "dense_build_ms": round(dense_build_ms, 1),
        "dense_cold_ms": round(dense_cold_ms, 1),
        "dense_sweeps": sweeps,
        "ratio": round(dense_ms / plan_ms, 1),
        "ratio_min": round(min(dense_times) / min(plan_times), 1),
        "ratio_cold": round(dense_cold_ms / plan_ms, 1),
        "ratio_end_to_end": round(dense_ms / build_ms, 1),
        "max_abs_diff": max_abs_diff,
        "replan_ms": round(statistics.median(replans), 3),
        "replan_min_ms": round(min(replans), 3),
        "replan_sweeps_median": int(statistics.median(replan_sweeps)),
        "replan_cold_sweeps": cold.solution.iterations,
        "warm_vs_cold_max_abs_diff": warm_diff,
        "v_start": float(sparse[start_state]),
        "solve_ms": round(solve_ms["new-cold"], 3),
        "solve_replan_ms": round(solve_ms["new-warm"], 3),
        "solve_replan_sweeps": new_warm.iterations,
        "jacobi_solve_ms": round(solve_ms["jacobi-cold"], 3),
        "jacobi_solve_replan_ms": round(solve_ms["jacobi-warm"], 3),
        "jacobi_sweeps": jacobi.iterations,
        "jacobi_replan_sweeps": jacobi_warm.iterations,
        "solver_ratio_cold": round(solve_ms["jacobi-cold"] / solve_ms["new-cold"], 1),
        "solver_ratio_replan": round(solve_ms["jacobi-warm"] / solve_ms["new-warm"], 1),
        "jacobi_max_abs_diff": jacobi_diff,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=15, help="timed repetitions per figure (median)")
    parser.add_argument("--dense-runs", type=int, default=3, help="runs of the dense baseline (median)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    has_large = resources.files("multicas").joinpath("data", "campuses", "large.toml").is_file()
    main_campus = "large" if has_large else "reference"
    print(f"main campus: {main_campus} ({'large.toml found' if has_large else 'no large.toml, using reference'})")
    results = {main_campus: measure(main_campus, args.runs, args.dense_runs, args.seed)}
    if main_campus != "reference":
        results["reference"] = measure("reference", args.runs, args.dense_runs, args.seed)
    for name, r in results.items():
        print(
            f"{name}: {r['states']} states, {r['nnz']} nonzeros; end to end {r['build_solve_ms']} ms "
            f"(min {r['build_solve_min_ms']}; validate {r['validate_ms']} ms apart); planner from scratch "
            f"{r['plan_ms']} ms (min {r['plan_min_ms']}, {r['sweeps']} sweeps; on a built domain "
            f"{r['cold_plan_ms']} ms, min {r['cold_plan_min_ms']}); dense {r['dense_baseline_ms']} ms "
            f"(min {r['dense_baseline_min_ms']}; build {r['dense_build_ms']} ms + {r['dense_sweeps']} sweeps) "
            f"= {r['ratio']}x (min/min {r['ratio_min']}x; cold {r['dense_cold_ms']} ms = {r['ratio_cold']}x; "
            f"end to end {r['ratio_end_to_end']}x); max|dV| {r['max_abs_diff']:.2e}; replan {r['replan_ms']} ms "
            f"(min {r['replan_min_ms']}; {r['replan_sweeps_median']} sweeps vs {r['replan_cold_sweeps']} cold); "
            f"the solve alone {r['solve_ms']} ms cold ({r['sweeps']} sweeps), {r['solve_replan_ms']} ms replanning "
            f"({r['solve_replan_sweeps']}) against synchronous numpy sweeps {r['jacobi_solve_ms']} ms "
            f"({r['jacobi_sweeps']}) and {r['jacobi_solve_replan_ms']} ms ({r['jacobi_replan_sweeps']}): "
            f"{r['solver_ratio_cold']}x cold, {r['solver_ratio_replan']}x replanning "
            f"(max|dV| {r['jacobi_max_abs_diff']:.1e})"
        )
    main_result = results[main_campus]
    checks = {
        "build_solve_ok": float(main_result["build_solve_ms"]) <= TARGET_BUILD_SOLVE_MS,
        "ratio_ok": float(main_result["ratio"]) >= TARGET_RATIO,
        "replan_ok": float(main_result["replan_ms"]) <= TARGET_REPLAN_MS,
        "agreement_ok": all(float(r["max_abs_diff"]) <= 1e-6 for r in results.values()),
    }
    for key, ok in checks.items():
        print(f"{key}: {'yes' if ok else 'NO'}")
    summary = {
        **{
            k: main_result[k]
            for k in (
                "campus",
                "states",
                "build_solve_ms",
                "build_solve_min_ms",
                "plan_ms",
                "plan_min_ms",
                "cold_plan_ms",
                "dense_baseline_ms",
                "ratio",
                "ratio_min",
                "ratio_end_to_end",
                "replan_ms",
                "replan_min_ms",
                "max_abs_diff",
            )
        },
        "targets": {"build_solve_ms": TARGET_BUILD_SOLVE_MS, "ratio": TARGET_RATIO, "replan_ms": TARGET_REPLAN_MS},
        **checks,
        "per_campus": results,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()

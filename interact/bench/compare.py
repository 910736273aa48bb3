"""Paired comparison of two planners' closed-loop results (``interact compare``).

The benchmark (``interact.bench.runner``) runs every scenario once per planner, on the same traffic, so a
planner P and a baseline B are compared scenario by scenario: their rows with the same scenario id form a pair.
Per suite (the suite of P's row) and over all pairs:

* n, the number of pairs, and each planner's mean score; a failed run scores 0, as in the runner's summary, and
  stays in the pairs;
* the mean paired difference  d = (1/n) sum_i (s_i^P - s_i^B)  with a 95 % percentile-bootstrap interval: the n
  differences are resampled with replacement ``BOOTSTRAP_RESAMPLES`` times (generator seeded with
  ``BOOTSTRAP_SEED``, so the interval is reproducible), and the interval is the 2.5th and 97.5th percentiles of
  the resampled means. An interval above 0 says P's advantage is not the luck of these n scenarios;
* wins / ties / losses: d_i > tau, |d_i| <= tau, d_i < -tau, with tau = ``TIE_TOLERANCE`` = 0.01;
* per planner: failed runs; runs with at least one at-fault collision (``no_ego_at_fault_collisions`` < 1: 0 for
  a vehicle or pedestrian, 0.5 for one static object); and the means over the ok runs that have them of
  ``lane_changes_to_goal``, ``ego_is_comfortable`` and the plan consistency (``plan_consistency_2s_m`` and
  ``..._p95_m``, ``interact.sim.metrics.plan_consistency``).

Per scene: every pair whose scores differ by more than tau, with the terms in which the two runs differ (and the
collisions that nuPlan's non-reactive caveat marks, ``interact.sim.replay.blind_collisions``), so a suite's mean
difference can be traced to its scenes.

Several results folders: each planner's rows come from the first folder, in the order given, that holds that
planner, so a planner run on its own (``interact bench --predictor smart``) pairs with the baseline of another
run: ``interact compare SMART_DIR CV_DIR --baseline pdm-closed`` takes ``interact`` from SMART_DIR and
``pdm-closed`` from CV_DIR. Rows pair only when both runs used the same agent mode and, where ``config.json`` says,
the same suites version; otherwise the ids name different traffic and ``CompareError`` says so.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from interact.bench.runner import BLIND_COLUMNS, OK, PLAN_CONSISTENCY_COLUMNS, REACTIVE, metric_columns, read_results
from interact.viz.names import term_header

TIE_TOLERANCE = 0.01
"""tau: a pair whose score difference is at most this in magnitude is a tie (our choice: scores print with 3
decimals; 0.01 is below any difference worth a decision)."""
CONFIDENCE = 0.95
"""Coverage of the bootstrap interval of the mean paired difference (issue 11: 95 %)."""
BOOTSTRAP_RESAMPLES = 10_000
"""Bootstrap resamples B: the Monte-Carlo error of a 2.5 % percentile is below 0.002 at n = 30 pairs."""
BOOTSTRAP_SEED = 0
"""Seed of the bootstrap's generator: the same results give the same interval."""
AT_FAULT = "no_ego_at_fault_collisions"
LANE_CHANGES = "lane_changes_to_goal"
COMFORT = "ego_is_comfortable"
_MEANS = (LANE_CHANGES, COMFORT, *PLAN_CONSISTENCY_COLUMNS)
"""Columns averaged per planner over its ok runs (where the column exists)."""


class CompareError(ValueError):
    """Input ``compare`` cannot pair: a missing folder or results file, an unknown planner, no common scenario,
    runs of different modes or suites versions."""


@dataclass(frozen=True)
class Source:
    """Where one planner's rows come from: its name, the results ``folder``, and that run's ``predictor`` and
    ``suite_version`` from its ``config.json`` (None where the file does not say)."""

    planner: str
    folder: str
    predictor: str | None
    suite_version: int | None


@dataclass(frozen=True)
class PlannerStats:
    """One planner on a group of pairs: mean ``score`` (failed runs 0), ``failed`` runs, runs with an
    ``at_fault_collisions`` (of the ok runs), and the means over its ok runs of ``lane_changes_to_goal``,
    ``ego_is_comfortable`` and the plan consistency [m] (None where no run has the column)."""

    score: float
    failed: int
    at_fault_collisions: int
    lane_changes_to_goal: float | None
    ego_is_comfortable: float | None
    plan_consistency_2s_m: float | None
    plan_consistency_2s_p95_m: float | None


@dataclass(frozen=True)
class GroupComparison:
    """A group of pairs (a suite, or ``overall``): ``scenarios`` pairs, each planner's ``PlannerStats``, the mean
    paired ``difference`` planner - baseline with its bootstrap interval [``low``, ``high``], and the ``wins``,
    ``ties`` and ``losses`` of the planner."""

    name: str
    scenarios: int
    planner: PlannerStats
    baseline: PlannerStats
    difference: float
    low: float
    high: float
    wins: int
    ties: int
    losses: int


@dataclass(frozen=True)
class SceneDifference:
    """One pair whose scores differ by more than tau: its ``scenario_id`` and ``suite``, both ``score``s, their
    ``difference`` planner - baseline, and ``terms``: each term (or collision count, ``BLIND_COLUMNS``) whose
    values differ, as (planner, baseline), None where a run lacks it (a failed run)."""

    scenario_id: str
    suite: str
    planner_score: float
    baseline_score: float
    difference: float
    terms: dict[str, tuple[float | None, float | None]]


@dataclass(frozen=True)
class Comparison:
    """``compare``'s result: both ``Source``s, the agent ``mode``, one ``GroupComparison`` per suite (in the order
    of the planner's rows) and ``overall``, the scenario ids only one of the two has (left out of the pairs), and
    the settings of the statistics."""

    planner: Source
    baseline: Source
    mode: str
    suites: tuple[GroupComparison, ...]
    overall: GroupComparison
    planner_only: tuple[str, ...]
    baseline_only: tuple[str, ...]
    scenes: tuple[SceneDifference, ...] = ()
    """The pairs that differ (``SceneDifference``), in the order of the planner's rows."""
    tie_tolerance: float = TIE_TOLERANCE
    confidence: float = CONFIDENCE
    resamples: int = BOOTSTRAP_RESAMPLES
    seed: int = BOOTSTRAP_SEED

    def to_json(self) -> dict[str, Any]:
        """The JSON document of ``interact compare --json``."""
        doc = asdict(self)
        doc["suites"] = {g["name"]: g for g in doc["suites"]}
        return doc


# ---------------------------------------------------------------------------------------------- statistics
def bootstrap_interval(differences: np.ndarray, resamples: int = BOOTSTRAP_RESAMPLES, confidence: float = CONFIDENCE,
                       seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``differences`` (n,): the (1 - c)/2 and (1 + c)/2 quantiles of
    the means of ``resamples`` resamples of n values drawn with replacement (``numpy.random.default_rng(seed)``)."""
    d = np.asarray(differences, dtype=float)
    if d.ndim != 1 or d.size == 0:
        raise ValueError(f"differences must be a non-empty 1-D array, got shape {d.shape}")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(resamples, d.size))].mean(axis=1)
    low, high = np.quantile(means, [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0])
    return float(low), float(high)


def _mean(rows: list[dict[str, Any]], column: str) -> float | None:
    values = [r[column] for r in rows if r["status"] == OK and r.get(column) is not None]
    return float(np.mean(values)) if values else None


def _stats(rows: list[dict[str, Any]]) -> PlannerStats:
    ok = [r for r in rows if r["status"] == OK]
    return PlannerStats(
        score=float(np.mean([r["score"] for r in rows])),
        failed=len(rows) - len(ok),
        at_fault_collisions=sum(1 for r in ok if r.get(AT_FAULT, 1.0) < 1.0),
        **{column: _mean(rows, column) for column in _MEANS},
    )


def compare_pairs(name: str, pairs: list[tuple[dict[str, Any], dict[str, Any]]], tie_tolerance: float = TIE_TOLERANCE,
                  resamples: int = BOOTSTRAP_RESAMPLES, confidence: float = CONFIDENCE,
                  seed: int = BOOTSTRAP_SEED) -> GroupComparison:
    """The ``GroupComparison`` of (planner row, baseline row) ``pairs`` (module docstring)."""
    planner, baseline = [p for p, _ in pairs], [b for _, b in pairs]
    d = np.array([p["score"] - b["score"] for p, b in pairs], dtype=float)
    low, high = bootstrap_interval(d, resamples, confidence, seed)
    # A difference of exactly tau (0.51 - 0.50) is a few ulps above it in floating point: still a tie.
    tau = tie_tolerance + 1e-12
    return GroupComparison(name, len(pairs), _stats(planner), _stats(baseline), float(d.mean()), low, high,
                           wins=int(np.sum(d > tau)), ties=int(np.sum(np.abs(d) <= tau)), losses=int(np.sum(d < -tau)))


_AGGREGATES = ("multiplicative", "weighted", "score")  # what the terms make, not terms: left out of a scene's list


def scene_differences(pairs: list[tuple[dict[str, Any], dict[str, Any]]],
                      tie_tolerance: float = TIE_TOLERANCE) -> tuple[SceneDifference, ...]:
    """The ``SceneDifference`` of each (planner row, baseline row) pair whose scores differ by more than
    ``tie_tolerance`` (module docstring)."""
    out = []
    for p, b in pairs:
        d = p["score"] - b["score"]
        if abs(d) <= tie_tolerance + 1e-12:  # as compare_pairs' ties
            continue
        columns = [c for c in metric_columns([p, b]) if c not in _AGGREGATES] + list(BLIND_COLUMNS)
        terms = {c: (p.get(c), b.get(c)) for c in columns
                 if (p.get(c), b.get(c)) != (None, None) and p.get(c) != b.get(c)}
        out.append(SceneDifference(p["scenario_id"], p["suite"], float(p["score"]), float(b["score"]), float(d),
                                   terms))
    return tuple(out)


# ---------------------------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class _Folder:
    path: Path
    rows: tuple[dict[str, Any], ...]
    config: dict[str, Any]


def _load(folder: str | os.PathLike) -> _Folder:
    path = Path(folder)
    if not path.is_dir():
        raise CompareError(f"results folder {path} does not exist (or is not a folder)")
    results = path / "results.parquet"
    if not results.is_file():
        raise CompareError(f"{path} has no results.parquet (is it an `interact bench` output folder?)")
    config_path = path / "config.json"
    try:
        config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    except json.JSONDecodeError as err:
        raise CompareError(f"{config_path} is not valid JSON: {err}") from None
    return _Folder(path, tuple(read_results(results)), config)


def _source(folders: list[_Folder], planner: str, role: str) -> tuple[Source, list[dict[str, Any]]]:
    """The first folder holding ``planner``, as a ``Source``, and that planner's rows in it."""
    for folder in folders:
        rows = [r for r in folder.rows if r["planner"] == planner]
        if rows:
            return Source(planner, str(folder.path), folder.config.get("predictor"),
                          folder.config.get("suite_version")), rows
    available = sorted({r["planner"] for f in folders for r in f.rows})
    raise CompareError(f"unknown {role} {planner!r}: no rows in {', '.join(str(f.path) for f in folders)} "
                       f"(available: {', '.join(available) or 'none'})")


def compare(folders: list[str | os.PathLike] | str | os.PathLike, baseline: str, planner: str = "interact",
            tie_tolerance: float = TIE_TOLERANCE, resamples: int = BOOTSTRAP_RESAMPLES,
            confidence: float = CONFIDENCE, seed: int = BOOTSTRAP_SEED) -> Comparison:
    """Compare ``planner`` with ``baseline`` on the scenarios both ran in the results ``folders`` (one or several
    ``interact bench`` output folders; module docstring). Raises ``CompareError`` for input it cannot pair."""
    folders = [folders] if isinstance(folders, (str, os.PathLike)) else list(folders)
    if not folders:
        raise CompareError("name at least one results folder")
    if planner == baseline:
        raise CompareError(f"the planner and the baseline are both {planner!r}: compare two different planners")
    loaded = [_load(f) for f in folders]
    p_source, p_rows = _source(loaded, planner, "planner")
    b_source, b_rows = _source(loaded, baseline, "baseline")
    versions = (p_source.suite_version, b_source.suite_version)
    if None not in versions and versions[0] != versions[1]:
        raise CompareError(f"{planner} ({p_source.folder}) ran suites version {p_source.suite_version}, {baseline} "
                           f"({b_source.folder}) version {b_source.suite_version}: the same ids are other traffic")
    b_by_id = {r["scenario_id"]: r for r in b_rows}
    pairs = [(p, b_by_id[p["scenario_id"]]) for p in p_rows if p["scenario_id"] in b_by_id]
    if not pairs:
        raise CompareError(f"no paired scenarios: {planner} ({p_source.folder}, {len(p_rows)} runs) and {baseline} "
                           f"({b_source.folder}, {len(b_rows)} runs) share no scenario id")
    modes = {(p.get("mode", REACTIVE), b.get("mode", REACTIVE)) for p, b in pairs}
    if len(modes) > 1 or len(set(next(iter(modes)))) > 1:
        raise CompareError(f"the pairs mix agent modes (planner, baseline): {sorted(modes)}; compare runs of one "
                           "mode (interact bench --mode)")
    p_ids = {p["scenario_id"] for p, _ in pairs}
    settings = {"tie_tolerance": tie_tolerance, "resamples": resamples, "confidence": confidence, "seed": seed}
    suites = tuple(compare_pairs(suite, [pair for pair in pairs if pair[0]["suite"] == suite], **settings)
                   for suite in dict.fromkeys(p["suite"] for p, _ in pairs))
    return Comparison(p_source, b_source, next(iter(modes))[0], suites, compare_pairs("overall", pairs, **settings),
                      planner_only=tuple(r["scenario_id"] for r in p_rows if r["scenario_id"] not in b_by_id),
                      baseline_only=tuple(r["scenario_id"] for r in b_rows if r["scenario_id"] not in p_ids),
                      scenes=scene_differences(pairs, tie_tolerance), **settings)


# ---------------------------------------------------------------------------------------------- table
def _pair(a: float | int | None, b: float | int | None, fmt: str) -> str:
    return " / ".join("-" if v is None else format(v, fmt) for v in (a, b))


def format_comparison(c: Comparison) -> str:
    """``compare``'s table: one line per suite and one overall, then what the columns mean."""
    p, b = c.planner.planner, c.baseline.planner
    wp, wb = max(len(p), 8), max(len(b), 8)

    def where(s: Source) -> str:
        return f"{s.planner} ({s.folder}" + (f", predictor {s.predictor}" if s.predictor else "") + ")"

    version = c.planner.suite_version if c.planner.suite_version is not None else c.baseline.suite_version
    lines = [f"{where(c.planner)} vs baseline {where(c.baseline)}; {c.mode} agents"
             + ("" if version is None else f", suites version {version}"),
             f"{'suite':<16} {'n':>4} {p:>{wp}} {b:>{wb}} {'diff':>7}  {'95 % interval':<17} {'win':>4} {'tie':>4} "
             f"{'loss':>4}  {'at-fault':>9}  {'to goal':>11}  {'comfort':>11}  {'plan 2 s [m]':>11}"]
    for g in (*c.suites, c.overall):
        lines.append(
            f"{g.name:<16} {g.scenarios:>4} {g.planner.score:>{wp}.3f} {g.baseline.score:>{wb}.3f} "
            f"{g.difference:>+7.3f}  [{g.low:+.3f}, {g.high:+.3f}] {g.wins:>4} {g.ties:>4} {g.losses:>4}  "
            f"{_pair(g.planner.at_fault_collisions, g.baseline.at_fault_collisions, 'd'):>9}  "
            f"{_pair(g.planner.lane_changes_to_goal, g.baseline.lane_changes_to_goal, '.2f'):>11}  "
            f"{_pair(g.planner.ego_is_comfortable, g.baseline.ego_is_comfortable, '.2f'):>11}  "
            f"{_pair(g.planner.plan_consistency_2s_m, g.baseline.plan_consistency_2s_m, '.2f'):>11}")
    o = c.overall
    lines += [
        f"diff: mean over the paired scenarios of score({p}) - score({b}); 95 % interval: percentile bootstrap over "
        f"scenarios ({c.resamples} resamples, seed {c.seed}); tie: |diff| <= {c.tie_tolerance:g}",
        f"pairs 'A / B' are {p} / {b}: at-fault = runs with an at-fault collision; to goal = lane_changes_to_goal, "
        "comfort = ego_is_comfortable, plan 2 s = executed position 2 s after each plan vs the plan (means of ok runs)",
        f"failed runs (scored 0, kept in the pairs): {p} {o.planner.failed}, {b} {o.baseline.failed}",
    ]
    if c.planner_only or c.baseline_only:
        lines.append(f"unpaired, left out: {len(c.planner_only)} scenarios only {p} ran, {len(c.baseline_only)} "
                     f"only {b} ran")
    lines.append(format_scenes(c))
    return "\n".join(lines)


def _value(v: float | None) -> str:
    return "-" if v is None else f"{v:g}" if float(v).is_integer() else f"{v:.2f}"


def format_scenes(c: Comparison) -> str:
    """The per-scene section of ``compare``'s table: one line per pair that differs, with the differing terms as
    ``term A/B``."""
    p, b = c.planner.planner, c.baseline.planner
    if not c.scenes:
        return f"per scene: no pair differs by more than {c.tie_tolerance:g}"
    width = max(12, *(len(s.scenario_id) for s in c.scenes))
    lines = [f"per scene where they differ (|diff| > {c.tie_tolerance:g}), terms as {p}/{b}:",
             f"  {'scenario':<{width}} {p:>{max(len(p), 6)}} {b:>{max(len(b), 6)}} {'diff':>7}  terms that differ"]
    for s in c.scenes:
        terms = ", ".join(f"{term_header(t)} {_value(x)}/{_value(y)}" for t, (x, y) in s.terms.items())
        lines.append(f"  {s.scenario_id:<{width}} {s.planner_score:>{max(len(p), 6)}.3f} "
                     f"{s.baseline_score:>{max(len(b), 6)}.3f} {s.difference:>+7.3f}  {terms or '-'}")
    return "\n".join(lines)

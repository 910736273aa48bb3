"""The benchmark report: one self-contained HTML page of a benchmark output folder (``interact report``).

The page holds the summary tables (planner x suite, x density, x behaviour) with nuPlan-style columns, one row
per scenario linking to its video, the failures with their tracebacks, the per-stage timing table, and plots
(score per suite per planner; score against lambda and against N where the results hold such sweeps). Plots are
PNGs embedded as base64; videos are copied into a folder next to the page (``<stem>_files/``), linked by
relative paths, so page and folder move together and nothing is fetched from the network. The page's only
script writes each video's duration under it once the browser has read it.

Inputs (``interact.bench.runner``'s layout): ``results.parquet`` (required), ``config.json`` (optional: the
planners' configs for the sweeps, versions and hardware), videos at ``videos/<planner>/<scenario>.{mp4,gif}``
(``interact render``'s default place) and run logs under ``logs/`` (to render missing videos on request).
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import shutil
from collections.abc import Iterable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from interact.bench.runner import OK, read_results, summarize
from interact.sim.log import RunLog
from interact.viz.draw import anchor_colours
from interact.viz.names import term_header, term_legend
from interact.viz.runs import RunLookupError, video_path
from interact.viz.video import FORMATS, VideoConfig, default_format, write_video

COLUMNS = tuple((term_header(col), col) for col in (
    "no_ego_at_fault_collisions", "time_to_collision_within_bound", "drivable_area_compliance",
    "driving_direction_compliance", "ego_is_making_progress", "ego_progress_along_expert_route", "ego_is_comfortable",
    "speed_limit_compliance", "lane_changes_to_goal"))
"""(header, results column) of the metric columns: the CLI's short names (``interact.viz.names``), each header
carrying the full name as its tooltip; Score follows them."""
SWEEPS = (("lambda", "cem.trust_region_weight", "trust-region weight λ"), ("N", "anchors.num_anchors", "anchors N"))
"""(name, config key, axis label) of the sweeps plotted when planners differing only in that key are present."""

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:24px auto;max-width:1280px;color:#222;
padding:0 16px}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.8em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;font-size:13px;margin:8px 0}
th,td{border:1px solid #d0d0d0;padding:3px 7px;text-align:right}th{background:#f2f4f7}
td.l,th.l{text-align:left}td.l:first-child{white-space:nowrap}tr.failed td{background:#fdecea}
pre{background:#f7f7f7;border:1px solid #ddd;padding:8px;font-size:12px;overflow-x:auto}
img.plot{max-width:100%;border:1px solid #eee}.note{color:#555;font-size:13px}
video{max-width:100%;border:1px solid #ccc}
div.wide{display:inline-block;overflow:auto;max-width:100%;max-height:75vh;border:1px solid #e4e4e4;
margin:8px 0}div.wide table{margin:0}td.l,th{white-space:nowrap}
div.wide thead th{position:sticky;top:0;z-index:1}
"""
_SCRIPT = """
document.querySelectorAll('video').forEach(function (v) {
  function show() {
    var out = document.getElementById(v.id + '-duration');
    if (out) { out.textContent = 'duration ' + v.duration.toFixed(1) + ' s'; out.dataset.duration = v.duration; }
  }
  if (v.readyState >= 1) { show(); } else { v.addEventListener('loadedmetadata', show); }
});
"""


def _esc(value: Any) -> str:
    return html.escape(str(value))


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "–"
    if isinstance(value, (float, np.floating)):
        return f"{value:.3f}"
    return _esc(value)


def _png(fig: Figure) -> str:
    """An ``<img>`` with the figure as an embedded PNG."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img class="plot" alt="{_esc(fig.get_label())}" src="data:image/png;base64,{data}">'


# ---------------------------------------------------------------------------------------------- tables
def _table(header: list[str], rows: Iterable[list[str]], left: int = 1, row_classes: Iterable[str] = ()) -> str:
    """An HTML table; the first ``left`` columns are left-aligned (names), cells are HTML already."""
    classes = list(row_classes)
    full = {term_header(col): col for _, col in COLUMNS}
    tips = [f' title="{full[h]}"' if h in full else "" for h in header]
    head = "".join(f'<th class="l"{t}>{h}</th>' if i < left else f"<th{t}>{h}</th>"
                   for i, (h, t) in enumerate(zip(header, tips, strict=True)))
    body = []
    for r, cells in enumerate(rows):
        cls = f' class="{classes[r]}"' if r < len(classes) and classes[r] else ""
        body.append(f"<tr{cls}>" + "".join(f'<td class="l">{c}</td>' if i < left else f"<td>{c}</td>"
                                           for i, c in enumerate(cells)) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _summary_table(summary: dict[str, Any], group: str | None) -> str:
    """Planner x ``group`` (suite / density / behaviour; None: overall): runs, failed, mean terms, score."""
    header = ["Planner"] + ([group.capitalize()] if group else []) + ["Runs", "Failed"] + [h for h, _ in COLUMNS] + \
        ["Score"]
    rows = []
    for planner, doc in summary["planners"].items():
        subs = doc[f"by_{group}"].items() if group else [(None, doc)]
        for value, sub in subs:
            cells = [_esc(planner)] + ([_esc(value)] if group else []) + [str(sub["scenarios"]), str(sub["failed"])]
            cells += [_fmt(sub["terms"].get(col)) for _, col in COLUMNS] + [f"<b>{sub['score']:.3f}</b>"]
            rows.append(cells)
    return f'<div class="wide">{_table(header, rows, left=2 if group else 1)}</div>'


def _scenario_table(rows: list[dict[str, Any]], videos: dict[tuple[str, str], str]) -> str:
    """One row per run (failed ones shaded) with its terms, score and a link to its video; the agents' ``mode``
    (reactive / non-reactive) where the results have one."""
    modes = any(r.get("mode") is not None for r in rows)
    header = ["Scenario", "Planner", "Suite", "Density", "Behaviour"] + (["Mode"] if modes else []) + \
        ["Seed", "Status"] + [h for h, _ in COLUMNS] + ["Score", "Video"]
    cells, classes = [], []
    for r in rows:
        link = videos.get((r["planner"], r["scenario_id"]))
        video = f'<a href="{_esc(link)}">{_esc(Path(link).suffix.lstrip("."))}</a>' if link else "–"
        names = [r["scenario_id"], r["planner"], r["suite"], r["density"], r["behaviour"]] + \
            ([r.get("mode", "")] if modes else [])
        cells.append([_esc(v) for v in names] + [_esc(r["seed"]), _esc(r["status"])]
                     + [_fmt(r.get(col)) for _, col in COLUMNS] + [f"{r['score']:.3f}", video])
        classes.append("" if r["status"] == OK else "failed")
    return _table(header, cells, left=len(names), row_classes=classes)


def _stages(rows: list[dict[str, Any]]) -> list[str]:
    """The timing stages in the rows (``timing_<stage>_p50_ms``), in order of first appearance."""
    return list(dict.fromkeys(k[len("timing_"):-len("_p50_ms")] for r in rows for k in r
                              if k.startswith("timing_") and k.endswith("_p50_ms")))


def timing_table_rows(rows: list[dict[str, Any]]) -> list[tuple[str, str, int, float, float, float]]:
    """Per planner and stage (and the simulation overhead as stage ``simulation overhead``): (planner, stage,
    scenarios, p50, p95, max) [ms]: the median over scenarios of each scenario's per-step p50 and p95, and the
    largest step time of all."""
    out = []
    for planner in dict.fromkeys(r["planner"] for r in rows):
        mine = [r for r in rows if r["planner"] == planner and r["status"] == OK]
        for stage, prefix in [*((s, f"timing_{s}") for s in _stages(mine)), ("simulation overhead", "overhead")]:
            have = [r for r in mine if r.get(f"{prefix}_p50_ms") is not None]
            if have:
                out.append((planner, stage, len(have), float(np.median([r[f"{prefix}_p50_ms"] for r in have])),
                            float(np.median([r[f"{prefix}_p95_ms"] for r in have])),
                            float(max(r[f"{prefix}_max_ms"] for r in have))))
    return out


def _timing_table(rows: list[dict[str, Any]]) -> str:
    table = [[_esc(p), _esc(s), str(n), f"{a:.1f}", f"{b:.1f}", f"{c:.1f}"] for p, s, n, a, b, c in
             timing_table_rows(rows)]
    return _table(["Planner", "Stage", "Scenarios", "p50 [ms]", "p95 [ms]", "max [ms]"], table, left=2)


# ---------------------------------------------------------------------------------------------- plots
def _score_plot(summary: dict[str, Any]) -> Figure:
    """Grouped bars: mean score per suite (failures count 0), one bar per planner."""
    planners = list(summary["planners"])
    suites = list(dict.fromkeys(s for doc in summary["planners"].values() for s in doc["by_suite"]))
    fig = Figure(figsize=(max(5.0, 1.2 + 1.1 * len(suites) * max(len(planners), 1) * 0.6), 3.4), dpi=100,
                 layout="constrained", label="score per suite per planner")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    width = 0.8 / max(len(planners), 1)
    for i, (planner, colour) in enumerate(zip(planners, anchor_colours(len(planners)), strict=True)):
        by = summary["planners"][planner]["by_suite"]
        x = np.arange(len(suites)) + (i - (len(planners) - 1) / 2) * width
        scores = [by[s]["score"] if s in by else np.nan for s in suites]
        bars = ax.bar(x, scores, width * 0.95, color=colour, label=planner)
        ax.bar_label(bars, fmt="%.2f", fontsize=8)
    ax.set_xticks(np.arange(len(suites)), suites)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("score (mean, failed = 0)")
    ax.set_title("Score per suite", fontsize=10, loc="left")
    ax.legend(fontsize=8, loc="lower right")
    return fig


def _flatten(doc: Any, prefix: str = "") -> dict[str, str]:
    """Dotted keys -> JSON text of the leaves of a nested config dict."""
    if isinstance(doc, dict):
        out: dict[str, str] = {}
        for k, v in doc.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: json.dumps(doc, sort_keys=True)}


def sweeps(config: dict[str, Any], summary: dict[str, Any]) -> dict[str, list[tuple[float, float, str]]]:
    """Per sweep name (``SWEEPS``): (value, mean score, planner) of the planners whose configs differ only in that
    key, sorted by value; only sweeps with at least two values. ``config`` is ``config.json``."""
    flat = {name: _flatten(doc.get("config")) for name, doc in config.get("planners", {}).items()
            if isinstance(doc, dict) and isinstance(doc.get("config"), dict) and name in summary["planners"]}
    out = {}
    for name, key, _ in SWEEPS:
        groups: dict[str, list[tuple[float, float, str]]] = {}
        for planner, f in flat.items():
            if key in f:
                rest = json.dumps({k: v for k, v in f.items() if k != key and not k.endswith(".seed")}, sort_keys=True)
                groups.setdefault(rest, []).append((float(json.loads(f[key])), summary["planners"][planner]["score"],
                                                    planner))
        best = max(groups.values(), key=lambda g: len({v for v, _, _ in g}), default=[])
        if len({v for v, _, _ in best}) >= 2:
            out[name] = sorted(best)
    return out


def _sweep_plot(name: str, points: list[tuple[float, float, str]]) -> Figure:
    label = next(lbl for n, _, lbl in SWEEPS if n == name)
    fig = Figure(figsize=(5.0, 3.2), dpi=100, layout="constrained", label=f"score against {label}")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot([p[0] for p in points], [p[1] for p in points], "o-", color="#1f77b4")
    for value, score, planner in points:
        ax.annotate(planner, (value, score), xytext=(4, 4), textcoords="offset points", fontsize=7)
    ax.set_xlabel(label)
    ax.set_ylabel("score (mean, failed = 0)")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"{name} sweep", fontsize=10, loc="left")
    return fig


# ---------------------------------------------------------------------------------------------- page
def _collect_videos(results: Path, rows: list[dict[str, Any]], assets: Path, render: int,
                    video_format: str, progress: bool = False) -> dict[tuple[str, str], str]:
    """(planner, scenario) -> link relative to the page of its video, copied into ``assets``; renders up to
    ``render`` missing ones (ok rows in table order, -1: all) from their run logs first, with the run's score in
    the outcome, and a progress bar on stderr with ``progress``."""
    from tqdm import tqdm

    def found(key: tuple[str, str]) -> Path | None:
        return next((video_path(results, *key, fmt) for fmt in FORMATS if video_path(results, *key, fmt).is_file()),
                    None)

    ok = [r for r in rows if r["status"] == OK]
    missing = [r for r in ok if found((r["planner"], r["scenario_id"])) is None]
    todo = missing if render < 0 else missing[:render]
    for r in tqdm(todo, desc="report videos", unit="video", disable=not progress or not todo):
        key = (r["planner"], r["scenario_id"])
        write_video(RunLog.load(results / "logs" / key[0] / key[1]), video_path(results, *key, video_format),
                    video_format, VideoConfig(), score=r["score"], progress=progress)
    links = {}
    for r in ok:
        key = (r["planner"], r["scenario_id"])
        source = found(key)
        if source is not None:
            target = assets / "videos" / key[0] / source.name
            target.parent.mkdir(parents=True, exist_ok=True)
            if target.resolve() != source.resolve():
                shutil.copyfile(source, target)
            links[key] = f"{assets.name}/videos/{key[0]}/{source.name}"
    return links


def build_report(results_dir: str | os.PathLike, out: str | os.PathLike | None = None, videos: int = 0,
                 video_format: str | None = None, progress: bool = False) -> Path:
    """Write the report of the benchmark folder ``results_dir`` to ``out`` (default ``results_dir/report.html``)
    and its videos to ``<stem>_files/`` next to it; return the page's path. ``videos``: how many missing videos to
    render from the run logs first (-1: all), as ``video_format`` (default: ``video.default_format()``), with
    progress bars on stderr when ``progress``. The page names the side folder. Raises ``RunLookupError`` when the
    folder or its ``results.parquet`` is missing."""
    results = Path(results_dir)
    if not results.is_dir():
        raise RunLookupError(f"results directory {results} does not exist")
    if not (results / "results.parquet").is_file():
        raise RunLookupError(f"{results} has no results.parquet (not an `interact bench` or `interact demo` output)")
    rows = read_results(results / "results.parquet")
    if not rows:
        raise RunLookupError(f"{results / 'results.parquet'} holds no rows")
    try:
        config = json.loads((results / "config.json").read_text())
    except (OSError, ValueError):
        config = {}
    summary = summarize(rows)
    page = Path(out) if out is not None else results / "report.html"
    page.parent.mkdir(parents=True, exist_ok=True)
    assets = page.with_name(f"{page.stem}_files")
    links = _collect_videos(results, rows, assets, videos, video_format or default_format(), progress)

    parts = [f"<h1>INTERACT benchmark report</h1><p class=\"note\">{_esc(results)} · "
             f"{len(rows)} runs · {sum(r['status'] != OK for r in rows)} failed · written "
             f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC</p>"]
    if links:
        parts.append(f'<p class="note">The videos are files beside this page, in <code>{_esc(assets.name)}/</code>: '
                     "move or copy the page together with that folder (plots are embedded in the page).</p>")
    legend = _esc(term_legend([col for _, col in COLUMNS]))
    parts.append("<h2>Summary</h2><p class=\"note\">Means over the scenarios; a failed scenario scores 0 and its "
                 f"terms are left out of the term means. {legend} Hover a header for the results column's full "
                 "name.</p>")
    parts.append(_summary_table(summary, None))
    for group in ("suite", "density", "behaviour"):
        parts.append(f"<h3>Per {group}</h3>" + _summary_table(summary, group))
    parts.append("<h2>Plots</h2>" + _png(_score_plot(summary)))
    for name, points in sweeps(config, summary).items():
        parts.append(_png(_sweep_plot(name, points)))
    if links:
        # A video element where there is an MP4 (GIFs are only linked from their rows, or shown as an image).
        (planner, scenario), link = next(((k, v) for k, v in links.items() if v.endswith(".mp4")),
                                         next(iter(links.items())))
        mime = "video/mp4" if link.endswith(".mp4") else None
        player = (f'<video id="video-0" controls muted preload="metadata" width="960"><source src="{_esc(link)}" '
                  f'type="{mime}"></video><p class="note" id="video-0-duration"></p>' if mime else
                  f'<img class="plot" alt="video of {_esc(scenario)}" src="{_esc(link)}">')
        parts.append(f"<h2>Closed-loop video</h2><p class=\"note\">{_esc(scenario)} · {_esc(planner)} "
                     f"(every scenario's video is linked in its row below)</p>{player}")
    parts.append(f'<h2>Scenarios</h2><div class="wide">{_scenario_table(rows, links)}</div>')
    if not links:
        parts.append('<p class="note">No videos: make one with <code>interact render RESULTS_DIR --scenario ID</code> '
                     "or pass <code>--videos N</code> to <code>interact report</code>.</p>")
    failures = summary["failures"]
    parts.append(f"<h2>Failures ({len(failures)})</h2>")
    parts += [f"<h3>{_esc(f['planner'])} on {_esc(f['scenario_id'])}</h3><pre>{_esc(f['error'])}</pre>"
              for f in failures] or ["<p>None.</p>"]
    parts.append("<h2>Timing</h2><p class=\"note\">Per planning step: the median over scenarios of each scenario's "
                 "p50 and p95, and the largest step of all; <i>wall</i> is the whole <code>plan</code> call, "
                 "<i>simulation overhead</i> the SUMO step, scene building and tracking.</p>" + _timing_table(rows))
    if config:
        env = {k: config.get(k) for k in ("interact_version", "suites", "suite_version", "predictor", "workers",
                                          "versions", "hardware")}
        parts.append(f"<h2>Configuration</h2><pre>{_esc(json.dumps(env, indent=1))}</pre>")
    doc = (f"<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>INTERACT report</title>"
           f"<style>{_CSS}</style></head><body>{''.join(parts)}<script>{_SCRIPT}</script></body></html>\n")
    page.write_text(doc, encoding="utf-8")
    return page


def write_demo_outputs(results_dir: str | os.PathLike, progress: bool = False) -> tuple[Path, Path | None]:
    """What ``interact demo`` ends with: the video (``default_format()``) of INTERACT's best-scoring scenario (its
    first, among equals) at ``interact render``'s default place, then the report (``build_report``), with progress
    bars on stderr when ``progress``. Returns (page, video or None when INTERACT has no finished run)."""
    results = Path(results_dir)
    rows = [r for r in read_results(results / "results.parquet") if r["status"] == OK and r["planner"] == "interact"]
    video = None
    if rows:
        best = max(rows, key=lambda r: r["score"])  # max keeps the first of equals
        fmt = default_format()
        video = video_path(results, "interact", best["scenario_id"], fmt)
        write_video(RunLog.load(results / "logs" / "interact" / best["scenario_id"]), video, fmt,
                    score=best["score"], progress=progress)
    return build_report(results, progress=progress), video

"""Held-out evaluation of predictors (``interact predict-eval``): accuracy, realism and the conditioning effect.

Situations come from the validation shards of ``interact datagen`` (``TrafficLog``): every ``stride`` steps from
``HISTORY`` (2 s of history) on, where 5 s of future are recorded, the scene is rebuilt at that step exactly as the
planner sees it (map from the scenario's SUMO network, the ego's rear-axle state, 2 s of agent history) and each
predictor is queried through the ``Predictor`` protocol, conditioned on the ego's logged future.

Reported per predictor, over agents within ``radius`` of the ego that are valid at the current step:

* ``ade_5s`` / ``fde_5s``: mean / final displacement [m] over the 50 future steps of one sample, and
  ``min_ade_5s`` / ``min_fde_5s``, the minimum over ``samples`` samples (the same sample for a deterministic
  predictor); only recorded steps count.
* ``collision_rate``: share of agents whose predicted box overlaps another predicted agent's box at some future
  step while the two did not overlap at the current step.
* Conditioning effect on cut-ins: situations where the logged ego, in a neighbouring lane ahead of a follower,
  ends up in the follower's lane ahead of it within ``CUT_IN_WINDOW`` steps. The follower's predicted mean
  deceleration over that window [m/s^2] when the predictor is conditioned on the logged ego and on a
  stay-in-lane anchor (constant speed along the current heading; the networks are straight); the effect is the
  difference (positive: followers brake more when the ego cuts in).
* Zero-shot ADE on a recorded Argoverse 2 scene (``av2_ade_5s``), reported, not tuned for.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from interact.core.geometry import box_overlap_depth
from interact.core.roadmap import RoadMap
from interact.core.timing import DT
from interact.core.types import Agents, EgoState, Route, Scene, VehicleParams
from interact.prediction.base import Predictor
from interact.prediction.smart.data import TrafficLog
from interact.sim.network import build_network
from interact.sim.scenarios import scenario_spec
from interact.sim.sumo_map import road_map_from_net

HISTORY = 21
"""History columns of a scene (2 s at DT plus the current step), as in closed loop."""
HORIZON = 50
"""Evaluated future steps (5 s)."""
EVAL_START = 100_000
"""First scenario index of generated held-out sets: far above any training batch, so the seeds never overlap."""
CUT_IN_WINDOW = 30
"""Steps (3 s) within which the ego must have cut in, and over which the follower's deceleration is measured."""


@dataclass(frozen=True)
class Situation:
    """One evaluation query: the scene, the logged ego future (F+1, 7) rear-axle states, the truth of the scene's
    agents ``truth_xy`` (A, F+1, 2) / ``truth_valid`` (A, F+1), and the follower index of a cut-in (or -1)."""

    scene: Scene
    ego_future: np.ndarray
    truth_xy: np.ndarray
    truth_valid: np.ndarray
    follower: int = -1


def _rear_axle_states(log: TrafficLog, col: int, steps: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """Rear-axle states (len(steps), 7) of agent ``col`` from its box centres (speed along the heading)."""
    h = log.heading[steps, col].astype(float)
    d = vehicle.rear_axle_to_center
    speed = np.hypot(log.vx[steps, col], log.vy[steps, col]).astype(float)
    states = np.zeros((len(steps), 7))
    states[:, 0] = log.x[steps, col] - d * np.cos(h)
    states[:, 1] = log.y[steps, col] - d * np.sin(h)
    states[:, 2], states[:, 3] = h, speed
    states[1:, 4] = np.diff(speed) / DT
    return states


def situations(log: TrafficLog, road: RoadMap, stride: int = 20, radius: float = 60.0,
               vehicle: VehicleParams | None = None) -> list[Situation]:
    """The evaluation situations of one log (module docstring), every ``stride`` steps."""
    vehicle = VehicleParams() if vehicle is None else vehicle
    out = []
    e = log.ego
    for t0 in range(HISTORY - 1, log.num_steps - HORIZON, stride):
        if not log.valid[t0 - HISTORY + 1:t0 + HORIZON + 1, e].all():
            continue
        ego_future = _rear_axle_states(log, e, np.arange(t0, t0 + HORIZON + 1), vehicle)
        dist = np.hypot(log.x[t0] - log.x[t0, e], log.y[t0] - log.y[t0, e])
        cols = np.flatnonzero(log.valid[t0] & (dist <= radius) & (np.arange(log.num_agents) != e))
        hist = slice(t0 - HISTORY + 1, t0 + 1)
        fut = slice(t0, t0 + HORIZON + 1)
        valid = log.valid[hist, cols].T
        agents = Agents(tuple(str(c) for c in cols), log.types[cols], log.length[cols].astype(float),
                        log.width[cols].astype(float),
                        *(np.where(valid, getattr(log, k)[hist, cols].T, 0.0).astype(float)
                          for k in ("x", "y", "heading", "vx", "vy")), valid)
        s0 = ego_future[0]
        ego = EgoState(*(float(v) for v in s0[:4]), acceleration=float(s0[4]))
        scene = Scene(road, ego, agents, Route((), None), vehicle, timestep=t0)
        truth_xy = np.stack([log.x[fut, cols].T, log.y[fut, cols].T], axis=-1).astype(float)
        out.append(Situation(scene, ego_future, truth_xy, log.valid[fut, cols].T.copy(),
                             _cut_in_follower(log, t0, cols)))
    return out


def _cut_in_follower(log: TrafficLog, t0: int, cols: np.ndarray) -> int:
    """Index into ``cols`` of the follower the logged ego cuts in front of after ``t0`` (or -1): in the
    follower's frame at t0 the ego is 0..30 m ahead and 2.5..5 m to the side; at some step within
    ``CUT_IN_WINDOW`` it is less than 1 m to the side and still ahead. The closest such follower wins."""
    e = log.ego
    best, best_gap = -1, np.inf
    for i, c in enumerate(cols):
        steps = np.arange(t0, t0 + CUT_IN_WINDOW + 1)
        if not log.valid[steps, c].all():
            continue
        h = log.heading[t0, c]
        dx, dy = log.x[steps, e] - log.x[steps, c], log.y[steps, e] - log.y[steps, c]
        lon = dx * np.cos(h) + dy * np.sin(h)
        lat = -dx * np.sin(h) + dy * np.cos(h)
        if not (0.0 < lon[0] < 30.0 and 2.5 < abs(lat[0]) < 5.0):
            continue
        inside = (np.abs(lat) < 1.0) & (lon > 0.0)
        if inside.any() and lon[0] < best_gap:
            best, best_gap = i, lon[0]
    return best


def stay_in_lane(ego_future: np.ndarray) -> np.ndarray:
    """The stay-in-lane anchor (F+1, 7): the ego keeps its current speed and heading."""
    s0 = ego_future[0]
    t = np.arange(len(ego_future)) * DT
    out = np.repeat(s0[None], len(ego_future), axis=0)
    out[:, 0] = s0[0] + s0[3] * t * np.cos(s0[2])
    out[:, 1] = s0[1] + s0[3] * t * np.sin(s0[2])
    out[:, 4:] = 0.0
    return out


def _collisions(scene: Scene, xy: np.ndarray, heading: np.ndarray) -> tuple[int, int]:
    """(agents in a new predicted collision, agents) for one sample: xy (A, F+1, 2), heading (A, F+1)."""
    a = scene.agents
    if a.num < 2:
        return 0, a.num
    ln, wd = a.length, a.width
    depth = box_overlap_depth(xy[:, None], heading[:, None], ln[:, None, None], wd[:, None, None],
                              xy[None], heading[None], ln[None, :, None], wd[None, :, None])  # (A, A, F+1)
    np.einsum("iit->it", depth)[:] = -1.0
    new = (depth[..., 1:] > 0).any(-1) & ~(depth[..., 0] > 0)
    return int(new.any(1).sum()), a.num


def evaluate(predictor: Predictor, items: list[Situation], samples: int = 6, seed: int = 0,
             progress: bool = True) -> dict:
    """The module docstring's figures of ``predictor`` on ``items``."""
    ade1, fde1, ade_min, fde_min = [], [], [], []
    collided = agents = 0
    cond, stay, logged = [], [], []
    for n, item in enumerate(tqdm(items, desc=getattr(predictor, "name", "predictor"), disable=not progress)):
        rng = np.random.default_rng([seed, n])
        anchors = np.repeat(item.ego_future[None], samples, axis=0)
        pred = predictor.predict(item.scene, anchors, HORIZON, rng)
        xy = np.asarray(pred.xy)[:, :, :HORIZON + 1]  # (S, A, F+1, 2)
        err = np.hypot(*(xy - item.truth_xy[None]).transpose(3, 0, 1, 2))  # (S, A, F+1)
        m = item.truth_valid[None, :, 1:]
        valid_agents = m[0].any(-1)
        if valid_agents.any():
            ade = (np.where(m, err[..., 1:], 0).sum(-1) / np.maximum(m.sum(-1), 1))[:, valid_agents]  # (S, A')
            final = item.truth_valid[:, -1][valid_agents]
            fde = err[:, valid_agents, -1][:, final]
            ade1.extend(ade[0])
            ade_min.extend(ade.min(0))
            fde1.extend(fde[0])
            fde_min.extend(fde.min(0) if fde.size else [])
        c, a = _collisions(item.scene, xy[0], np.asarray(pred.heading)[0, :, :HORIZON + 1])
        collided, agents = collided + c, agents + a
        if item.follower >= 0:
            f = item.follower
            both = np.stack([item.ego_future, stay_in_lane(item.ego_future)])
            p2 = predictor.predict(item.scene, both, HORIZON, np.random.default_rng([seed, n, 1]))
            v = np.hypot(*np.asarray(p2.velocity)[:, f, [0, CUT_IN_WINDOW]].transpose(2, 0, 1))  # (2, 2)
            decel = (v[:, 0] - v[:, 1]) / (CUT_IN_WINDOW * DT)
            cond.append(decel[0])
            stay.append(decel[1])
            sl = item.scene.agents
            v_true = np.hypot(sl.vx[f, -1], sl.vy[f, -1])
            end = item.truth_xy[f, CUT_IN_WINDOW] - item.truth_xy[f, CUT_IN_WINDOW - 1]
            logged.append((v_true - np.hypot(*end) / DT) / (CUT_IN_WINDOW * DT))

    def mean(values):
        return float(np.mean(values)) if len(values) else float("nan")

    return {
        "situations": len(items), "agents": len(ade1), "samples": samples,
        "ade_5s": mean(ade1), "fde_5s": mean(fde1), "min_ade_5s": mean(ade_min), "min_fde_5s": mean(fde_min),
        "collision_rate": collided / max(agents, 1),
        "cut_ins": len(cond),
        "follower_decel_conditioned": mean(cond), "follower_decel_stay_in_lane": mean(stay),
        "conditioning_effect": mean(np.subtract(cond, stay)) if cond else float("nan"),
        "follower_decel_logged": mean(logged),
    }


def road_for(log: TrafficLog, cache: dict, work_dir: str | Path) -> RoadMap:
    """The RoadMap of a datagen log's scenario (its SUMO network rebuilt from the spec; cached per network)."""
    spec = scenario_spec(log.metadata["suite_id"])
    key = spec.network.name
    if key not in cache:
        cache[key] = road_map_from_net(build_network(spec.network, Path(work_dir) / key))
    return cache[key]


def load_situations(data_dir: str | Path, max_logs: int | None = None, stride: int = 20) -> list[Situation]:
    """Situations of the validation shards of a datagen folder (sorted by name, the first ``max_logs``)."""
    files = sorted((Path(data_dir) / "validation").glob("*.npz"))[:max_logs]
    if not files:
        raise FileNotFoundError(f"no validation shards in {Path(data_dir) / 'validation'} (run interact datagen)")
    cache: dict = {}
    items: list[Situation] = []
    with tempfile.TemporaryDirectory(prefix="interact-predict-eval-") as tmp:
        for f in files:
            log = TrafficLog.load(f)
            items.extend(situations(log, road_for(log, cache, tmp), stride))
    return items


def av2_situation(folder: str | Path, radius: float = 60.0) -> Situation | None:
    """The recorded Argoverse 2 scene at its current step (step 49: 5 s of history, 6 s of future) as one
    situation conditioned on the recorded AV; None when the recording lacks the 5 s future."""
    from interact.io.av2 import import_av2

    imported = import_av2(folder)
    scene, rec, ego = imported.scene, imported.recorded, imported.ego
    t0 = scene.timestep
    if ego is None or rec.x.shape[1] < t0 + HORIZON + 1:
        return None
    steps = np.arange(t0, t0 + HORIZON + 1)
    ego_future = np.zeros((len(steps), 7))
    ego_future[:, 0], ego_future[:, 1] = ego.x[steps], ego.y[steps]
    ego_future[:, 2], ego_future[:, 3] = ego.heading[steps], ego.speed[steps]
    a = scene.agents
    index = {v: i for i, v in enumerate(rec.ids)}
    rows = np.array([index[v] for v in a.ids], dtype=np.int64)
    d = np.hypot(a.x[:, -1] - ego.x[t0], a.y[:, -1] - ego.y[t0])
    keep = a.valid[:, -1] & (d <= radius)
    agents = a.select(keep)
    rows = rows[keep]
    truth = np.stack([rec.x[rows][:, steps], rec.y[rows][:, steps]], axis=-1)
    return Situation(Scene(scene.map, scene.ego, agents, scene.route, scene.vehicle, timestep=t0), ego_future,
                     truth, rec.valid[rows][:, steps].copy())


def run_predict_eval(data_dir: str | Path, predictors: dict[str, Predictor], max_logs: int | None = None,
                     samples: int = 6, seed: int = 0, av2_dir: str | Path | None = None) -> dict:
    """``evaluate`` every predictor on the same held-out situations; with ``av2_dir`` also the zero-shot ADE."""
    items = load_situations(data_dir, max_logs)
    report = {"data": str(data_dir), "max_logs": max_logs, "seed": seed, "predictors": {}}
    av2 = []
    if av2_dir is not None and Path(av2_dir).is_dir():
        for folder in sorted(p for p in Path(av2_dir).iterdir() if p.is_dir()):
            item = av2_situation(folder)
            if item is not None:
                av2.append(item)
    for name, predictor in predictors.items():
        doc = evaluate(predictor, items, samples, seed)
        if av2:
            doc["av2_ade_5s"] = evaluate(predictor, av2, 1, seed, progress=False)["ade_5s"]
            doc["av2_scenes"] = len(av2)
        report["predictors"][name] = doc
    return report


def format_report(report: dict) -> str:
    keys = ("ade_5s", "fde_5s", "min_ade_5s", "min_fde_5s", "collision_rate", "conditioning_effect", "av2_ade_5s")
    lines = [f"{'predictor':<14}" + "".join(f"{k:>20}" for k in keys)]
    for name, doc in report["predictors"].items():
        lines.append(f"{name:<14}" + "".join(f"{doc.get(k, float('nan')):20.3f}" for k in keys))
    return "\n".join(lines) + "\n" + json.dumps({n: {"situations": d["situations"], "cut_ins": d["cut_ins"]}
                                                  for n, d in report["predictors"].items()})

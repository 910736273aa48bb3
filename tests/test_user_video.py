"""A closed-loop video tells how the run ended: its last frames carry the outcome (goal, end reason, collisions,
score) that its first frame does not, and a collision is marked where it happened."""

from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from interact.core.dynamics import StateIndex
from interact.planning.cem import CEMConfig
from interact.planning.interact_planner import InteractConfig, InteractPlanner
from interact.viz import RunFrames, VideoConfig, write_video
from interact.viz.bench import crowded_scene, scene_run_log
from interact.viz.video import COLLISION_COLOUR


@pytest.fixture(scope="module")
def run_log():
    scene = crowded_scene(12)
    result = InteractPlanner(InteractConfig(cem=CEMConfig(iterations=4))).plan(scene)
    return scene_run_log(scene, result.trajectory.poses[:41, :2])


def _gif_frames(path) -> tuple[list[np.ndarray], int]:
    """The GIF's frames and its total duration [ms] (Pillow stores a held frame once, with the summed duration)."""
    with Image.open(path) as gif:
        frames, total = [], 0
        for k in range(gif.n_frames):
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB")))
            total += gif.info["duration"]
    return frames, total


def test_first_and_last_frame_differ_in_the_outcome_overlay(run_log, tmp_path):
    path = tmp_path / "run.gif"
    frames = RunFrames(run_log, score=0.5)
    assert frames.outcome_text(0) is None
    text = frames.outcome_text(run_log.num_steps - 1)
    assert text.startswith("END: goal not reached") and "score 0.500" in text and "no collision" in text
    assert write_video(run_log, path, score=0.5) == run_log.num_steps + 20  # the last step held 2 s at 10 fps
    images, duration_ms = _gif_frames(path)
    assert duration_ms == 100 * (run_log.num_steps + 20)
    # The outcome box sits at the top middle of the map, under the caption strip: the region differs between the
    # first and the last frame, and the held frames are all the last.
    top = slice(84, 84 + 60)
    middle = slice(images[0].shape[1] // 4, 3 * images[0].shape[1] // 4)
    first, last = images[0][top, middle].astype(int), images[-1][top, middle].astype(int)
    assert np.abs(first - last).sum(axis=-1).astype(bool).mean() > 0.05


def test_a_collision_is_marked_and_named(run_log):
    """The ego driven into an agent's box from step 10 on: a red cross from then, and the outcome names it."""
    ego = run_log.ego.copy()
    tr = run_log.agents
    k = int(np.flatnonzero(tr.valid[10])[0])
    ego[10:, StateIndex.X] = tr.x[10:, k] - run_log.vehicle.rear_axle_to_center * np.cos(tr.heading[10:, k])
    ego[10:, StateIndex.Y] = tr.y[10:, k] - run_log.vehicle.rear_axle_to_center * np.sin(tr.heading[10:, k])
    ego[10:, StateIndex.HEADING] = tr.heading[10:, k]
    crashed = replace(run_log, ego=ego)
    frames = RunFrames(crashed, VideoConfig(hold_s=0.0))
    assert frames.outcome.collisions and frames.outcome.collisions[0][0] == 10
    assert f"collision with {tr.ids[k]}" in frames.outcome_text(crashed.num_steps - 1)
    frames.draw(crashed.num_steps - 1)
    crosses = [line for line in frames.ax.lines if line.get_marker() == "X"]
    assert crosses and crosses[0].get_color() == COLLISION_COLOUR
    frames.draw(5)
    assert not [line for line in frames.ax.lines if line.get_marker() == "X"]

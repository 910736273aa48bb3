"""Bird's-eye view of a plan and closed-loop videos: real PNG / MP4 / GIF files, headless, no pyplot, no SUMO."""

import json
import struct
import subprocess
import sys

import numpy as np
import pytest

from interact.cli import main
from interact.planning.cem import CEMConfig
from interact.planning.interact_planner import InteractConfig, InteractPlanner
from interact.planning.pdm_closed import PDMClosedPlanner
from interact.scenes.synthetic import load_reference_scene
from interact.sim.log import RunLog
from interact.viz import RunFrames, VideoConfig, render_plan, write_video
from interact.viz.bench import crowded_scene, scene_run_log

FAST = InteractConfig(cem=CEMConfig(iterations=4))
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class _BrokenPredictor:
    name = "broken"

    def predict(self, scene, anchors, horizon, rng):
        raise RuntimeError("predictor exploded")


@pytest.fixture(scope="module")
def reference():
    return load_reference_scene()


@pytest.fixture(scope="module")
def run_log():
    """A run log of 21 steps with 12 agents and a plan per step, built without SUMO."""
    scene = crowded_scene(12)
    result = InteractPlanner(FAST).plan(scene)
    return scene_run_log(scene, result.trajectory.poses[:41, :2])


def _check_png(path, fig):
    """A valid PNG of the figure's pixel size that is not blank (the map, boxes and plans add colours)."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    width, height = struct.unpack(">II", data[16:24])  # IHDR follows the signature
    assert (width, height) == tuple(int(round(v)) for v in fig.get_size_inches() * fig.dpi)
    assert 800 <= width <= 2000 and 300 <= height <= 2000
    pixels = np.asarray(fig.canvas.buffer_rgba())[..., :3].reshape(-1, 3)
    assert len(np.unique(pixels, axis=0)) >= 20
    return width, height


def _key_texts(fig):
    """The anchor table's rows (figure texts) and the labels of the style key pasted as an image."""
    from interact.viz import bev

    pasted = [np.asarray(i.get_array()) for i in fig.images]
    styles = [label for (_, labels), image in bev._STYLE_KEYS.items() if any(np.array_equal(image, p) for p in pasted)
              for label in labels]
    return [t.get_text() for t in fig.texts] + styles


def test_interact_plan_renders(reference, tmp_path):
    result = InteractPlanner(FAST).plan(reference)
    path = tmp_path / "interact.png"
    fig = render_plan(reference, result, path, title="interact")
    _check_png(path, fig)
    # The anchor table names every anchor with its score and marks the selected one.
    rows = [t for t in _key_texts(fig) if "total" in t]
    assert len(rows) == len(result.refined)
    assert rows[result.selected].startswith("*")
    assert "timings" in fig.axes[0].get_title(loc="left")
    # Every refined plan has its score written at its end on the map.
    labels = {t.get_text() for t in fig.axes[0].texts}
    for k, score in enumerate(result.scores["total"]):
        assert f"#{k} {score:.2f}" in labels
    assert "CEM elites" in _key_texts(fig)


def test_planner_keeps_final_cem_samples_and_elites(reference):
    cfg = InteractConfig(cem=CEMConfig(iterations=3, population=10, elites=4))
    result = InteractPlanner(cfg).plan(reference)
    samples, elites = result.extras["cem_samples_xy"], result.extras["cem_elite_mask"]
    k = len(result.refined)
    assert samples.shape == (k, 10, 41, 2) and samples.dtype == np.float32
    assert elites.shape == (k, 10) and elites.dtype == bool and np.all(elites.sum(axis=1) == 4)
    # Samples start at the ego's box centre: they are drawn as the same kind of path as the plans.
    centre = reference.ego.center_xy(reference.vehicle)
    assert np.allclose(samples[:, :, 0], centre, atol=1e-3)
    no_refinement = InteractPlanner(InteractConfig(use_refinement=False)).plan(reference)
    assert no_refinement.extras["cem_samples_xy"] is None


def test_scene_without_plan_renders_and_size_is_deterministic(reference, tmp_path):
    first = render_plan(reference, None, tmp_path / "scene.png")
    size = _check_png(tmp_path / "scene.png", first)
    second = render_plan(reference, None, tmp_path / "again.png")
    assert _check_png(tmp_path / "again.png", second) == size
    assert (tmp_path / "scene.png").read_bytes() == (tmp_path / "again.png").read_bytes()
    assert "no plan" in first.axes[0].get_title(loc="left")
    # One id label per agent in view, each on its agent's box (behind its centre, clear of the dark nose).
    ax = first.axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    xy = reference.agents.current_xy()
    inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    labels = next(c for c in ax.collections if c.get_gid() == "agent-ids")
    offsets = np.asarray(labels.get_offsets())
    assert len(labels.get_paths()) == inside.sum() == len(offsets)
    gap = np.hypot(*(offsets - xy[inside]).T)
    assert np.all(gap < 0.5 * reference.agents.length[inside])


def test_pdm_closed_plan_renders(reference, tmp_path):
    result = PDMClosedPlanner().plan(reference)
    assert result.predictions.num_anchors == 1 and len(result.refined) == 15
    path = tmp_path / "pdm.png"
    _check_png(path, render_plan(reference, result, path, title="pdm-closed"))


def test_fallback_plan_renders(reference, tmp_path):
    result = InteractPlanner(FAST, predictor=_BrokenPredictor()).plan(reference)
    assert result.fell_back
    path = tmp_path / "fallback.png"
    fig = render_plan(reference, result, path)
    _check_png(path, fig)
    assert "FELL BACK" in fig.axes[0].get_title(loc="left")


def test_rendering_never_imports_pyplot():
    # A fresh interpreter: importing and rendering must never pull in pyplot (GUI backends, global state).
    code = (
        "import sys; from interact.viz import render_plan; from interact.scenes.synthetic import load_reference_scene;"
        "from interact.planning.pdm_closed import PDMClosedPlanner; s = load_reference_scene();"
        "render_plan(s, PDMClosedPlanner().plan(s), show_predictions=False);"
        "assert 'matplotlib.pyplot' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# ---------------------------------------------------------------------------------------------- videos
def test_frames_have_one_size_and_show_the_step(run_log):
    frames = RunFrames(run_log, VideoConfig(width_px=640, height_px=360))
    images = [frames.frame(t) for t in (0, 10, run_log.num_steps - 1)]
    # The map's height is what the road band needs (a six-lane road: less than the most allowed), the same in every
    # frame; the caption strip below it shows the time.
    assert 200 <= frames.height_px <= 360 and frames.height_px % 2 == 0
    assert all(im.shape == (frames.height_px, 640, 3) and im.dtype == np.uint8 for im in images)
    assert all(len(np.unique(im.reshape(-1, 3), axis=0)) >= 20 for im in images)
    assert not np.array_equal(images[0], images[1])
    caption = frames.fig.texts[-1].get_text()
    assert f"t = {(run_log.num_steps - 1) * run_log.dt:5.1f} s" in caption and "m/s" in caption


def test_the_road_fills_the_frame(run_log):
    """Framed on the action: the road band covers most of the map area (a fixed 90 m x 50 m view left ~60 % of a
    highway frame blank)."""
    frames = RunFrames(run_log)
    frames.draw(0)
    (y0, y1) = frames.ax.get_ylim()
    road = np.concatenate([p for p in run_log.map.drivable_polygons])
    covered = (min(road[:, 1].max(), y1) - max(road[:, 1].min(), y0)) / (y1 - y0)
    assert covered > 0.6


def test_mp4_has_one_frame_per_step_and_holds_the_outcome(run_log, tmp_path):
    import imageio.v2 as imageio

    path = tmp_path / "run.mp4"
    held = 20  # VideoConfig.hold_s 2 s at 10 fps
    assert write_video(run_log, path) == run_log.num_steps + held
    with imageio.get_reader(path, format="FFMPEG") as reader:
        assert reader.count_frames() == run_log.num_steps + held
        height, width, _ = reader.get_data(0).shape
        assert width == 960 and height <= 540


def test_gif_with_stride(run_log, tmp_path):
    from PIL import Image

    path = tmp_path / "run.gif"
    config = VideoConfig(stride=3, width_px=480, height_px=270, hold_s=0.0)
    expected = len(range(0, run_log.num_steps - 1, 3)) + 1  # every third step, ending on the last
    assert write_video(run_log, path, config=config) == expected
    with Image.open(path) as gif:
        assert gif.n_frames == expected and gif.size == (480, RunFrames(run_log, config).height_px)


def test_plans_survive_the_log_file_and_version_1_logs_still_render(run_log, tmp_path):
    loaded = RunLog.load(run_log.save(tmp_path / "v2"))
    assert loaded.plan_xy.dtype == np.float32
    np.testing.assert_array_equal(loaded.plan_xy, run_log.plan_xy.astype(np.float32))
    # A version-1 file (before plans were logged): same arrays minus plan_xy.
    old = RunLog(run_log.map, run_log.route, run_log.ego, run_log.agents, run_log.expert, run_log.vehicle, "old")
    path = old.save(tmp_path / "v1")
    doc = json.loads(path.read_text())
    path.write_text(json.dumps({**doc, "version": 1}))
    v1 = RunLog.load(path)
    assert v1.plan_xy is None
    assert write_video(v1, tmp_path / "v1.gif", config=VideoConfig(stride=10, hold_s=0.0)) == 3


def _results_dir(tmp_path, log):
    root = tmp_path / "bench"
    log.save(root / "logs" / "interact" / "s1")
    return root


def test_cli_render_writes_the_video_where_the_report_looks(run_log, tmp_path, capsys):
    root = _results_dir(tmp_path, run_log)
    assert main(["render", str(root), "--scenario", "s1", "--format", "gif", "--stride", "5"]) == 0
    assert (root / "videos" / "interact" / "s1.gif").is_file()
    assert "25 frames" in capsys.readouterr().out  # steps 0, 5, 10, 15, 20, then 20 held for 2 s


@pytest.mark.parametrize("args, message", [
    (["/nonexistent/run"], "does not exist"),
    (["{root}", "--scenario", "nope"], "no run log for scenario 'nope'"),
    (["{root}", "--scenario", "s1", "--planner", "pdm-closed"], "planner 'pdm-closed' has no run log"),
    (["{root}"], "name a scenario"),
    (["{root}", "--scenario", "s1", "-o", "{root}/x.avi"], "unknown video format 'avi'"),
    ([], "name RUN_DIR"),
])
def test_cli_render_bad_input_is_one_clear_error(run_log, tmp_path, capsys, args, message):
    root = _results_dir(tmp_path, run_log)
    assert main(["render", *(a.format(root=root) for a in args)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err


def test_cli_render_corrupt_log(run_log, tmp_path, capsys):
    root = _results_dir(tmp_path, run_log)
    (root / "logs" / "interact" / "s1" / "run.npz").write_bytes(b"not an archive")
    assert main(["render", str(root), "--scenario", "s1"]) == 2
    assert "error: invalid run log" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- what a view explains
def _pixel_boxes(ax, corners):
    px = [ax.transData.transform(c) for c in corners]
    return [(p.min(axis=0), p.max(axis=0)) for p in px]


def test_view_has_coordinates_and_scores_sit_off_the_vehicles(reference):
    from matplotlib.text import Text

    from interact.core.geometry import box_corners

    result = InteractPlanner(FAST).plan(reference)
    fig = render_plan(reference, result)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]" and len(ax.get_xticks()) >= 3
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    a = reference.agents
    boxes = _pixel_boxes(ax, box_corners(a.current_xy(), a.heading[:, -1], a.length, a.width))
    labels = [t for t in ax.texts if t.get_text().startswith("#")]
    assert len(labels) == len(result.refined)
    for label in labels:
        ext = Text.get_window_extent(label, renderer)  # the text itself, not its leader line to the plan's end
        for lo, hi in boxes:
            overlap_w = min(ext.x1, hi[0]) - max(ext.x0, lo[0])
            overlap_h = min(ext.y1, hi[1]) - max(ext.y0, lo[1])
            assert overlap_w <= 1.0 or overlap_h <= 1.0, f"{label.get_text()} covers a vehicle"


def test_view_is_framed_on_the_ego_and_its_plans(reference):
    """The view holds the plans and the agents near them, not the whole 60 m window of road."""
    result = InteractPlanner(FAST).plan(reference)
    ax = render_plan(reference, result).axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    ends = result.refined[:, -1, :2]
    assert np.all((ends[:, 0] > x0) & (ends[:, 0] < x1) & (ends[:, 1] > y0) & (ends[:, 1] < y1))
    assert y1 - y0 < 0.5 * (x1 - x0)  # a three-lane road stays a strip


def test_pdm_closed_key_names_proposals(reference):
    fig = render_plan(reference, PDMClosedPlanner().plan(reference), planner="pdm-closed")
    texts = _key_texts(fig)
    assert any(t.startswith("PDM-Closed's proposals") for t in texts)
    assert "proposal (#k score at its end)" in texts and not any("refined plan" in t for t in texts)
    assert not any("anchor" in t for t in texts)

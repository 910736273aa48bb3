"""Bird's-eye view of a plan: a real PNG for INTERACT, PDM-Closed and a fallback plan, headless, no pyplot."""

import struct
import subprocess
import sys

import numpy as np
import pytest

from interact.planning.cem import CEMConfig
from interact.planning.interact_planner import InteractConfig, InteractPlanner
from interact.planning.pdm_closed import PDMClosedPlanner
from interact.scenes.synthetic import load_reference_scene
from interact.viz import render_plan

FAST = InteractConfig(cem=CEMConfig(iterations=4))
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class _BrokenPredictor:
    name = "broken"

    def predict(self, scene, anchors, horizon, rng):
        raise RuntimeError("predictor exploded")


@pytest.fixture(scope="module")
def reference():
    return load_reference_scene()


def _check_png(path, fig):
    """A valid PNG of the figure's pixel size that is not blank (the map, boxes and plans add colours)."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    width, height = struct.unpack(">II", data[16:24])  # IHDR follows the signature
    assert (width, height) == tuple(int(round(v)) for v in fig.get_size_inches() * fig.dpi)
    assert 800 <= width <= 2000 and 300 <= height <= 2000
    pixels = np.asarray(fig.canvas.buffer_rgba())[..., :3].reshape(-1, 3)
    assert len(np.unique(pixels, axis=0)) >= 20


def test_interact_plan_renders(reference, tmp_path):
    result = InteractPlanner(FAST).plan(reference)
    path = tmp_path / "interact.png"
    fig = render_plan(reference, result, path, title="interact")
    _check_png(path, fig)
    # The anchor table names every anchor with its score and marks the selected one.
    texts = [t.get_text() for legend in fig.axes[1].get_children() if hasattr(legend, "get_texts")
             for t in legend.get_texts()]
    rows = [t for t in texts if "total" in t]
    assert len(rows) == len(result.refined)
    assert rows[result.selected].startswith("*")
    assert "timings" in fig.axes[0].get_title(loc="left")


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

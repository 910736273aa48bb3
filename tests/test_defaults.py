"""The default configuration is the paper's (Sec. III, IV-B), and every field says where it comes from."""

import dataclasses

from interact.core.control import LQRConfig
from interact.planning.anchors import AnchorConfig
from interact.planning.cem import CEMConfig
from interact.planning.interact_planner import InteractConfig
from interact.planning.pdm_closed import PDMClosedConfig
from interact.planning.score import ScoreConfig


def test_paper_values():
    cfg = InteractConfig()
    assert cfg.anchors.num_anchors == 5 and cfg.anchors.horizon == 40 and len(cfg.anchors.speed_fractions) == 5
    cem = cfg.cem
    assert (cem.iterations, cem.population, cem.elites) == (10, 24, 6)
    assert cem.rho == 0.15 and cem.beta == 2.0 and cem.trust_region_weight == 0.1
    assert cfg.prediction_horizon == 50  # 10 tokens x 0.5 s
    assert cfg.use_anchors and cfg.use_refinement and cfg.continuous_score
    pdm = PDMClosedConfig()
    assert pdm.speed_limit_fractions == (0.2, 0.4, 0.6, 0.8, 1.0) and pdm.lateral_offsets == (-1.0, 1.0)
    assert pdm.idm_exponent == 10.0
    lqr = LQRConfig()
    assert (lqr.q_longitudinal, lqr.r_longitudinal, lqr.q_lateral, lqr.r_lateral) == (10.0, 1.0, (1.0, 10.0, 0.0), 1.0)
    score = ScoreConfig()
    assert (score.weight_progress, score.weight_ttc, score.weight_comfort, score.weight_speed_limit) == (5, 5, 2, 4)


def _field_docs(cls) -> dict[str, str]:
    """Attribute docstrings (the string literal after each field) from the class source."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = nxt.value.value
    return docs


def test_every_config_field_is_documented():
    for cls in (InteractConfig, AnchorConfig, CEMConfig, ScoreConfig, LQRConfig, PDMClosedConfig):
        docs = _field_docs(cls)
        nested = {"anchors", "cem", "score", "lqr"}  # sub-configs document their own fields
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in docs and f.name not in nested]
        assert not missing, f"{cls.__name__} fields without a docstring: {missing}"

"""The predictor's checkpoint file: weights, configs, vocabulary, training-data manifest and metrics.

``PATH`` (``smart.pt``) is a ``torch.save`` of plain containers only (tensors, dicts, lists, str, numbers; loads
with ``torch.load(weights_only=True)``, no pickled classes):

=============== =================================================================================
key             content
=============== =================================================================================
``format``      ``"interact-smart"``
``version``     ``VERSION``
``tokenizer``   ``TokenizerConfig`` fields (lists for tuples)
``model``       ``ModelConfig`` fields
``vocabulary``  ``{"trajectories": [(N_k, shift+1, 3) float32 per type], "borrowed": [bool per type]}``
``state_dict``  the model's parameters and buffers
``manifest``    ``{"files": [{"name", "sha256"}], "sha256": sha256 of the sorted "name sha256" lines}``
``training``    seed, steps, epochs, wall time, train/window configs
``metrics``     validation loss, top-1 / top-5 accuracy, ...
=============== =================================================================================

Next to it: ``PATH.sha256`` (``sha256sum`` format: hex digest, two spaces, file name) and the model card
``PATH.json`` (the same metadata without weights, plus the digest). ``load_checkpoint`` checks the digest,
the format and version, that the configs are complete and the vocabulary and weights fit them, and raises
``CheckpointError`` naming the file and the mismatch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from interact.core.errors import UserError
from interact.prediction.smart.model import ModelConfig, SmartModel
from interact.prediction.smart.tokenizer import VOCAB_TYPES, MotionVocabulary, TokenizerConfig

FORMAT = "interact-smart"
VERSION = 1

MAX_CONFIG_INT = 65_536
"""Largest integer of a checkpoint's model / tokenizer config: the shipped model's largest is 1024 (vocabulary
size); a config value sizes the model built before its weights are compared, so it must not size it without
bound."""
MAX_PARAMETERS = 50_000_000
"""Largest model a checkpoint's configs may describe (``parameter_bound``; the shipped one has 0.25 M parameters):
refused before the model is built, so a config cannot make the loader allocate without bound."""


class CheckpointError(UserError, ValueError):
    """A predictor checkpoint is missing, corrupt or does not match its configuration."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"invalid SMART checkpoint {self.path}: {problem}")


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def data_manifest(files: list[Path], root: Path) -> dict[str, Any]:
    """Names (relative to ``root``) and sha256 of the training shards, and one digest over all of them."""
    entries = sorted(({"name": str(f.relative_to(root)), "sha256": sha256_file(f)} for f in files),
                     key=lambda e: e["name"])
    lines = "".join(f"{e['name']} {e['sha256']}\n" for e in entries)
    return {"files": entries, "sha256": hashlib.sha256(lines.encode()).hexdigest()}


def _config_dict(cfg) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def _config_from(path: Path, cls, doc: Any):
    names = {f.name for f in dataclasses.fields(cls)}
    if not isinstance(doc, dict) or set(doc) != names:
        got = set(doc) if isinstance(doc, dict) else set()
        raise CheckpointError(path, f"{cls.__name__} mismatch: missing {sorted(names - got)}, "
                                    f"unknown {sorted(got - names)}")
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in doc.items()})
    except (TypeError, ValueError) as exc:
        raise CheckpointError(path, f"{cls.__name__} invalid ({exc})") from exc


def save_checkpoint(path: str | os.PathLike, model: SmartModel, vocab: MotionVocabulary, manifest: dict,
                    training: dict, metrics: dict) -> Path:
    """Write ``path`` atomically, then ``path.sha256`` and the model card ``path.json``."""
    path = Path(path)
    doc = {"format": FORMAT, "version": VERSION, "tokenizer": _config_dict(vocab.config),
           "model": _config_dict(model.cfg),
           "vocabulary": {"trajectories": [torch.tensor(t, dtype=torch.float32) for t in vocab.trajectories],
                          "borrowed": list(vocab.borrowed)},
           "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
           "manifest": manifest, "training": training, "metrics": metrics}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(doc, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    digest = sha256_file(path)
    Path(f"{path}.sha256").write_text(f"{digest}  {path.name}\n")
    card = {k: doc[k] for k in ("format", "version", "tokenizer", "model", "training", "metrics")}
    card.update(sha256=digest, file=path.name, bytes=path.stat().st_size,
                parameters=sum(p.numel() for p in model.parameters()), vocabulary_sizes=list(vocab.sizes),
                vocabulary_borrowed=list(vocab.borrowed),
                data={"num_files": len(manifest["files"]), "sha256": manifest["sha256"]})
    Path(f"{path}.json").write_text(json.dumps(card, indent=2) + "\n")
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str = "cpu") -> tuple[SmartModel, MotionVocabulary, dict]:
    """The model (eval mode), its vocabulary and the checkpoint's metadata (everything but the weights)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "file not found (train one with `interact train`, docs/predictor.md)")
    side = Path(f"{path}.sha256")
    if not side.is_file():
        raise CheckpointError(path, f"missing hash file {side.name}")
    expected = side.read_text().split()[0] if side.read_text().split() else ""
    actual = sha256_file(path)
    if actual != expected:
        raise CheckpointError(path, f"sha256 mismatch: file {actual}, {side.name} says {expected or '(empty)'}")
    try:
        doc = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt archive
        raise CheckpointError(path, f"not a readable torch file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(path, f"format is {doc.get('format') if isinstance(doc, dict) else None!r}, "
                                    f"expected {FORMAT!r}")
    if doc.get("version") != VERSION:
        raise CheckpointError(path, f"unsupported version {doc.get('version')!r} (reader: {VERSION})")
    for key in ("tokenizer", "model", "vocabulary", "state_dict"):
        if key not in doc:
            raise CheckpointError(path, f"missing {key!r}")
    try:
        model, vocab = _model_from(path, doc)
    except CheckpointError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError, IndexError, RuntimeError, OverflowError) as exc:
        # Every known problem is named by the checks; this keeps the one-error-type promise for the rest.
        raise CheckpointError(path, f"malformed content ({type(exc).__name__}: {exc})") from None
    state = doc["state_dict"]
    model.load_state_dict(state)
    model.eval()
    meta = {k: v for k, v in doc.items() if k != "state_dict"}
    meta["sha256"] = actual
    return model, vocab, meta


def parameter_bound(cfg: ModelConfig, tok: TokenizerConfig) -> int:
    """An upper bound of the parameter count of ``SmartModel(cfg, tok, ...)`` from the configs alone (every layer
    counted as 12 h x h blocks, the token embeddings and output heads as 2 h per token, the relation MLP as a
    dense square of its widths): 2-3x the true count for the shipped and the test configs."""
    h = cfg.hidden
    layers = cfg.map_layers + 4 * cfg.agent_layers + 4
    relation = (8 * cfg.fourier_bands + cfg.rel_dim + cfg.rel_hidden) ** 2 * 4
    return layers * 12 * h * h + (sum(tok.vocab_size) + 64) * h * 2 + relation


def _check_config(path: Path, cfg) -> None:
    """Every number of a config finite and every integer in 1..MAX_CONFIG_INT (probabilities may be 0)."""
    for f in dataclasses.fields(cfg):
        for v in (getattr(cfg, f.name) if isinstance(getattr(cfg, f.name), tuple) else (getattr(cfg, f.name),)):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise CheckpointError(path, f"{type(cfg).__name__}.{f.name} = {v!r} is not a number")
            if isinstance(v, int) and not 1 <= v <= MAX_CONFIG_INT:
                raise CheckpointError(path, f"{type(cfg).__name__}.{f.name} = {v} outside 1..{MAX_CONFIG_INT}")
            if isinstance(v, float) and not (math.isfinite(v) and v >= 0):
                raise CheckpointError(path, f"{type(cfg).__name__}.{f.name} = {v} is not finite and >= 0")


def _model_from(path: Path, doc: dict) -> tuple[SmartModel, MotionVocabulary]:
    """The model (weights not loaded) and vocabulary of a checkpoint document, every structure and value checked
    first: configs, the vocabulary's types, shapes and finiteness, the weights' names, shapes and finiteness."""
    tok = _config_from(path, TokenizerConfig, doc["tokenizer"])
    cfg = _config_from(path, ModelConfig, doc["model"])
    _check_config(path, tok)
    _check_config(path, cfg)
    vocab_doc = doc["vocabulary"]
    if not isinstance(vocab_doc, dict):
        raise CheckpointError(path, f"vocabulary must be a dict, is {type(vocab_doc).__name__}")
    trajs = vocab_doc.get("trajectories", [])
    borrowed = vocab_doc.get("borrowed", [])
    if not isinstance(trajs, (list, tuple)) or not isinstance(borrowed, (list, tuple)):
        raise CheckpointError(path, "vocabulary trajectories and borrowed must be lists")
    if len(trajs) != len(VOCAB_TYPES) or len(borrowed) != len(VOCAB_TYPES):
        raise CheckpointError(path, f"vocabulary needs {len(VOCAB_TYPES)} types, has {len(trajs)}")
    for k, t in enumerate(trajs):
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            raise CheckpointError(path, f"vocabulary {VOCAB_TYPES[k]} is not a float tensor")
        if t.ndim != 3 or t.shape[1:] != (tok.shift + 1, 3) or not 2 <= t.shape[0] <= tok.vocab_size[k]:
            raise CheckpointError(path, f"vocabulary {VOCAB_TYPES[k]} has shape {tuple(t.shape)}, config needs "
                                        f"(2..{tok.vocab_size[k]}, {tok.shift + 1}, 3)")
        if not torch.isfinite(t).all():
            raise CheckpointError(path, f"vocabulary {VOCAB_TYPES[k]} has non-finite values")
    if not all(isinstance(b, bool) for b in borrowed):
        raise CheckpointError(path, "vocabulary borrowed must be true/false per type")
    state = doc["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise CheckpointError(path, "state_dict must map parameter names to tensors")
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:  # NaN weights loaded, then every planning cycle fell back
        raise CheckpointError(path, f"weights are not finite: {bad[:5]}")
    vocab = MotionVocabulary(tuple(t.double().numpy() for t in trajs), tok, tuple(borrowed))
    traj, sizes = vocab.padded()
    traj_t, sizes_t = torch.tensor(traj, dtype=torch.float32), torch.tensor(sizes)
    estimate = parameter_bound(cfg, tok)
    if estimate > MAX_PARAMETERS:  # refused before the model is built: the config is the file's, not ours
        raise CheckpointError(path, f"the model config describes up to {estimate} parameters (limit {MAX_PARAMETERS})")
    model = SmartModel(cfg, tok, traj_t, sizes_t)
    own = model.state_dict()
    missing, unknown = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    shapes = [k for k in own if k in state and tuple(own[k].shape) != tuple(state[k].shape)]
    if missing or unknown or shapes:
        raise CheckpointError(path, f"weights do not fit the model config: missing {missing[:5]}, unknown "
                                    f"{unknown[:5]}, wrong shapes {shapes[:5]}")
    for name in ("token_corners", "token_motion", "vocab_mask"):
        if not torch.equal(own[name], state[name]):
            raise CheckpointError(path, f"vocabulary does not match the weights (buffer {name} differs)")
    return model, vocab

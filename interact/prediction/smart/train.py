"""``interact train``: the SMART-style predictor from TrafficLog shards, deterministic for a seed.

Steps: read ``DATA/train/*.npz`` and ``DATA/val/*.npz`` (or ``DATA/validation``), build the motion vocabulary
from the training logs, tokenise every log once into windows (in memory), then teacher-forced next-token
training with AdamW, linear warm-up + cosine decay, gradient clipping, validation loss / top-1 / top-5 accuracy
after every epoch and at the end. The schedule is step-based: ``steps`` (or ``epochs`` x batches per epoch)
fixes it; with only a time budget (``max_minutes``) the step count is estimated once from the speed of the
first ``calibration_steps`` and recorded, so a rerun with ``--steps`` of the card reproduces the run exactly.

Determinism: data order per epoch from ``default_rng([seed, epoch])``, dropout from ``torch.manual_seed(seed,
step)``, ``torch.use_deterministic_algorithms``; resuming from ``OUT.resume.pt`` continues the same sequence.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from interact.prediction.smart.checkpoint import data_manifest, save_checkpoint
from interact.prediction.smart.data import TrafficLog
from interact.prediction.smart.dataset import WindowConfig, WindowDataset
from interact.prediction.smart.model import ModelConfig, SmartModel, next_token_loss
from interact.prediction.smart.tokenizer import TokenizerConfig, build_vocabulary


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (SMART / CAT-K values where they exist)."""

    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    windows: WindowConfig = field(default_factory=WindowConfig)
    batch_size: int = 16
    """Windows per step. Our choice for a 2-core CPU (SMART: 128 scenes per step on 8 GPUs)."""
    lr: float = 5e-4
    """Peak AdamW learning rate (SMART 5e-4)."""
    weight_decay: float = 0.01
    """AdamW weight decay (torch's default)."""
    warmup_steps: int = 200
    """Linear warm-up steps. Our choice: short runs need the peak rate early."""
    min_lr_ratio: float = 0.05
    """Cosine floor relative to ``lr`` (CAT-K 0.05)."""
    grad_clip: float = 0.5
    """Gradient-norm clip (CAT-K 0.5)."""
    label_smoothing: float = 0.1
    """Cross-entropy label smoothing (SMART 0.1)."""
    epochs: int = 32
    """Epochs when neither ``steps`` nor a time budget shortens the run (SMART 32)."""
    steps: int | None = None
    """Total optimiser steps; overrides ``epochs``."""
    max_minutes: float | None = None
    """Wall-clock budget of the training loop [min] (data preparation excluded, reported separately)."""
    calibration_steps: int = 20
    """Steps timed to turn ``max_minutes`` into a step count."""
    val_windows: int = 1000
    """Validation uses at most this many windows (a fixed, seeded subset) to bound its time."""
    resume_every_minutes: float = 5.0
    """How often the resume file is written."""
    threads: int | None = 1
    """torch CPU threads (None: torch's default). Our choice 1: on the shared 2-core machine two OpenMP threads
    ran 7x slower than one when the other core was busy (spin waits); pass 2 on an idle machine."""


def _split_dirs(data_dir: Path) -> tuple[list[Path], list[Path]]:
    train = sorted((data_dir / "train").glob("*.npz"))
    val_dir = next((data_dir / n for n in ("val", "validation") if (data_dir / n).is_dir()), None)
    val = sorted(val_dir.glob("*.npz")) if val_dir is not None else []
    if not train:
        raise FileNotFoundError(f"no training shards in {data_dir / 'train'} (run `interact datagen --out "
                                f"{data_dir}` first)")
    return train, val


def _lr(step: int, total: int, cfg: TrainConfig) -> float:
    """Linear warm-up to ``lr``, then cosine decay to ``min_lr_ratio * lr`` at ``total``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    frac = min(1.0, (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * frac)))


def _loss(model: SmartModel, data: WindowDataset, idx: np.ndarray, cfg: TrainConfig, device: torch.device):
    batch, target = data.batch(idx)
    batch = type(batch)(*(t.to(device) for t in batch))
    target = target.to(device)
    feats = model(batch)
    sel = target >= 0
    kind = batch.kind[:, :, None].expand_as(target)[sel]
    logits = model.logits(feats[sel], kind)
    return next_token_loss(logits, target[sel], model.vocab_mask[kind], cfg.label_smoothing)


@torch.no_grad()
def evaluate(model: SmartModel, data: WindowDataset, cfg: TrainConfig, device: torch.device, seed: int) -> dict:
    """Validation loss and top-1 / top-5 next-token accuracy over a seeded subset of ``data``."""
    model.eval()
    n = min(len(data), cfg.val_windows)
    order = np.sort(np.random.default_rng([seed, 7]).permutation(len(data))[:n])
    total, top1, top5, count = 0.0, 0.0, 0.0, 0.0
    for start in range(0, n, cfg.batch_size):
        loss, stats = _loss(model, data, order[start:start + cfg.batch_size], cfg, device)
        c = float(stats["count"])
        total, top1, top5, count = total + float(loss) * c, top1 + float(stats["top1"]), top5 + float(
            stats["top5"]), count + c
    model.train()
    count = max(count, 1.0)
    return {"val_loss": total / count, "val_top1": top1 / count, "val_top5": top5 / count, "val_targets": count}


def _resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available")
    return torch.device(device)


def train(data_dir: str | os.PathLike, out_path: str | os.PathLike, cfg: TrainConfig = TrainConfig(),
          seed: int = 0, device: str = "auto", progress: bool = True) -> dict:
    """Train, write the checkpoint ``out_path`` (+ ``.sha256``, ``.json`` card; ``.resume.pt`` while running)
    and return the card's metrics. Resumes from ``out_path.resume.pt`` when it exists and matches."""
    from tqdm import tqdm

    t_start = time.time()
    data_dir, out_path = Path(data_dir), Path(out_path)
    dev = _resolve_device(device)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    if dev.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)
    train_files, val_files = _split_dirs(data_dir)
    manifest = data_manifest(train_files + val_files, data_dir)
    train_logs = [TrafficLog.load(f) for f in tqdm(train_files, desc="load", unit="log", disable=not progress)]
    vocab = build_vocabulary(train_logs, cfg.tokenizer, seed)
    train_data = WindowDataset(train_logs, vocab, cfg.windows, progress=progress)
    del train_logs
    val_data = WindowDataset([TrafficLog.load(f) for f in val_files], vocab, cfg.windows) if val_files else None
    prep_s = time.time() - t_start

    torch.manual_seed(seed)
    traj, sizes = vocab.padded()
    model = SmartModel(cfg.model, cfg.tokenizer, torch.tensor(traj, dtype=torch.float32),
                       torch.tensor(sizes)).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    per_epoch = max(1, len(train_data) // cfg.batch_size)
    total = cfg.steps if cfg.steps is not None else cfg.epochs * per_epoch
    step, wall_s, history = 0, 0.0, []
    resume_path = Path(f"{out_path}.resume.pt")
    if resume_path.is_file():
        state = torch.load(resume_path, map_location=dev, weights_only=True)
        if state["manifest_sha256"] == manifest["sha256"] and state["seed"] == seed:
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            step, total, wall_s, history = state["step"], state["total"], state["wall_s"], state["history"]

    def save_resume():
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "total": total,
                    "wall_s": wall_s, "history": history, "seed": seed, "manifest_sha256": manifest["sha256"]},
                   resume_path)

    model.train()
    bar = tqdm(total=total, initial=step, desc="train", unit="step", disable=not progress)
    loop_start, last_resume, calibrated = time.time() - wall_s, time.time(), step > 0 or cfg.max_minutes is None
    running = None
    while step < total:
        epoch, pos = divmod(step, per_epoch)
        order = np.random.default_rng([seed, epoch]).permutation(len(train_data))
        idx = order[pos * cfg.batch_size:(pos + 1) * cfg.batch_size]
        torch.manual_seed(seed * 1_000_003 + step)
        for group in opt.param_groups:
            group["lr"] = _lr(step, total, cfg)
        loss, stats = _loss(model, train_data, idx, cfg, dev)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        step += 1
        wall_s = time.time() - loop_start
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        bar.update(1)
        bar.set_postfix(loss=f"{running:.3f}", top1=f"{float(stats['top1'] / stats['count']):.2f}")
        if not calibrated and step >= cfg.calibration_steps:
            # Fix the schedule length once from the measured speed: the rest of the run is step-based.
            total = min(total, step + int((cfg.max_minutes * 60 - wall_s) / (wall_s / step)))
            bar.total = total
            calibrated = True
        epoch_end = step % per_epoch == 0 or step == total
        if epoch_end and val_data is not None and len(val_data):
            history.append({"step": step, "epoch": step / per_epoch, "train_loss": running, "wall_s": wall_s,
                            **evaluate(model, val_data, cfg, dev, seed)})
            bar.write(f"step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in history[-1].items()))
        if cfg.max_minutes is not None and wall_s > cfg.max_minutes * 60 and step < total:
            bar.write(f"time budget of {cfg.max_minutes} min reached at step {step} of {total}")
            total = step
        if time.time() - last_resume > cfg.resume_every_minutes * 60:
            save_resume()
            last_resume = time.time()
    bar.close()
    metrics = dict(history[-1]) if history else {}
    if val_data is not None and len(val_data) and (not history or history[-1]["step"] != step):
        metrics = {"step": step, "train_loss": running, **evaluate(model, val_data, cfg, dev, seed)}
    training = {"seed": seed, "steps": step, "epochs": step / per_epoch, "batches_per_epoch": per_epoch,
                "train_windows": len(train_data), "val_windows": len(val_data) if val_data else 0,
                "train_files": len(train_files), "val_files": len(val_files), "wall_s": wall_s,
                "data_prep_s": prep_s, "device": dev.type, "torch": str(torch.__version__),
                "config": {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("tokenizer", "model")},
                "history": history}
    save_checkpoint(out_path, model.cpu(), vocab, manifest, training, metrics)
    resume_path.unlink(missing_ok=True)
    return metrics

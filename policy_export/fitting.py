"""The supervised training loop of the SRM and the correction model, the paper's recipe for both: minibatches of a
mean absolute error, Adam, gradient-norm clipping and the learning rate lr0/(1 + decay·epoch), on a held-out split.

Seeded and single-threaded, a fit is bit-reproducible: the split, the initialisation (torch.manual_seed before the
model is built) and the minibatch order (a torch.Generator) all come from `seed`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn

Model = TypeVar("Model", bound=nn.Module)


@dataclass(frozen=True, kw_only=True)
class FitConfig:
    """One fit's settings; the models' own configurations (SrmTrainConfig, CorrectionTrainConfig) give the rest."""

    epochs: int
    batch_size: int = 256
    lr: float  # lr0 of the schedule
    lr_decay: float = 0.02  # lr_epoch = lr / (1 + lr_decay·epoch), the paper's schedule
    grad_clip: float = 0.5  # gradient-norm clipping, the paper's threshold
    holdout_fraction: float
    hidden: int  # hidden width
    threads: int = 1  # a tiny network: more threads only contend (and with OpenCV's pool, badly)


def holdout_split(n: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(held-out indices, training indices) of `n` samples, at least one held out."""
    order = np.random.default_rng(seed).permutation(n)
    n_hold = max(1, round(fraction * n))
    return order[:n_hold], order[n_hold:]


def fit(
    make_model: Callable[[], Model],
    batch_loss: Callable[[Model, torch.Tensor, torch.Tensor], torch.Tensor],
    x: torch.Tensor,
    y: torch.Tensor,
    holdout: torch.Tensor,
    cfg: FitConfig,
    seed: int,
) -> tuple[Model, list[float], torch.Tensor]:
    """Train `make_model()` on (x, y) for `cfg.epochs` epochs; returns the model in eval mode, the mean training loss
    per epoch and the model's output on the `holdout` inputs (computed under the same thread count)."""
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        torch.manual_seed(seed)
        model = make_model()
        optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda epoch: 1.0 / (1.0 + cfg.lr_decay * epoch))
        generator = torch.Generator().manual_seed(seed)
        history = []
        for _ in range(cfg.epochs):
            model.train()
            total = 0.0
            for idx in torch.randperm(len(y), generator=generator).split(cfg.batch_size):
                loss = batch_loss(model, x[idx], y[idx])
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                optimiser.step()
                total += float(loss.detach()) * len(idx)
            schedule.step()
            history.append(total / len(y))
        model.eval()
        with torch.no_grad():
            predicted = model(holdout)
    finally:
        torch.set_num_threads(previous_threads)
    return model, history, predicted


def fit_facts(train: np.ndarray, hold: np.ndarray, started: float, cfg: FitConfig) -> dict[str, Any]:
    """What a model's training metrics record of the fit: the split's sizes, the wall time since `started`
    (time.perf_counter) and the settings."""
    return {"n_train": len(train), "n_holdout": len(hold), "wall_s": time.perf_counter() - started,
            "config": asdict(cfg)}  # fmt: skip

"""The train step: one Adam update of h, g and f on a replay batch."""

from __future__ import annotations

import time

import numpy as np
import torch

from learner.losses import TorchBatch, compute_losses
from shared.config import RunConfig
from shared.models import LucidModel, build_model
from shared.types import Batch


class Learner:
    """Owns the model, the optimiser, the update counter and the weights version.

    `weights_version` counts the weights published to actors; it moves when `publish()` is called,
    independent of the update count, so actors can be told which weights a move was played with.
    """

    def __init__(self, cfg: RunConfig, spec) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.train.seed)
        self.model: LucidModel = build_model(spec, cfg.model, cfg.train.value_scale)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.train.lr,
                                    weight_decay=cfg.train.weight_decay)
        self.step = 0  # learner updates done
        self.weights_version = 0
        self.update_seconds = 0.0

    def update(self, batch: Batch, pretrain: bool = False) -> dict[str, float]:
        """One update; returns named metrics (losses, gradient norm)."""
        t0 = time.perf_counter()
        self.model.train()
        terms = compute_losses(self.model, TorchBatch.from_batch(batch), self.cfg.train, pretrain)
        self.opt.zero_grad(set_to_none=True)
        terms.total.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.train.grad_clip)
        self.opt.step()
        self.step += 1
        self.update_seconds += time.perf_counter() - t0
        out = terms.metrics()
        out["learner/grad_norm"] = float(gnorm)
        out["learner/policy_lag"] = float(np.mean(self.weights_version - batch.weights_version))
        return out

    def publish(self) -> int:
        """Mark the current weights as a new version (what actors will fetch)."""
        self.weights_version += 1
        return self.weights_version

    def weights(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().clone() for k, v in self.model.state_dict().items()}

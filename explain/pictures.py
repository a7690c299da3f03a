"""The latent-view and imagined-trajectory pictures as arrays, for TensorBoard: what the
learner role (handed `tensorboard_images` by launch/cli.py) and inline training draw every
`--tb-images-every` updates. The same figures as `lucidzero explain latent|imagine`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from explain.common import action_text, figure_to_array, newest_frames, state_peak
from explain.imagine import imagine_figure, imagine_rollout
from explain.latent import latent_figure, reconstruct
from shared.config import RunConfig
from shared.envs import EnvSpec, FrameStacker
from shared.models import LucidModel


@dataclass
class Sequence:
    stacks: np.ndarray  # [T+1, ...] network inputs
    actions: np.ndarray  # int64 [T]
    valid: np.ndarray = field(default_factory=lambda: np.ones(0, bool))  # [T+1] obs exists


def sequences(spec: EnvSpec, data: Any) -> list[Sequence]:
    """Batch (stacked obs [B, K+1, ...]) or Segment (unstacked frames [R, ...]) -> sequences."""
    obs = np.asarray(data.obs)
    if hasattr(data, "obs_mask"):  # shared.types.Batch
        out = []
        for b in range(obs.shape[0]):
            valid = np.asarray(data.obs_mask[b]) > 0
            out.append(Sequence(obs[b], np.asarray(data.actions[b], np.int64), valid))
        return out
    # shared.types.Segment: stack frames as FrameStacker does (row 0 repeated before the start)
    actions = np.asarray(data.actions, np.int64)
    n = int(np.count_nonzero(actions >= 0))
    stacker = FrameStacker(spec.frame_stack)
    stacks = [stacker.reset(obs[0])] + [stacker.push(f) for f in obs[1:n + 1]]
    return [Sequence(np.stack(stacks), actions[:n], np.ones(len(stacks), bool))]


def tensorboard_images(model: LucidModel, spec: EnvSpec, cfg: RunConfig, batch_or_segment: Any,
                       samples: int = 6, horizon: int = 8, dyn_samples: int = 2, seed: int = 0
                       ) -> dict[str, np.ndarray]:
    """The latent-view and imagined-trajectory pictures as uint8 HWC arrays, for the learner:

        for tag, img in tensorboard_images(model, spec, cfg, batch).items():
            writer.add_image(tag, img, step, dataformats="HWC")

    batch_or_segment: a `shared.types.Batch` (obs [B, K+1, ...]) or a `Segment`. The latent view
    uses the first observation of up to `samples` sequences; the imagined trajectory rolls the
    first sequence's actions (at most `horizon` of them). Empty dict for the muzero baseline
    (no decoder). The model is used in eval mode and left in the mode it was in.
    """
    if model.kind != "lucid":
        return {}
    seqs = sequences(spec, batch_or_segment)
    if not seqs:
        return {}
    was_training = model.training
    model.eval()
    try:
        stacks = np.stack([s.stacks[0] for s in seqs[:samples]])
        real, recon = reconstruct(model, stacks)
        fig = latent_figure(real, recon, [f"sample {i}" for i in range(len(real))],
                            title="VAE: real observation vs reconstruction (encoder mean)",
                            peak=None if real.dtype == np.uint8 else state_peak(real))
        out = {"explain/latent": figure_to_array(fig)}
        seq = seqs[0]
        valid = np.nonzero(~seq.valid)[0]
        h = min(horizon, seq.actions.shape[0], (valid[0] - 1) if valid.size else horizon)
        if h >= 1:
            roll = imagine_rollout(model, seq.stacks[0], seq.actions[:h], dyn_samples,
                                   np.random.default_rng(seed))
            real_seq = newest_frames(seq.stacks[: h + 1])
            fig = imagine_figure(real_seq, roll, [action_text(spec, a) for a in seq.actions[:h]],
                                 title="Dynamics: imagined (top) vs real (bottom)")
            out["explain/imagine"] = figure_to_array(fig)
        return out
    finally:
        model.train(was_training)

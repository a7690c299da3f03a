"""`lucidzero bench learner --preset P --json`: updates/s of the real train step.

`Learner.update` (learner/trainer.py, the step the training loop makes) on in-memory batches of
the preset's shape (random frames and targets: an update's cost does not depend on what the
pixels show), for two paths built from the same seed, so with the same initial weights:

- `fast`: the path in use, from the config: `train.precision` (bf16 autocast of the VAE's
  convolutions where the device has native bf16), `train.channels_last`, a fused Adam;
- `plain`: the fp32 eager baseline of the same step (contiguous layout, foreach Adam).

The two are timed interleaved in one process (plain, fast, plain, fast, ...; the median of the
rounds), so a machine shared with other work slows both alike; `speedup` is fast / plain. Each
update is split into sections (learner.losses.SectionClock): batch (numpy -> tensors, the
host-to-device copy on CUDA), encode (step 0 with gradients and the K target latents without),
decode (reconstruction and its loss), unroll (K dynamics steps and the heads, all losses),
backward, optimizer (gradient clip and Adam). On every device present: the CPU (torch on
`--threads` threads, 1 by default: the figure per core) and CUDA where torch sees one.
With `--set train.reanalyse_fraction=F` the update includes reanalysis (the target network's
value of the bootstrap observations of a fraction F of the batch): what reanalysis costs a run.
"""

from __future__ import annotations

import os

os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from learner.losses import SectionClock  # noqa: E402
from learner.trainer import Learner  # noqa: E402
from shared.config import RunConfig, load_config  # noqa: E402
from shared.device import cpu_has_native_bf16, cuda_available  # noqa: E402
from shared.envs import make_spec, policy_width_for  # noqa: E402
from shared.types import Batch  # noqa: E402

SECTIONS = ("batch", "encode", "decode", "unroll", "backward", "optimizer")


def synthetic_batch(cfg: RunConfig, spec, seed: int) -> Batch:
    """A batch of the preset's shape: B unrolls of K steps, every target present (and the
    bootstrap observations that `train.reanalyse_fraction` re-values)."""
    rng = np.random.default_rng(seed)
    B, K = cfg.train.batch_size, cfg.train.unroll_steps
    if spec.obs_mode == "pixels":
        obs = rng.integers(0, 256, (B, K + 1, *spec.stacked_shape), dtype=np.uint8)
    else:
        obs = rng.standard_normal((B, K + 1, *spec.stacked_shape)).astype(np.float32)
    # the columns a run's batches carry: per-actuator marginals for a factorized head
    pol = rng.random((B, K + 1, policy_width_for(spec, cfg.model.policy_head))).astype(np.float32)
    ones = lambda *s: np.ones(s, np.float32)  # noqa: E731
    # the fields reanalysis reads (train.reanalyse_fraction > 0): every value target
    # bootstraps from an observation n steps on
    boot = rng.integers(0, 256, obs.shape, dtype=np.uint8) if spec.obs_mode == "pixels" else \
        rng.standard_normal(obs.shape).astype(np.float32)
    n_disc = np.float32(cfg.train.discount ** cfg.train.td_steps)
    return Batch(obs=obs, obs_mask=ones(B, K + 1),
                 actions=rng.integers(0, min(spec.num_actions, 2**62), (B, K)).astype(np.int64),
                 reward_target=rng.standard_normal((B, K)).astype(np.float32),
                 reward_mask=ones(B, K),
                 value_target=(10 * rng.random((B, K + 1))).astype(np.float32),
                 value_mask=ones(B, K + 1), policy_target=pol / pol.sum(-1, keepdims=True),
                 policy_mask=ones(B, K + 1), weights_version=np.zeros(B, np.int64),
                 indices=np.arange(B, dtype=np.int64),
                 value_reward_sum=rng.standard_normal((B, K + 1)).astype(np.float32),
                 bootstrap_discount=np.full((B, K + 1), n_disc, np.float32),
                 bootstrap_mask=ones(B, K + 1), bootstrap_obs=boot)


def _time_device(cfg: RunConfig, spec, device: str, rounds: int, updates: int) -> dict:
    cfg = replace(cfg, device=device)
    batches = [synthetic_batch(cfg, spec, seed) for seed in range(4)]
    paths = {"plain": Learner(cfg, spec, plain=True), "fast": Learner(cfg, spec)}
    for learner in paths.values():  # warm-up: allocator, oneDNN primitive caches, cuDNN plans
        for b in batches[:2]:
            learner.update(b)
    per_update: dict[str, list[float]] = {k: [] for k in paths}
    sections: dict[str, dict[str, list[float]]] = {k: {s: [] for s in SECTIONS} for k in paths}
    i = 0
    for _ in range(rounds):
        for name, learner in paths.items():  # interleaved: plain, fast, plain, fast, ...
            clock = SectionClock(learner.device)
            t0 = time.perf_counter()
            for _ in range(updates):
                learner.update(batches[i % len(batches)], clock=clock)
                i += 1
            if learner.device.type == "cuda":
                torch.cuda.synchronize()
            per_update[name].append((time.perf_counter() - t0) / updates)
            for s in SECTIONS:
                sections[name][s].append(clock.seconds.get(s, 0.0) / updates)
    out: dict = {"device": device}
    for name, learner in paths.items():
        med = statistics.median(per_update[name])
        out[name] = {
            "updates_per_s": round(1.0 / med, 2),
            "update_ms": round(1000 * med, 1),
            "breakdown_ms": {s: round(1000 * statistics.median(sections[name][s]), 2)
                             for s in SECTIONS},
            "conv_dtype": str(learner.conv_dtype).replace("torch.", "") if learner.conv_dtype
            else "float32",
            "channels_last": bool(learner.model.representation.channels_last),
            "fused_adam": name == "fast",
        }
    out["speedup"] = round(out["fast"]["updates_per_s"] / out["plain"]["updates_per_s"], 2)
    return out


def bench_learner(preset: str = "hopper", sets: list[str] | None = None, rounds: int = 7,
                  updates: int = 3, threads: int = 1) -> dict:
    torch.set_num_threads(threads)
    cfg = load_config(preset, None, sets)
    spec = make_spec(cfg.env)
    devices = ["cpu"] + (["cuda"] if cuda_available() else [])
    results = [_time_device(cfg, spec, d, rounds, updates) for d in devices]
    out = {
        "preset": preset, "obs_mode": cfg.env.obs_mode, "image_size": cfg.env.image_size,
        "stacked_shape": list(spec.stacked_shape), "batch_size": cfg.train.batch_size,
        "unroll_steps": cfg.train.unroll_steps, "channels": list(cfg.model.channels),
        "decode_stack": cfg.model.decode_stack, "precision": cfg.train.precision,
        "reanalyse_fraction": cfg.train.reanalyse_fraction,
        "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu_native_bf16": cpu_has_native_bf16(), "rounds": rounds,
        "updates_per_round": updates, "loadavg_1m": round(os.getloadavg()[0], 2),
        "devices": results,
    }
    if len(results) > 1:  # the GPU's fast path against one CPU core's plain path
        out["cuda_vs_cpu_plain"] = round(results[1]["fast"]["updates_per_s"] /
                                         results[0]["plain"]["updates_per_s"], 2)
    return out


if __name__ == "__main__":
    print(json.dumps(bench_learner()))

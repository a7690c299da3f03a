"""`lucidzero reanalyse`: fresh search targets for stored data (MuZero Reanalyse).

    lucidzero reanalyse --replay tcp://HOST:PORT (--learner tcp://HOST:PORT | --weights-shm NAME)
                        --run-dir D [--batch-size 64] [--config-json F] [--keys DIR]

A process beside the actors. It takes the learner's newest weights as an actor does, asks the
replay for batches of stored decision rows (a reanalyser's SAMPLE is served at once, outside the
rate limiter: it trains nothing), searches each row's observation again with those weights (no
root noise, as the test episodes search) and sends the root values and policies back as TARGETS.
The replay replaces the rows' targets unless they were overwritten meanwhile, so the learner's
value targets (n-step returns bootstrapped from stored root values) and policy targets come from
a network at most a few hundred updates old instead of the one that played the move. Rows are
drawn uniformly: each row is reanalysed about `rows/s x age / replay size` times in its life.

Written in <run_dir>/reanalyse/reanalyse-<id>/metrics.csv: rows reanalysed, per second, the weights version used
and the mean fresh root value; the replay counts `replay/targets_updated` and
`replay/targets_stale` (rows overwritten before their targets came back).

The in-learner `train.reanalyse_fraction` is the other form: value targets recomputed from the
target network inside each batch. This role also renews the policy targets, on its own core.
"""

from __future__ import annotations

import argparse
import math
import secrets
import time
from pathlib import Path

import numpy as np
import torch

from actor.mcts import BatchedMCTS
from actor.self_play import search_grid
from actor.service import open_links, start_role
from shared.logs import say
from shared.metrics import MetricsWriter
from shared.process import add_config_arguments
from shared.security import add_security_arguments
from shared.weights import load_snapshot


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--replay", required=True, help="replay server, tcp://HOST:PORT")
    p.add_argument("--learner", default=None, help="learner weights server, tcp://HOST:PORT")
    p.add_argument("--weights-shm", default=None, help="the learner's shared-memory slot")
    p.add_argument("--run-dir", required=True, help="reanalyse/metrics.csv goes here")
    p.add_argument("--id", type=int, default=0, help="this reanalyser's number (metrics dir)")
    p.add_argument("--batch-size", type=int, default=64, help="rows searched together")
    p.add_argument("--metrics-every-s", type=float, default=10.0)
    p.add_argument("--max-rows", type=int, default=0, help="stop after this many (0: never)")
    add_security_arguments(p)


def reanalyse_batch(model, mcts: BatchedMCTS, spec, obs0: np.ndarray, seed: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(root values [B], policy rows [B, policy_width_for]) of a fresh search at each
    observation: per-actuator marginals for a factorized head, as self-play writes them."""
    rngs = [np.random.default_rng([seed, i]) for i in range(obs0.shape[0])]
    state, logits, value = model.initial_inference(torch.as_tensor(obs0))
    res = mcts.run(model, state, logits.numpy(), value.numpy(), rngs, add_noise=False)
    pol = res.marginal_policy(spec.act_dim, spec.bins) if model.factorized else res.policy()
    return res.root_value.astype(np.float32), pol.astype(np.float32)


def policy_search(cfg, spec):
    """The search an inline learner reanalyses policy targets with
    (train.reanalyse_policy_fraction; learner.trainer.PolicySearch): (model, observations,
    seed) -> the policy rows of reanalyse_batch, this role's search with the play's config."""
    mcts = BatchedMCTS(cfg.search, spec.num_actions, cfg.train.discount, grid=search_grid(spec))

    def search(model, obs: np.ndarray, seed: int) -> np.ndarray:
        return reanalyse_batch(model, mcts, spec, obs, seed)[1]
    return search


def run(args: argparse.Namespace) -> int:
    base = start_role(args, f"reanalyse {args.id}", "after this batch")
    if isinstance(base, int):
        return base
    if args.batch_size < 1:
        say(f"--batch-size {args.batch_size} must be at least 1")
        return 2
    cfg, stop, spec, model = base.cfg, base.stop, base.spec, base.model
    links = open_links(args, base, "reanalyse-" + secrets.token_hex(4), "reanalyser")
    if isinstance(links, int):
        return links
    replay, weights = links.replay, links.weights
    mcts = BatchedMCTS(cfg.search, spec.num_actions, cfg.train.discount, grid=search_grid(spec))
    out = MetricsWriter(Path(args.run_dir) / "reanalyse" / f"reanalyse-{args.id}", columns=[
        "wall_s", "reanalyse/rows", "reanalyse/rows_per_s", "reanalyse/weights_version",
        "reanalyse/mean_root_value"])
    version, rows_done, batches, t0, last = 0, 0, 0, time.monotonic(), time.monotonic()
    rows_at_last, deltas = 0, []
    say(f"config {cfg.config_hash()} ({cfg.preset}), batches of {args.batch_size} "
        f"rows, {cfg.search.simulations} simulations each")

    def rate(now: float) -> float:
        return (rows_done - rows_at_last) / max(now - last, 1e-9)

    def write_row(now: float) -> None:
        out.write({"wall_s": now - t0, "reanalyse/rows": rows_done,
                   "reanalyse/rows_per_s": rate(now), "reanalyse/weights_version": version,
                   "reanalyse/mean_root_value": float(np.mean(deltas)) if deltas else math.nan})

    try:
        while not stop.set:
            if weights.fatal:
                say(f"stopping: {weights.fatal}")
                return 2
            snap = weights.poll()
            while snap is not None:
                if snap.version >= 1:
                    load_snapshot(model, snap)
                    model.eval()
                    version = snap.version
                snap = weights.poll()
            if version < 1:  # nothing fresher than the actors' own targets yet
                time.sleep(0.2)
                continue
            batch = replay.sample(args.batch_size, timeout_ms=2000)
            if batch is None:
                continue
            sampled_at = int(replay.last_batch_meta.get("rows_written", 0))
            keep = batch.policy_mask[:, 0] > 0  # decision rows with a search target
            if not keep.any():
                continue
            idx = batch.indices[keep]
            rv, pol = reanalyse_batch(model, mcts, spec, batch.obs[keep, 0], seed=batches)
            replay.send_targets(idx, rv, pol, sampled_at)
            deltas.append(float(np.mean(rv)))
            rows_done += int(idx.size)
            batches += 1
            now = time.monotonic()
            if now - last >= args.metrics_every_s:
                write_row(now)
                say(f"{rows_done} rows ({rate(now):.1f}/s) with weights v{version}")
                last, rows_at_last, deltas = now, rows_done, []
            if args.max_rows and rows_done >= args.max_rows:
                break
        if rows_done > rows_at_last:  # the rows since the last metrics row
            write_row(time.monotonic())
        say(f"stopped: {rows_done} rows in {time.monotonic() - t0:.0f} s")
        return 0
    finally:
        out.close()
        replay.close()
        weights.close()

"""`lucidzero evaluator`: greedy test episodes for each new weights version.

    lucidzero evaluator --learner tcp://HOST:PORT | --weights-shm NAME --run-dir D
                        [--every-updates N] [--config-json F] [--keys DIR]

An actor in `eval` mode (no root noise, temperature 0: the paper's test episodes) that plays
`eval.episodes` episodes together whenever newer weights exist, and appends a row per evaluation
to <run_dir>/eval.csv (shared.metrics.EvalRecord, the rows inline training writes too): the
paper's maximum test reward against training step (Fig. 5).
Versions that arrive while an evaluation runs are skipped in favour of the newest; with
`--every-updates N` a version is evaluated only when its learner step is at least N past the
last one evaluated (default `eval.every_updates`; 0: every version). With `eval.video_steps`
it also plays one clip per evaluation into TensorBoard (`eval/video`, its own events file in
<run_dir>/tb/).
"""

from __future__ import annotations

import argparse
import secrets
import time
from collections.abc import Callable
from pathlib import Path

from actor.self_play import evaluate
from actor.service import open_links, start_role
from shared.logs import say
from shared.metrics import EvalRecord, EvalWriter, TensorBoardWriter, eval_seed
from shared.process import StopFlag, add_config_arguments
from shared.security import add_security_arguments
from shared.weights import load_snapshot

# (tensorboard writer, config, env spec, model, learner step, seed=, log=) -> None
EvalVideo = Callable[..., None]


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--learner", default=None, help="learner weights server, tcp://HOST:PORT")
    p.add_argument("--weights-shm", default=None, help="the learner's shared-memory slot")
    p.add_argument("--run-dir", required=True, help="eval.csv goes here")
    p.add_argument("--every-updates", type=int, default=None,
                   help="learner steps between evaluated versions (default eval.every_updates)")
    p.add_argument("--max-evals", type=int, default=0, help="stop after this many (0: no limit)")
    add_security_arguments(p)


def run(args: argparse.Namespace, eval_video: EvalVideo | None = None) -> int:
    """The role's entry point. `eval_video` draws the `eval.video_steps` episode into
    TensorBoard (launch/cli.py passes explain.play.write_eval_video; off without it)."""
    base = start_role(args, "evaluator", "after this evaluation")
    if isinstance(base, int):
        return base
    cfg, stop, spec, model = base.cfg, base.stop, base.spec, base.model
    weights = open_links(args, base, "eval-" + secrets.token_hex(6), None).weights
    gap = cfg.eval.every_updates if args.every_updates is None else args.every_updates
    out = EvalWriter(args.run_dir)
    t0 = time.monotonic()
    last_step: int | None = None
    evals = 0
    tb = None  # TensorBoard, only for eval.video_steps
    say(f"config {cfg.config_hash()} ({cfg.preset}), {cfg.eval.episodes} greedy "
        f"episodes per version, versions at least {gap} learner steps apart")
    try:
        while not stop.set:
            if weights.fatal:
                say(f"stopping: {weights.fatal}")
                return 2
            snap, newest = None, weights.poll()
            while newest is not None:  # skip to the newest version available
                snap, newest = newest, weights.poll()
            if snap is None or snap.version < 1 or (
                    last_step is not None and snap.learner_step - last_step < gap):
                stop_wait(stop, 0.2)
                continue
            load_snapshot(model, snap)
            model.eval()
            te = time.monotonic()
            rets = evaluate(cfg, spec, model, cfg.eval.episodes, seed=eval_seed(evals),
                            stop=stop)
            if not rets:
                break
            prior = None
            if cfg.eval.prior_episodes > 0:  # the same starts, no search
                prior = evaluate(cfg, spec, model, cfg.eval.prior_episodes,
                                 seed=eval_seed(evals), stop=stop, mode="prior")
                if not prior:
                    break
            row = EvalRecord.of(rets, weights_version=snap.version,
                                learner_step=snap.learner_step, env_steps=snap.env_steps,
                                wall_s=time.monotonic() - t0, eval_s=time.monotonic() - te,
                                prior_returns=prior)
            out.write(row)
            evals += 1
            last_step = snap.learner_step
            say(f"weights v{snap.version} (learner step {snap.learner_step}, "
                f"{snap.env_steps:.0f} env steps): return mean {row.return_mean:.1f} max "
                f"{row.return_max:.1f} min {row.return_min:.1f} in {row.eval_s:.1f} s"
                + (f"; no search (policy's mode) {row.prior_return_mean:.1f}" if prior else ""))
            if cfg.eval.video_steps and eval_video is not None:
                if tb is None:  # its own event file in the run's tb/, beside the learner's
                    tb = TensorBoardWriter(Path(args.run_dir) / "tb")
                eval_video(tb, cfg, spec, model, snap.learner_step,
                           seed=eval_seed(evals - 1), log=say)
                tb.flush()
            if args.max_evals and evals >= args.max_evals:
                break
        return 0
    finally:
        out.close()
        weights.close()
        if tb is not None:
            tb.close()


def stop_wait(stop: StopFlag, seconds: float) -> None:
    end = time.monotonic() + seconds
    while not stop.set and time.monotonic() < end:
        time.sleep(0.05)

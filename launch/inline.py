"""Inline training: the training loop (learner.loop) with self-play and replay in one process.

`TrainingLoop` is the same loop the distributed learner runs; here its collaborators are
in-process, the way Acme's single-process runner and Sample Factory's serial mode wire theirs:

- `InlineReplaySource`: the replay ring (replay.buffer) and the samples-per-insert limiter
  (replay.limiter) the replay server uses, without zmq and without blocking. Where the server
  would make the learner wait for inserts, this source plays moves of its `SelfPlay` (random
  actions until weights version 1 exists, the paper's bootstrap; then the batched search) until
  the limiter lets the next batch be drawn.
- `ModelCopyPublisher`: a published version is loaded into the actors' own copy of the model,
  so acting lags the learner by up to `train.publish_every` updates, as a distributed actor does.
- evaluation: `actor.self_play.evaluate` with the learner's weights every `eval.every_updates`.

Used for debugging and the learning checks (`lucidzero train --inline`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from actor.reanalyse import policy_search
from actor.self_play import SelfPlay, evaluate
from learner.loop import Stop, TrainingLoop
from replay.buffer import make_replay
from replay.limiter import limiter_for
from shared.config import RunConfig
from shared.envs import EnvSpec, make_spec
from shared.logs import say
from shared.metrics import Progress, eval_seed
from shared.models import build_model
from shared.process import StopFlag  # the roles' signal flag; inline installs it too
from shared.types import Batch, Segment


def _eval_video(*args, **kwargs) -> None:
    # explain/ (matplotlib, the drawing) is loaded only by runs that draw (eval.video_steps)
    from explain.play import write_eval_video

    write_eval_video(*args, **kwargs)


class InlineReplaySource:
    """A `learner.loop.BatchSource` that acts whenever the replay ratio asks for more data."""

    def __init__(self, cfg: RunConfig, spec: EnvSpec, actor_model: torch.nn.Module) -> None:
        self.cfg, self.spec = cfg, spec
        self.replay = make_replay(cfg, spec)
        self.limiter = limiter_for(cfg, self.replay.capacity)
        self.rng = np.random.default_rng(cfg.train.seed)
        self.actor_model = actor_model
        self.version = 0  # the actors' weights version (0: none yet, random play)
        self.sp: SelfPlay | None = None
        self.base_env_steps = 0.0
        self.played = 0
        self.episodes = 0
        self.recent_returns: list[float] = []
        self.seed_offset = 0

    # --- BatchSource ----------------------------------------------------------------------------
    def resume(self, env_steps: float, resumed: bool) -> None:
        self.base_env_steps = env_steps
        self.seed_offset = int(env_steps)  # a resumed run plays new episodes, not the same ones
        if resumed:  # no pretraining again: the refilled replay gets no credit for it
            self.limiter = limiter_for(self.cfg, self.replay.capacity, sample_credit=0)

    def bootstrap(self, n: int, stop: Stop, log: Callable[[str], None]) -> bool:
        prog = Progress(n, "bootstrap: random play")
        while self.replay.num_transitions < n and not stop.set:
            self._play_move()
            prog.update(self.replay.num_transitions)
        prog.close()
        return not stop.set

    def next_batch(self, stop: Stop) -> Batch | None:
        t = self.cfg.train
        while not self.limiter.can_sample(t.batch_size):
            if stop.set:
                return None
            self._play_move()
        self.limiter.sample(t.batch_size)
        return self.replay.sample(t.batch_size, t.unroll_steps, t.td_steps, t.discount, self.rng,
                                  bootstrap_obs=t.reanalyse_fraction > 0,
                                  cut_off_policy=t.value_cut)

    def env_steps(self) -> float:
        return self.base_env_steps + self.played

    def row(self) -> dict[str, float]:
        out = {"actor/episodes": float(self.episodes),
               "replay/transitions": float(self.replay.num_transitions),
               "replay/off_policy_frac": self.replay.off_policy_frac()}
        if self.recent_returns:
            out["actor/episode_return"] = float(np.mean(self.recent_returns[-20:]))
        return out

    def close(self) -> None:
        if self.sp is not None:
            self.sp.close()
            self.sp = None

    # --- acting ---------------------------------------------------------------------------------
    def set_weights(self, version: int) -> None:
        """The actor model holds `version` now; the first version ends random play."""
        self.version = version
        if self.sp is not None and self.sp.mode == "random":
            self._flush_unfinished()
            self.sp.close()
            self.sp = None
        if self.sp is not None:
            self.sp.set_model(self.actor_model, version)

    def _new_self_play(self) -> SelfPlay:
        cfg, train = self.cfg, self.version >= 1
        seed = cfg.train.seed + (1000 if train else 1) + self.seed_offset
        sp = SelfPlay(cfg, self.spec, self.actor_model if train else None,
                      num_envs=cfg.actor.num_envs, seed=seed, mode="train" if train else "random",
                      actor_run_id=f"inline-{seed}")
        if train:
            sp.set_model(self.actor_model, self.version)
        return sp

    def _play_move(self) -> None:
        if self.sp is None:
            self.sp = self._new_self_play()
            self.actor_model.eval()
        stats, segs = self.sp.play_move()
        self.played += stats.env_steps
        self._insert(segs)
        for _, ret, _ in stats.finished:
            self.recent_returns.append(ret)
            self.episodes += 1
        del self.recent_returns[:-100]

    def _flush_unfinished(self) -> None:
        """Random play's unfinished episodes go into the replay too (their rows are data)."""
        sp = self.sp
        self._insert([sp._flush(i, ends=False, terminated=False)
                      for i in range(sp.num_envs) if sp.rows[i].actions])

    def _insert(self, segs: list[Segment]) -> None:
        for seg in segs:
            before = self.replay.num_transitions
            n = int(np.count_nonzero(seg.actions >= 0))
            self.replay.add(seg, n)
            self.limiter.insert(n, evicted=before + n - self.replay.num_transitions)


class ModelCopyPublisher:
    """A `learner.loop.WeightsPublisher`: copies the learner's weights into the actors' model."""

    def __init__(self, source: InlineReplaySource) -> None:
        self.source = source

    def publish(self, version: int, model: torch.nn.Module, learner_step: int,
                env_steps: float) -> None:
        with torch.no_grad():
            self.source.actor_model.load_state_dict(model.state_dict())
        self.source.set_weights(version)

    def close(self) -> None:
        pass


def inline_loop(cfg: RunConfig, run_dir: str | Path, *, log: Callable[[str], None] = say,
                stop: Stop | None = None) -> TrainingLoop:
    """The training loop wired for one process (config.json and env_spec.json written first)."""

    torch.set_num_threads(cfg.torch_threads)
    spec = make_spec(cfg.env)  # refuses unknown ids / impossible grids before anything
    run_dir = Path(run_dir)
    cfg.write(run_dir)
    (run_dir / "env_spec.json").write_text(json.dumps({
        "env_id": spec.env_id, "obs_mode": spec.obs_mode,
        "frame_shape": list(spec.frame_shape), "frame_stack": spec.frame_stack,
        "act_dim": spec.act_dim, "num_actions": spec.num_actions, "bins": spec.bins,
        "action_table": None if spec.action_table is None else spec.action_table.tolist()},
        indent=1))
    actor_model = build_model(spec, cfg.model, cfg.train.value_scale)
    source = InlineReplaySource(cfg, spec, actor_model)

    eval_model = None  # a CPU copy when the learner trains elsewhere (device=cuda): the
    # search and the environments run on the CPU

    if stop is None:
        stop = StopFlag().install(log=log, what="after this move")

    def cpu_model(model: torch.nn.Module) -> torch.nn.Module:
        nonlocal eval_model
        if next(model.parameters()).device.type != "cpu":
            if eval_model is None:
                eval_model = build_model(spec, cfg.model, cfg.train.value_scale).eval()
            eval_model.load_state_dict(model.state_dict())
            model = eval_model
        return model

    def run_evaluation(model: torch.nn.Module, i: int) -> list[float]:
        return evaluate(cfg, spec, cpu_model(model), cfg.eval.episodes, seed=eval_seed(i),
                        stop=stop)

    def run_prior(model: torch.nn.Module, i: int) -> list[float]:
        # the search's episodes' seeds: the same starts, played with no search
        return evaluate(cfg, spec, cpu_model(model), cfg.eval.prior_episodes,
                        seed=eval_seed(i), stop=stop, mode="prior")
    return TrainingLoop(cfg, spec, run_dir, source, ModelCopyPublisher(source), log=log,
                        stop=stop, evaluate=run_evaluation, evaluate_prior=run_prior,
                        eval_video=_eval_video, role="inline",
                        policy_search=policy_search(cfg, spec)
                        if cfg.train.reanalyse_policy_fraction > 0 else None)

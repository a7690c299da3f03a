"""Inline training: self-play, replay and learner wired together in one process.

The same components the distributed runtime runs in separate processes (actor.self_play.SelfPlay,
replay.buffer.ReplayBuffer, learner.trainer.Learner), interleaved in one loop, the way Acme's
single-process runner and Sample Factory's serial mode do. Used for debugging and for the
learning checks.

Phases: bootstrap (random actions until `train.bootstrap_samples` transitions, paper Sec. IV),
pretraining of VAE and dynamics on them (l_h + l_g), then search-driven self-play with
`train.updates_per_env_step` learner updates per transition, greedy evaluations every
`eval.every_updates` updates, checkpoints every `checkpoint_every_updates`.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch

from actor.self_play import SelfPlay, evaluate
from learner.checkpoint import learner_payload, load_latest, restore_learner, save_checkpoint
from learner.trainer import Learner
from replay.buffer import ReplayBuffer
from shared.config import ConfigError, RunConfig
from shared.envs import EnvSpec, make_spec
from shared.metrics import MetricsWriter, Progress, TeeWriter, TensorBoardWriter


def make_replay(cfg: RunConfig, spec: EnvSpec) -> ReplayBuffer:
    return ReplayBuffer(cfg.train.replay_capacity, spec.frame_shape, spec.frame_dtype,
                        spec.num_actions, policy_entries=cfg.search.simulations,
                        frame_stack=spec.frame_stack)


class InlineTrainer:
    def __init__(self, cfg: RunConfig, run_dir: str | Path, log=print) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.log = log
        torch.set_num_threads(cfg.torch_threads)
        self.spec = make_spec(cfg.env)  # refuses unknown ids / impossible grids before anything
        cfg.write(self.run_dir)
        (self.run_dir / "env_spec.json").write_text(json.dumps({
            "env_id": self.spec.env_id, "obs_mode": self.spec.obs_mode,
            "frame_shape": list(self.spec.frame_shape), "frame_stack": self.spec.frame_stack,
            "act_dim": self.spec.act_dim, "num_actions": self.spec.num_actions,
            "action_table": self.spec.action_table.tolist()}, indent=1))
        self.learner = Learner(cfg, self.spec)
        self.replay = make_replay(cfg, self.spec)
        # every row to metrics.csv and to TensorBoard (<run_dir>/tb); closed with the metrics
        self.metrics = TeeWriter(MetricsWriter(self.run_dir), TensorBoardWriter(self.run_dir / "tb"))
        self.rng = np.random.default_rng(cfg.train.seed)
        self.env_steps = 0
        self.episodes = 0
        self.recent_returns: list[float] = []
        self.evals: list[dict] = []
        self.t0 = time.time()
        self.stop_requested = False
        self.wall_offset = 0.0
        resumed = load_latest(self.run_dir)
        if resumed is not None:
            path, payload = resumed
            try:
                extra = restore_learner(self.learner, payload)
            except (RuntimeError, KeyError, ValueError) as e:
                raise ConfigError(
                    f"checkpoint {path} does not fit this config's model (it was written with "
                    f"config {payload.get('config_hash')}, this run is {cfg.config_hash()}): "
                    f"{str(e).splitlines()[0]}; use another --run-dir") from None
            self.env_steps = int(extra.get("env_steps", 0))
            self.wall_offset = float(extra.get("wall_s", 0.0))
            self.log(f"[inline] resumed from {path} at learner step {self.learner.step}")

    # ------------------------------------------------------------------------------------------
    def wall(self) -> float:
        return self.wall_offset + time.time() - self.t0

    def _sample(self):
        t = self.cfg.train
        return self.replay.sample(t.batch_size, t.unroll_steps, t.td_steps, t.discount, self.rng)

    def _ingest(self, segments) -> None:
        for seg in segments:
            self.replay.add(seg)

    def _row(self, phase: str, extra: dict | None = None) -> dict:
        row = {"wall_s": self.wall(), "phase": phase, "learner/step": self.learner.step,
               "actor/env_steps": self.env_steps, "actor/episodes": self.episodes,
               "replay/transitions": self.replay.num_transitions}
        if self.recent_returns:
            row["actor/episode_return"] = float(np.mean(self.recent_returns[-20:]))
        row.update(extra or {})
        return row

    def checkpoint(self) -> Path:
        return save_checkpoint(self.run_dir, self.learner.step, learner_payload(
            self.learner, {"env_steps": self.env_steps, "wall_s": self.wall()}),
            keep=self.cfg.keep_checkpoints)

    def run_eval(self) -> dict:
        cfg = self.cfg
        self.learner.model.eval()
        rets = evaluate(cfg, self.spec, self.learner.model, cfg.eval.episodes,
                        seed=10_000 + 97 * len(self.evals))
        ev = {"eval/return_mean": float(np.mean(rets)), "eval/return_max": float(np.max(rets)),
              "eval/return_min": float(np.min(rets)), "eval/weights_version": self.learner.step}
        self.evals.append(ev)
        self.metrics.write(self._row("eval", ev))
        self.log(f"[eval] step {self.learner.step} env_steps {self.env_steps} "
                 f"wall {self.wall() / 60:.1f} min: mean {ev['eval/return_mean']:.1f} "
                 f"max {ev['eval/return_max']:.1f}")
        return ev

    # ------------------------------------------------------------------------------------------
    def bootstrap(self) -> None:
        """Random play to `bootstrap_samples` transitions, then pretrain h and g on them."""
        cfg = self.cfg
        n = cfg.train.bootstrap_samples
        if n <= 0 or self.learner.step > 0:
            return
        sp = SelfPlay(cfg, self.spec, None, num_envs=cfg.actor.num_envs, seed=cfg.train.seed + 1,
                      mode="random", actor_run_id="bootstrap")
        prog = Progress(n, "bootstrap: random play")
        while self.replay.num_transitions < n:
            stats, segs = sp.play_move()
            self._ingest(segs)
            prog.update(self.replay.num_transitions)
        for i in range(sp.num_envs):  # flush the unfinished episodes too
            if sp.rows[i].actions:
                self._ingest([sp._flush(i, ends=False, terminated=False)])
        sp.close()
        prog.close()
        prog = Progress(cfg.train.pretrain_steps, "bootstrap: pretrain VAE + dynamics")
        for i in range(cfg.train.pretrain_steps):
            m = self.learner.update(self._sample(), pretrain=True)
            prog.update(i + 1, f"loss {m['learner/loss/total']:.3f}")
            if (i + 1) % 100 == 0 or i + 1 == cfg.train.pretrain_steps:
                self.metrics.write(self._row("pretrain", m))
        prog.close()
        self.log(f"[inline] bootstrap done: {self.replay.num_transitions} random transitions, "
                 f"{cfg.train.pretrain_steps} pretraining updates")

    def train(self) -> dict:
        cfg = self.cfg
        self.bootstrap()
        self.learner.model.eval()
        sp = SelfPlay(cfg, self.spec, self.learner.model, num_envs=cfg.actor.num_envs,
                      seed=cfg.train.seed + 1000 + self.learner.step, mode="train",
                      actor_run_id=f"inline-{self.learner.step}")
        self._publish(sp)
        budget_steps = cfg.max_env_steps or None
        budget_wall = cfg.max_wall_seconds or None
        budget_updates = cfg.train.training_steps
        total = (budget_wall if budget_wall else
                 budget_steps if budget_steps else budget_updates)
        prog = Progress(total, "train")
        search_env_steps = 0
        last_log, last_eval_step, last_eval_wall = time.time(), self.learner.step, self.wall()
        last_ckpt = self.learner.step
        window = {"t": time.time(), "steps": self.env_steps, "updates": self.learner.step,
                  "search": 0.0, "env": 0.0}
        m: dict = {}
        # SIGINT (Ctrl-C) and SIGTERM (kill, a job scheduler) both stop after this move, with a
        # last checkpoint and the summary written
        prev = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            while not self.stop_requested:
                if budget_steps and self.env_steps >= budget_steps:
                    break
                if budget_wall and self.wall() >= budget_wall:
                    break
                if self.learner.step >= budget_updates:
                    break
                self.learner.model.eval()
                self._publish(sp)
                stats, segs = sp.play_move()
                self._ingest(segs)
                self.env_steps += stats.env_steps
                if self.replay.num_transitions >= cfg.train.batch_size:
                    # (after a resume the replay starts empty: refill before updating)
                    search_env_steps += stats.env_steps
                for _, ret, _ in stats.finished:
                    self.recent_returns.append(ret)
                    self.episodes += 1
                target_updates = int(search_env_steps * cfg.train.updates_per_env_step)
                while self._updates_since_start(sp) < target_updates:
                    m = self.learner.update(self._sample())
                if self.learner.step - last_eval_step >= cfg.eval.every_updates or (
                        cfg.eval.every_seconds and self.wall() - last_eval_wall >= cfg.eval.every_seconds):
                    self.run_eval()
                    last_eval_step, last_eval_wall = self.learner.step, self.wall()
                if self.learner.step - last_ckpt >= cfg.checkpoint_every_updates:
                    self.checkpoint()
                    last_ckpt = self.learner.step
                now = time.time()
                if now - last_log >= 10.0:
                    dt = now - window["t"]
                    perf = {"perf/env_steps_per_s": (self.env_steps - window["steps"]) / dt,
                            "perf/updates_per_s": (self.learner.step - window["updates"]) / dt,
                            "perf/search_frac": (sp.timing["search"] - window["search"]) / dt}
                    self.metrics.write(self._row("train", {**m, **perf}))
                    window = {"t": now, "steps": self.env_steps, "updates": self.learner.step,
                              "search": sp.timing["search"], "env": sp.timing["env"]}
                    last_log = now
                done = (self.wall() if budget_wall else self.env_steps if budget_steps
                        else self.learner.step)
                ret = f"return {np.mean(self.recent_returns[-20:]):.1f}" if self.recent_returns else ""
                prog.update(done, f"step {self.learner.step} env {self.env_steps} {ret}")
        finally:
            for sig, handler in prev.items():
                signal.signal(sig, handler)
            prog.close()
            sp.close()
        final_eval = self.run_eval()
        path = self.checkpoint()
        self.log(f"[inline] stopped at learner step {self.learner.step}, {self.env_steps} env steps, "
                 f"{self.wall() / 60:.1f} min; checkpoint {path}")
        self.metrics.close()
        best = max((e["eval/return_mean"] for e in self.evals), default=float("nan"))
        return {"learner_step": self.learner.step, "env_steps": self.env_steps,
                "final_eval": final_eval, "best_eval_mean": best, "checkpoint": str(path),
                "run_dir": str(self.run_dir)}

    def _publish(self, sp: SelfPlay) -> None:
        """Inline, the actor plays with the learner's own model: the weights version is the
        update count, so policy lag is measured in updates."""
        self.learner.weights_version = self.learner.step
        sp.set_model(self.learner.model, self.learner.weights_version)

    def _updates_since_start(self, sp: SelfPlay) -> int:
        if not hasattr(self, "_search_start_step"):
            self._search_start_step = self.learner.step
        return self.learner.step - self._search_start_step

    def _on_signal(self, signum, frame) -> None:
        if self.stop_requested:
            sys.exit(130)
        self.log(f"[inline] {signal.Signals(signum).name}: stopping after this move (again to abort)")
        self.stop_requested = True

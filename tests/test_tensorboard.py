"""TensorBoard: the learner service and the inline trainer write every metrics row into
<run_dir>/tb event files (each loss term, throughput, policy lag, eval returns), and the learner
adds the latent-view and imagined-trajectory pictures every --tb-images-every steps. Read back
with tensorboard's EventAccumulator, as TensorBoard itself reads them."""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from shared.config import preset


class NoStop:
    set = False

LOSS_TAGS = {"learner/loss/total", "learner/loss/value", "learner/loss/policy",
             "learner/loss/reward", "learner/loss/latent_nll", "learner/loss/recon"}


def _events(tb_dir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    assert list(tb_dir.glob("events.out.tfevents.*")), f"no events file in {tb_dir}"
    acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


def test_inline_run_writes_scalars_to_tensorboard(tmp_path):
    from launch.inline import inline_loop

    cfg = preset("smoke")
    cfg = replace(cfg, env=replace(cfg.env, obs_mode="state"),
                  train=replace(cfg.train, training_steps=12, bootstrap_samples=16,
                                pretrain_steps=2),
                  eval=replace(cfg.eval, every_updates=1000), max_env_steps=200,
                  checkpoint_every_updates=1000)
    inline_loop(cfg, tmp_path, log=lambda s: None, stop=NoStop()).run()
    tags = set(_events(tmp_path / "tb").Tags()["scalars"])
    assert LOSS_TAGS <= tags, sorted(tags)
    assert {"eval/return_mean", "learner/policy_lag", "replay/transitions"} <= tags, sorted(tags)


def test_learner_service_writes_scalars_eval_returns_and_pictures(tmp_path):
    from actor.self_play import SelfPlay
    from explain.pictures import tensorboard_images
    from learner.service import learner_loop
    from replay.client import ReplayClient
    from replay.server import ReplayServer
    from shared.envs import make_spec
    from shared.metrics import EvalRecord, EvalWriter

    cfg = preset("smoke")  # pixels, the lucid model: pictures exist
    spec = make_spec(cfg.env)
    run_dir = tmp_path / "run"
    srv = ReplayServer(cfg, spec, "tcp://127.0.0.1:*", tmp_path / "replay", fsync="none",
                       samples_per_insert=0, min_size_to_sample=1, stats_every_s=3600,
                       log=lambda s: None)
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_ms": 20}, daemon=True)
    thread.start()
    try:
        actor = ReplayClient(srv.address, "actor", cfg.config_hash(), "tb-actor")
        sp = SelfPlay(cfg, spec, None, num_envs=2, seed=0, mode="random",
                      actor_run_id="tb-actor")
        sent = transitions = 0
        while transitions < 2 * cfg.train.bootstrap_samples:
            for seg in sp.play_move()[1]:
                actor.send_segment(seg)
                sent, transitions = sent + 1, transitions + seg.num_transitions
        sp.close()
        acked = 0
        while acked < sent:
            acked += len(actor.recv_acks(5000))
        actor.close()
        ev = EvalWriter(run_dir)  # what the evaluator process writes beside the learner
        ev.write(EvalRecord(weights_version=1, learner_step=5, env_steps=100.0, return_mean=7.5,
                            return_max=9.0, return_min=6.0, episodes=1, wall_s=1.0, eval_s=0.5,
                            time_unix=0.0))
        ev.close()
        loop = learner_loop(cfg, run_dir, srv.address, bind=None, steps=12,
                            metrics_every_s=0.2, tb_images_every=10, log=lambda s: None,
                            pictures=tensorboard_images,
                            stop=NoStop())
        assert loop.run()["learner_step"] == 12
    finally:
        srv.stop()
        thread.join(10)
        srv.close()
    acc = _events(run_dir / "tb")
    tags = set(acc.Tags()["scalars"])
    assert LOSS_TAGS <= tags, sorted(tags)
    assert {"learner/policy_lag", "perf/updates_per_s", "learner/starvation_frac",
            "eval/return_mean"} <= tags, sorted(tags)
    assert [e.value for e in acc.Scalars("eval/return_mean")] == [7.5]
    steps = [e.step for e in acc.Scalars("learner/loss/total")]
    assert steps == sorted(steps) and steps[0] == cfg.train.pretrain_steps and len(steps) >= 2
    images = set(acc.Tags()["images"])
    assert {"explain/latent", "explain/imagine"} <= images, sorted(images)
    img = acc.Images("explain/latent")[0]
    assert img.step == 10 and img.width > 50 and img.height > 50
    assert np.isfinite(acc.Scalars("learner/loss/total")[-1].value)

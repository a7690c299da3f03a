"""`lucidzero play`: on checkpoints trained through the real CLI (InvertedPendulum from pixels and
from state, Hopper from state; tiny budgets), the MP4 is H.264, reads back with one frame per
step played at the documented size, its episodes are the evaluation's own, the report's <video>
plays it in headless Chromium (duration and size read from the element, a screenshot taken),
inline training puts the clip into TensorBoard when eval.video_steps asks, and bad input gets
a clear error.

The three runs are trained once per module (~25 s together); the muzero checkpoint is an
untrained model saved directly (it only has to draw its "no decoder" panel).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from explain.play import FRAME_H, FRAME_W  # noqa: E402
from explain.video import read_video  # noqa: E402
from launch.cli import main as cli_main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# name -> the smoke preset's overrides; budgets small enough to train in seconds
RUNS = {
    "ip-pixels": ["eval.video_steps=6"],  # also checks the TensorBoard clip of inline training
    # also checks the evaluation's episodes with no search (eval.prior_episodes)
    "ip-state": ["env.obs_mode=state", "eval.prior_episodes=2"],
    "hopper-state": ["env.env_id=Hopper-v5", "env.obs_mode=state", "env.max_episode_steps=30"],
}


def _train(run_dir: Path, sets: list[str]) -> Path:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "launch.cli", "train", "--inline", "--preset", "smoke",
           "--run-dir", str(run_dir), "--set", "max_env_steps=150",
           "--set", "train.training_steps=40"]
    for s in sets:
        cmd += ["--set", s]
    out = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert list((run_dir / "checkpoints").glob("ckpt-*.pt"))
    return run_dir


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("play")
    return {name: _train(base / name, sets) for name, sets in RUNS.items()}


def cli(capsys, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli_main(list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(RUNS))
def test_play_mp4_reads_back_and_episodes_are_the_evaluations(runs, name, capsys, tmp_path):
    from actor.self_play import evaluate
    from explain.common import load_run

    video = tmp_path / "clip.mp4"
    rc, out, err = cli(capsys, "play", "--run-dir", str(runs[name]), "--episodes", "2",
                       "--seed", "3", "--video", str(video))
    assert rc == 0, err
    summary = json.loads((tmp_path / "clip.json").read_text())
    info, frames = read_video(video, keep=(0,))
    assert info.codec == "h264"
    assert (info.width, info.height) == (FRAME_W, FRAME_H) == (1136, 240)
    lengths = [e["length"] for e in summary["episodes"]]
    assert len(lengths) == 2 and all(e["ended"] for e in summary["episodes"])
    assert info.frames == sum(lengths) == summary["frames"] == summary["steps"]
    assert info.fps == pytest.approx(30.0)
    # printed at the end, and the same as in the JSON
    for i, e in enumerate(summary["episodes"]):
        assert f"episode {i + 1}: return {e['return']:.2f}, length {e['length']}" in out
    assert json.loads(out.strip().splitlines()[-1])["return_mean"] == pytest.approx(
        summary["return_mean"])
    # the first episode is the one the evaluation plays with that seed
    loaded = load_run(runs[name])
    assert evaluate(loaded.cfg, loaded.spec, loaded.model, 1, seed=3)[0] == pytest.approx(
        summary["episodes"][0]["return"])
    # the world panel holds a rendered scene, not a blank
    world = frames[0][42:42 + 192, 4:4 + 192]
    assert world.std() > 5.0


@pytest.mark.parametrize("name", list(RUNS))
def test_report_video_plays_in_headless_chromium(runs, name, capsys, tmp_path):
    rc, out, err = cli(capsys, "play", "--run-dir", str(runs[name]), "--max-steps", "40")
    assert rc == 0, err
    rc, out, err = cli(capsys, "explain", "report", "--run-dir", str(runs[name]), "--gather-only")
    assert rc == 0, err
    page = runs[name] / "explain" / "report.html"
    assert "<video src='play.mp4'" in page.read_text()
    frames = json.loads((page.parent / "play.json").read_text())["frames"]
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (launch/setup.sh installs it as root); the page "
                    "and the MP4 were checked above")
    common = [browser, "--headless=new", "--disable-gpu", "--no-sandbox",
              "--virtual-time-budget=10000"]
    dom = subprocess.run([*common, "--dump-dom", page.resolve().as_uri()], capture_output=True,
                         text=True, timeout=90)
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = dom.stdout[dom.stdout.find("<body"):].split(">", 1)[0]
    assert 'data-videos-failed=""' in body and "data-js-error" not in body, body
    videos = body.split('data-videos="', 1)[1].split('"', 1)[0].split()
    assert len(videos) == 1, body
    src, duration, size = videos[0].split(":")
    assert src == "play.mp4" and size == f"{FRAME_W}x{FRAME_H}"
    assert float(duration) == pytest.approx(frames / 30.0, abs=0.05)
    shot = tmp_path / "report.png"
    res = subprocess.run([*common, "--window-size=1300,900", f"--screenshot={shot}",
                          page.resolve().as_uri()], capture_output=True, text=True, timeout=90)
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    import cv2

    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (900, 1300) and img.std() > 5.0


def test_report_keeps_a_video_of_its_checkpoint_and_remakes_others(runs, capsys):
    from explain.common import load_run
    from launch.explain import report_video

    run = runs["ip-state"]
    loaded = load_run(run)
    out = run / "explain"
    out.mkdir(exist_ok=True)
    for f in ("play.mp4", "play.json"):
        (out / f).unlink(missing_ok=True)
    first = report_video(loaded, 7, 0)  # none yet: made, at most 7 steps
    made = json.loads(first[1].read_text())
    assert made["frames"] <= 7 and read_video(first[0])[0].frames == made["frames"]
    stamp = first[0].stat().st_mtime_ns
    assert report_video(loaded, 7, 0) == first and first[0].stat().st_mtime_ns == stamp
    made["checkpoint"] = "another.pt"
    first[1].write_text(json.dumps(made))
    report_video(loaded, 3, 0)  # made with another checkpoint: made anew
    assert json.loads(first[1].read_text())["frames"] <= 3


def test_inline_training_puts_the_clip_into_tensorboard(runs):
    from PIL import Image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(runs["ip-pixels"] / "tb"), size_guidance={"images": 0})
    acc.Reload()
    assert "eval/video" in acc.Tags()["images"]
    clips = acc.Images("eval/video")
    assert clips and all(c.width == FRAME_W and c.height == FRAME_H for c in clips)
    gif = Image.open(io.BytesIO(clips[-1].encoded_image_string))
    assert gif.format == "GIF" and 1 <= gif.n_frames <= 6
    assert "eval/video_s" in acc.Tags()["scalars"]


def test_muzero_baseline_plays_without_a_model_view(tmp_path, capsys):
    from learner.checkpoint import learner_payload, save_checkpoint
    from learner.trainer import Learner
    from shared.config import load_config
    from shared.envs import make_spec

    cfg = load_config("smoke", None, ["model.kind=muzero", "env.obs_mode=state"])
    cfg.write(tmp_path)
    save_checkpoint(tmp_path, 0, learner_payload(Learner(cfg, make_spec(cfg.env))))
    rc, out, err = cli(capsys, "play", "--run-dir", str(tmp_path), "--max-steps", "5")
    assert rc == 0, err
    info, _ = read_video(tmp_path / "explain" / "play.mp4")
    assert info.frames == json.loads((tmp_path / "explain" / "play.json").read_text())["frames"]
    assert 1 <= info.frames <= 5


def test_bad_input_is_named(tmp_path, capsys, runs):
    rc, _, err = cli(capsys, "play", "--run-dir", str(tmp_path / "nowhere"))
    assert rc == 2 and "run directory" in err and "does not exist" in err
    rc, _, err = cli(capsys, "play", "--run-dir", str(tmp_path))
    assert rc == 2 and "no readable checkpoint" in err
    rc, _, err = cli(capsys, "play", "--run-dir", str(runs["ip-state"]), "--checkpoint",
                     str(tmp_path / "missing.pt"))
    assert rc == 2 and "missing.pt" in err and "does not exist" in err
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    rc, _, err = cli(capsys, "play", "--run-dir", str(runs["ip-state"]), "--checkpoint", str(junk))
    assert rc == 2 and "junk.pt" in err and "not a readable checkpoint" in err
    rc, _, err = cli(capsys, "play", "--run-dir", str(runs["ip-state"]), "--episodes", "0",
                     "--video", str(tmp_path / "x.avi"))
    assert rc == 2 and "--episodes 0" in err and "x.avi" in err


def test_set_plays_another_search_and_only_the_search_can_be_changed(runs, capsys, tmp_path,
                                                                    monkeypatch):
    from dataclasses import replace

    import explain.play as play_mod
    from actor.self_play import evaluate
    from explain.common import load_run

    seen = []  # the search config of every SelfPlay the CLI plays with
    real = play_mod.SelfPlay

    def spy(cfg, *a, **k):
        seen.append(cfg.search)
        return real(cfg, *a, **k)

    monkeypatch.setattr(play_mod, "SelfPlay", spy)
    loaded = load_run(runs["ip-state"])
    assert loaded.cfg.search.simulations != 3
    rc, out, err = cli(capsys, "play", "--run-dir", str(runs["ip-state"]), "--episodes", "2",
                       "--seed", "3", "--set", "search.simulations=3", "--video",
                       str(tmp_path / "s.mp4"))
    assert rc == 0, err
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["search_overrides"] == {"search.simulations": "3"}
    assert [s.simulations for s in seen] == [3]
    assert seen[0] == replace(loaded.cfg.search, simulations=3)  # nothing else changed
    # the episodes are the evaluation's with that search
    cfg = replace(loaded.cfg, search=replace(loaded.cfg.search, simulations=3))
    assert evaluate(cfg, loaded.spec, loaded.model, 2, seed=3) == pytest.approx(
        [e["return"] for e in summary["episodes"]])
    # without --set: the run's own search, recorded as no overrides
    rc, _, err = cli(capsys, "play", "--run-dir", str(runs["ip-state"]), "--max-steps", "3",
                     "--video", str(tmp_path / "d.mp4"))
    assert rc == 0, err
    assert json.loads((tmp_path / "d.json").read_text())["search_overrides"] == {}
    assert seen[-1] == loaded.cfg.search
    # refused before anything plays, each with the reason named
    for pair, says in (("train.lr=3e-4", "only search.* fields"),
                       ("model.latent_dim=8", "only search.* fields"),
                       ("search.simulatons=3", "unknown config field 'search.simulatons'"),
                       ("search.simulations=0", "search.simulations"),
                       ("search.simulations", "expected section.field=value")):
        n = len(seen)
        rc, _, err = cli(capsys, "play", "--run-dir", str(runs["ip-state"]), "--set", pair,
                         "--video", str(tmp_path / "r.mp4"))
        assert rc == 2 and says in err, (pair, err)
        assert len(seen) == n


def test_train_mode_plays_the_training_noise_and_values_are_summarised(runs, capsys, tmp_path):
    from dataclasses import replace

    import numpy as np

    from explain.common import load_run
    from explain.play import Player, record_play, value_summary

    loaded = load_run(runs["ip-state"])
    # every actuator's bin redrawn at every move: the training play cannot be the greedy one
    cfg = replace(loaded.cfg, search=replace(loaded.cfg.search, actuator_epsilon=1.0))
    p = Player(cfg=cfg, spec=loaded.spec, model=loaded.model, title="t")
    greedy = record_play(p, 4, seed=5, max_steps=25)
    noisy = record_play(p, 4, seed=5, max_steps=25, mode="train")
    moves = [[s.action for ep in eps for s in ep.steps] for eps in (greedy, noisy)]
    n = min(map(len, moves))
    assert n >= 10 and moves[0][:n] != moves[1][:n]
    # the summary's means are the steps' own; the real values are the discounted returns
    ep = noisy[0]
    gamma = cfg.train.discount
    rewards = [s.reward for s in ep.steps]
    real = [sum(gamma ** (k - t) * rewards[k] for k in range(t, len(rewards)))
            for t in range(len(rewards))]
    v = value_summary(ep)
    assert v["real_value_mean"] == pytest.approx(np.mean(real))
    assert v["net_value_mean"] == pytest.approx(np.mean([s.net_value for s in ep.steps]))
    assert v["root_value_mean"] == pytest.approx(np.mean([s.root_value for s in ep.steps]))
    assert v["net_to_real"] == pytest.approx(v["net_value_mean"] / v["real_value_mean"])
    with pytest.raises(ValueError, match="mode 'greedy'"):
        record_play(p, 1, mode="greedy")
    # through the CLI: the mode is in the JSON, the values on each episode's line
    rc, out, err = cli(capsys, "play", "--run-dir", str(runs["ip-state"]), "--mode", "train",
                       "--max-steps", "10", "--video", str(tmp_path / "t.mp4"))
    assert rc == 0, err
    summary = json.loads((tmp_path / "t.json").read_text())
    assert summary["mode"] == "train"
    e = summary["episodes"][0]
    assert f"network {e['net_value_mean']:.1f}, search root {e['root_value_mean']:.1f}" in out
    with pytest.raises(SystemExit):
        cli(capsys, "play", "--run-dir", str(runs["ip-state"]), "--mode", "greedy")


def test_a_q_head_is_summarised_beside_the_values(runs):
    """With a Q head, each step of a played episode holds Q(root latent, move played) as the
    search's model gives it, and the summary its mean and ratio to the real return; without
    one there is no Q in either."""
    from dataclasses import replace

    import numpy as np
    import torch

    from explain.common import load_run
    from explain.play import Player, record_play, value_summary
    from shared.models import build_model

    loaded = load_run(runs["ip-state"])
    assert "q_value_mean" not in value_summary(record_play(
        Player(cfg=loaded.cfg, spec=loaded.spec, model=loaded.model, title="t"), 1,
        max_steps=5)[0])
    cfg = replace(loaded.cfg, model=replace(loaded.cfg.model, q_head=True))
    model = build_model(loaded.spec, cfg.model, cfg.train.value_scale)
    model.load_state_dict(loaded.model.state_dict(), strict=False)  # a fresh Q head beside
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.q_net.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.3)
    model.eval()
    seen: list[tuple[int, float]] = []
    real_q = model.q_inference

    def spy(state, action):
        q = real_q(state, action)
        seen.append((int(action[0]), float(q[0])))
        return q

    model.q_inference = spy
    ep = record_play(Player(cfg=cfg, spec=loaded.spec, model=model, title="t"), 1,
                     max_steps=12)[0]
    assert [(s.action, s.q_value) for s in ep.steps] == seen and len(seen) == ep.length
    assert len({round(q, 6) for _, q in seen}) > 1
    v = value_summary(ep)
    assert v["q_value_mean"] == pytest.approx(np.mean([q for _, q in seen]))
    assert v["q_to_real"] == pytest.approx(v["q_value_mean"] / v["real_value_mean"])


def _dominant_action_model(loaded, bins_wanted):
    """The run's model with its policy head's output made constant: each actuator's bin
    `bins_wanted[i]` far the most probable (a factorized head), or the joint action of those
    bins (a joint head); (model, that action's index)."""
    import copy

    import torch

    from shared.envs import grid_index

    model = copy.deepcopy(loaded.model)
    spec = loaded.spec
    target = grid_index(np.asarray(bins_wanted), spec.bins)
    out = model.prediction.out
    n_policy = out.out_features - model.value_width
    with torch.no_grad():
        out.weight[:n_policy] = 0.0
        out.bias[:n_policy] = 0.0
        if model.factorized:
            bias = out.bias[:n_policy].view(spec.act_dim, spec.bins)
            bias[torch.arange(spec.act_dim), torch.as_tensor(bins_wanted)] = 10.0
        else:  # a joint head's logits are indexed by the action index
            out.bias[target] = 10.0
    model.eval()
    return model, target


def _constant_action_returns(cfg, spec, action, seeds):
    """Episodes of one action held throughout, stepped on LucidEnv directly: (returns, lengths)."""
    from shared.envs import LucidEnv

    rets, lengths = [], []
    for seed in seeds:
        env = LucidEnv(cfg.env, spec, seed=seed)
        env.reset()
        total, n, done = 0.0, 0, False
        while not done:
            _, r, term, trunc = env.step(action)
            total, n, done = total + r, n + 1, term or trunc
        env.close()
        rets.append(total)
        lengths.append(n)
    return rets, lengths


def test_prior_mode_plays_the_policy_heads_most_probable_action(runs, capsys, tmp_path):
    """Mode `prior` plays no search: on a model whose policy head puts one action far above
    the rest, every move is that action, and the episodes' returns are those of the action held
    on the real simulator (the evaluation's `mode="prior"` and `lucidzero play --mode prior`
    alike). In mode `eval` each step says whether the search's move was that action."""
    from dataclasses import replace

    from actor.self_play import SelfPlay, evaluate
    from explain.common import load_run
    from explain.play import Player, record_play, value_summary
    from shared.models import build_model

    loaded = load_run(runs["hopper-state"])
    cfg, spec = loaded.cfg, loaded.spec
    wanted = [spec.bins - 1, 0, 1][:spec.act_dim]
    assert not loaded.model.factorized  # the run's joint head; a factorized one below
    model, target = _dominant_action_model(loaded, wanted)
    assert list(spec.action_bins(target)) == wanted
    fcfg = replace(cfg, model=replace(cfg.model, policy_head="factorized"))
    fac = replace(loaded, cfg=fcfg, model=build_model(spec, fcfg.model, cfg.train.value_scale))
    fmodel, ftarget = _dominant_action_model(fac, wanted)
    assert fmodel.factorized and ftarget == target
    for c, m in ((cfg, model), (fcfg, fmodel)):
        sp = SelfPlay(c, spec, m, num_envs=1, seed=4, mode="prior")
        segs = []
        while not segs:
            segs = sp.play_move()[1]
        sp.close()
        seg = segs[0]
        assert list(seg.actions[seg.actions >= 0]) == [target] * int((seg.actions >= 0).sum())
        # the rows' policies are the head's own: per-actuator marginals (each actuator's
        # bins summing to 1 / act_dim) for the factorized head's targets, joint otherwise
        top = np.exp(10.0) / (np.exp(10.0) + spec.bins - 1)
        if m.factorized:
            per = seg.policies[0].reshape(spec.act_dim, spec.bins) * spec.act_dim
            assert per[np.arange(spec.act_dim), wanted] == pytest.approx([top] * spec.act_dim)
        else:
            assert seg.policies[0].sum() == pytest.approx(1.0, abs=1e-5)
            assert seg.policies[0].argmax() == target
        assert np.isfinite(seg.root_values[0])
    p = Player(cfg=cfg, spec=spec, model=model, title="t")
    ep = record_play(p, 1, seed=4, mode="prior")[0]
    assert ep.ended and [s.action for s in ep.steps] == [target] * ep.length
    assert all(s.policy_mode and s.root_value == s.net_value for s in ep.steps)
    assert all(list(s.candidates) == [target] and s.num_candidates == 1 for s in ep.steps)
    rets, lengths = _constant_action_returns(cfg, spec, target, [4, 5])
    assert (ep.total_return, ep.length) == (pytest.approx(rets[0]), lengths[0])
    assert value_summary(ep)["policy_mode_frac"] == 1.0
    assert evaluate(cfg, spec, model, 2, seed=4, mode="prior") == pytest.approx(rets)
    with pytest.raises(ValueError, match="mode 'train'"):
        evaluate(cfg, spec, model, 1, seed=4, mode="train")
    searched = record_play(p, 1, seed=4, max_steps=15)[0]
    assert [s.policy_mode for s in searched.steps] == [s.action == target for s in searched.steps]
    assert value_summary(searched)["policy_mode_frac"] == pytest.approx(
        np.mean([s.action == target for s in searched.steps]))
    # through the CLI, with the run's own model
    rc, out, err = cli(capsys, "play", "--run-dir", str(runs["hopper-state"]), "--mode", "prior",
                       "--max-steps", "10", "--video", str(tmp_path / "p.mp4"))
    assert rc == 0, err
    summary = json.loads((tmp_path / "p.json").read_text())
    assert summary["mode"] == "prior" and summary["episodes"][0]["policy_mode_frac"] == 1.0
    assert "most probable action played at 100% of moves" in out


def test_evaluations_carry_the_no_search_return(runs):
    """eval.prior_episodes: each inline evaluation also plays that many episodes with no
    search, from the search episodes' seeds; the last row's mean is what the final
    checkpoint's policy head returns played so."""
    import csv

    from actor.self_play import evaluate
    from explain.common import load_run
    from shared.metrics import EvalRecord, eval_seed

    run = runs["ip-state"]
    rows = [EvalRecord.from_row(r) for r in csv.DictReader(open(run / "eval.csv"))]
    assert rows and all(np.isfinite(r.prior_return_mean) for r in rows)
    loaded = load_run(run)
    assert loaded.cfg.eval.prior_episodes == 2 and rows[-1].learner_step == loaded.step
    prior = evaluate(loaded.cfg, loaded.spec, loaded.model, 2, seed=eval_seed(len(rows) - 1),
                     mode="prior")
    assert rows[-1].prior_return_mean == pytest.approx(np.mean(prior))


def test_values_of_reads_the_episodes_with_another_runs_value_head(runs, capsys, tmp_path):
    # read with the player's own head, the episode's mean is the network's mean of its line,
    # got once per move in play and here in batches afterwards
    run = str(runs["ip-state"])
    rc, out, err = cli(capsys, "play", "--run-dir", run, "--max-steps", "20", "--seed", "3",
                       "--values-of", run, "--video", str(tmp_path / "v.mp4"))
    assert rc == 0, err
    e = json.loads((tmp_path / "v.json").read_text())["episodes"][0]
    v = e["values_of"][run]
    assert v["value_mean"] == pytest.approx(e["net_value_mean"], rel=1e-4, abs=1e-4)
    assert v["to_real"] == pytest.approx(e["net_to_real"], rel=1e-4, abs=1e-4)
    assert f"{run}'s value head on it {v['value_mean']:.1f}" in out
    # another run's head on observations it cannot read is refused before anything is played
    for other, what in ((runs["ip-pixels"], "observation mode"), (runs["hopper-state"], "env id")):
        rc, out, err = cli(capsys, "play", "--run-dir", run, "--max-steps", "5",
                           "--values-of", str(other), "--video", str(tmp_path / "x.mp4"))
        assert rc == 2 and what in err and str(other) in err, err
        assert not (tmp_path / "x.mp4").exists()

"""`lucidzero explain`: every picture is made from a real smoke checkpoint, is a valid image, and
the numbers in its JSON agree with the arrays saved beside it; the tree's red path is the
highest-return path and survives pruning; the HTML report loads in headless Chromium with every
picture decoded.

One checkpoint is trained through the real CLI per session (module fixture, ~20 s); the state-mode
and muzero checkpoints are untrained models saved directly (their pictures need no learning).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from launch.cli import main as cli_main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> Path:
    """A pixel smoke run trained through the real CLI (checkpoint, metrics.csv, eval.csv)."""
    run_dir = tmp_path_factory.mktemp("explain") / "smoke"
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "-m", "launch.cli", "train", "--inline", "--preset", "smoke",
         "--run-dir", str(run_dir), "--set", "max_env_steps=200"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert list((run_dir / "checkpoints").glob("ckpt-*.pt"))
    return run_dir


def _untrained_run(run_dir: Path, sets: list[str]) -> Path:
    """A run dir with config.json and one checkpoint of an untrained smoke model."""
    from learner.checkpoint import learner_payload, save_checkpoint
    from learner.trainer import Learner
    from shared.config import load_config
    from shared.envs import make_spec

    cfg = load_config("smoke", None, sets)
    cfg.write(run_dir)
    save_checkpoint(run_dir, 0, learner_payload(Learner(cfg, make_spec(cfg.env))))
    return run_dir


def explain(capsys, *args: str) -> tuple[int, list[Path], str]:
    """Run `lucidzero explain ...` in this process; (exit status, printed paths, stderr)."""
    capsys.readouterr()
    rc = cli_main(["explain", *args])
    out = capsys.readouterr()
    paths = [Path(line) for line in out.out.splitlines() if line.strip()]
    return rc, paths, out.err


def by_suffix(paths: list[Path], name: str) -> Path:
    hits = [p for p in paths if p.name == name]
    assert hits, f"{name} not among {paths}"
    assert hits[0].is_file()
    return hits[0]


def assert_image(path: Path, min_side: int = 200) -> np.ndarray:
    img = cv2.imread(str(path))
    assert img is not None, f"{path} is not a readable image"
    assert img.shape[0] >= min_side and img.shape[1] >= min_side and img.shape[2] == 3, img.shape
    assert img.std() > 1.0, f"{path} is blank"
    return img


def mse(a: np.ndarray, b: np.ndarray) -> float:
    a = a.astype(np.float64) / 255.0 if a.dtype == np.uint8 else a.astype(np.float64)
    return float(np.mean((a - b.astype(np.float64)) ** 2))


def psnr(m: float, peak: float) -> float:
    return float(10 * np.log10(peak**2 / max(m, 1e-10)))


# ----------------------------------------------------------------------------------------------


def test_latent_numbers_match_arrays(smoke_run, capsys):
    rc, paths, err = explain(capsys, "latent", "--run-dir", str(smoke_run), "--steps", "40",
                             "--samples", "6")
    assert rc == 0, err
    assert_image(by_suffix(paths, "latent.png"))
    data = json.loads(by_suffix(paths, "latent.json").read_text())
    arrays = np.load(by_suffix(paths, "latent.npz"))
    real, recon = arrays["real"], arrays["recon"]
    assert real.dtype == np.uint8 and real.shape == recon.shape and real.shape[-1] == 3
    assert len(data["samples"]) == real.shape[0] >= 2
    for i, s in enumerate(data["samples"]):
        m = mse(real[i], recon[i])
        assert s["mse"] == pytest.approx(m, rel=1e-6, abs=1e-12)
        assert s["psnr"] == pytest.approx(psnr(m, 1.0), rel=1e-6)
    assert data["mean_mse"] == pytest.approx(np.mean([s["mse"] for s in data["samples"]]))


def test_latent_usage_from_the_checkpoint(smoke_run, capsys):
    """latent.json's usage numbers, recomputed from scratch: the saved network inputs re-encoded
    by the checkpoint's model, the KL to N(0, 1) by torch.distributions, Burda's activity as the
    variance of the means, and the two reconstruction errors by decoding again."""
    import torch
    from torch.distributions import Normal, kl_divergence

    from explain.common import decode, load_run, newest_frames

    rc, paths, err = explain(capsys, "latent", "--run-dir", str(smoke_run), "--steps", "40",
                             "--samples", "4")
    assert rc == 0, err
    u = json.loads(by_suffix(paths, "latent.json").read_text())["usage"]
    arrays = np.load(by_suffix(paths, "latent.npz"))
    stacks = arrays["stacks"]
    assert stacks.dtype == np.uint8 and u["states"] == len(stacks) >= 41  # o_0..o_40
    model = load_run(smoke_run).model
    with torch.no_grad():
        mu, logvar = model.representation.encode(torch.as_tensor(stacks))
    np.testing.assert_allclose(arrays["mu"], mu.numpy(), rtol=1e-5, atol=1e-6)
    mu, logvar = mu.double(), logvar.double()
    kl = kl_divergence(Normal(mu, (0.5 * logvar).exp()), Normal(0.0, 1.0))
    assert u["latent_dim"] == mu.shape[1] == len(u["kl_nats_per_dim"])
    np.testing.assert_allclose(u["kl_nats_per_dim"], kl.mean(0).numpy(), rtol=1e-6, atol=1e-9)
    assert u["kl_nats"] == pytest.approx(float(kl.sum(1).mean()), rel=1e-6)
    var = ((mu - mu.mean(0)) ** 2).mean(0).numpy()
    np.testing.assert_allclose(u["mean_variance_per_dim"], var, rtol=1e-6, atol=1e-12)
    assert u["active_dims"] == int((var > u["active_threshold"]).sum())
    real = newest_frames(stacks)
    rec = decode(model, mu.float())
    pairs = zip(real, rec, strict=True)
    assert u["mean_mse"] == pytest.approx(np.mean([mse(r, x) for r, x in pairs]), rel=1e-5)
    gen = torch.Generator().manual_seed(u["sample_seed"])
    z = mu + (0.5 * logvar).exp() * torch.randn(mu.shape, generator=gen, dtype=mu.dtype)
    pairs = zip(real, decode(model, z.float()), strict=True)
    assert u["sample_mse"] == pytest.approx(np.mean([mse(r, x) for r, x in pairs]), rel=1e-5)
    assert u["sample_mse"] != pytest.approx(u["mean_mse"], rel=1e-6)  # a sample is not the mean


def test_imagine_numbers_match_arrays(smoke_run, capsys):
    rc, paths, err = explain(capsys, "imagine", "--run-dir", str(smoke_run), "--steps", "40",
                             "--policy", "random", "--horizon", "4", "--dyn-samples", "2")
    assert rc == 0, err
    assert_image(by_suffix(paths, "imagine.png"))
    data = json.loads(by_suffix(paths, "imagine.json").read_text())
    arrays = np.load(by_suffix(paths, "imagine.npz"))
    real, imagined, samples = arrays["real"], arrays["imagined"], arrays["samples"]
    h = data["horizon"]
    assert 1 <= h <= 4 and real.shape[0] == imagined.shape[0] == h + 1
    assert samples.shape == (2, h + 1, *real.shape[1:])
    assert len(data["actions"]) == h
    for k, step in enumerate(data["steps"]):
        m = mse(real[k], imagined[k])
        assert step["mse"] == pytest.approx(m, rel=1e-6, abs=1e-12)
        assert step["psnr"] == pytest.approx(psnr(m, 1.0), rel=1e-6)
        assert step["spread"] == pytest.approx(float(np.mean(np.std(
            samples[:, k].astype(np.float64), axis=0))), rel=1e-5, abs=1e-9)
        assert step["sample_mse"] == pytest.approx([mse(real[k], s[k]) for s in samples])


def _recomputed_best(nodes: list[dict], gamma: float) -> tuple[int, float]:
    """The expanded non-root node of highest path return, recomputed from the JSON alone."""
    by_id = {n["id"]: n for n in nodes}
    best = (-np.inf, 0)
    for n in nodes[1:]:
        chain = []
        cur = n
        while cur["id"] != 0:
            chain.append(cur)
            cur = by_id[cur["parent"]]
        chain.reverse()
        g = sum(gamma**i * c["mean_reward"] for i, c in enumerate(chain))
        g += gamma ** len(chain) * n["mean_value"]
        if g > best[0] + 1e-12:
            best = (g, n["id"])
    return best[1], best[0]


def test_tree_red_path_is_best_and_survives_pruning(smoke_run, capsys):
    rc, paths, err = explain(capsys, "tree", "--run-dir", str(smoke_run), "--step", "1",
                             "--simulations", "60", "--top-k", "1", "--max-nodes", "6")
    assert rc == 0, err
    assert_image(by_suffix(paths, "tree.png"))
    assert by_suffix(paths, "tree.svg").read_text().lstrip().startswith("<?xml")
    data = json.loads(by_suffix(paths, "tree.json").read_text())
    nodes = data["nodes"]
    assert data["num_nodes"] == len(nodes) > 8
    table = json.loads((smoke_run / "env_spec.json").read_text())["action_table"]
    for n in nodes[1:]:
        assert n["actuators"] == pytest.approx(table[n["action"]])
        assert n["visits"] >= 1
    best_id, best_g = _recomputed_best(nodes, data["discount"])
    assert data["best_path"][-1] == best_id
    assert data["best_return"] == pytest.approx(best_g)
    path = data["best_path"]
    assert path[0] == 0 and all(nodes[b]["parent"] == a for a, b in zip(path[:-1], path[1:], strict=True))
    assert [n["id"] for n in nodes if n["on_best_path"]] == sorted(path)
    shown = {n["id"] for n in nodes if n["shown"]}
    assert set(path) <= shown, "pruning dropped the red path"
    assert len(shown) < len(nodes), "60 simulations with top-k 1 should prune"
    assert len(shown) <= 6 + len(path)
    assert all(nodes[i]["parent"] in shown for i in shown if i), "pruned tree is not connected"
    hidden = sum(n["pruned_below"] for n in nodes if n["shown"])
    assert hidden == len(nodes) - len(shown)


def test_prune_keeps_a_low_visit_red_path():
    from explain.tree import best_path, prune

    def node(i, parent, visits, value, reward, depth):
        return {"id": i, "parent": parent, "action": 0, "visits": visits, "mean_value": value,
                "mean_reward": reward, "depth": depth}

    # root -> 1 (many visits, low value), 2 (one visit, high value) -> 3
    nodes = [node(0, -1, 10, 0.0, None, 0), node(1, 0, 8, 0.1, 0.0, 1),
             node(2, 0, 1, 5.0, 0.0, 1), node(3, 1, 4, 0.2, 0.0, 2)]
    path, g = best_path(nodes, 0.9)
    assert path == [0, 2] and g == pytest.approx(0.9 * 5.0)
    shown, hidden = prune(nodes, top_k=1, max_nodes=2, keep=path)
    assert {0, 2} <= shown and 3 not in shown
    assert sum(c for c, _ in hidden.values()) == len(nodes) - len(shown)


def test_curves_one_run_and_overlay(smoke_run, capsys, tmp_path):
    rc, paths, err = explain(capsys, "curves", "--run-dir", str(smoke_run))
    assert rc == 0, err
    assert_image(by_suffix(paths, "curves.png"))
    assert by_suffix(paths, "curves.svg").stat().st_size > 1000
    one = json.loads(by_suffix(paths, "curves.json").read_text())["runs"][0]
    assert one["source"] == "eval.csv" and one["label"] == "smoke / lucid (pixels)"
    assert len(one["return_max"]) >= 1 and one["env_steps"] is not None

    other = tmp_path / "baseline"  # an older run's eval.csv (no env_steps column), muzero config,
    # with the no-search episodes' mean (eval.prior_episodes) at one evaluation of two
    other.mkdir()
    cfg = json.loads((smoke_run / "config.json").read_text())
    cfg["config"]["model"]["kind"] = "muzero"
    (other / "config.json").write_text(json.dumps(cfg))
    (other / "eval.csv").write_text(
        "weights_version,learner_step,return_mean,return_max,return_min,episodes,wall_s,eval_s,"
        "time_unix,prior_return_mean\n1,100,3.0,5.0,1.0,4,10,1,0,\n2,200,4.0,7.0,2.0,4,20,1,0,2.5\n")
    out = tmp_path / "overlay"
    rc, paths, err = explain(capsys, "curves", "--run-dir", str(smoke_run), "--run-dir",
                             str(other), "--out", str(out))
    assert rc == 0, err
    assert all(p.parent == out for p in paths)
    assert_image(by_suffix(paths, "curves.png"))
    runs = json.loads(by_suffix(paths, "curves.json").read_text())["runs"]
    assert [r["label"] for r in runs] == ["smoke / lucid (pixels)", "smoke / muzero (pixels)"]
    assert runs[1]["source"] == "eval.csv" and runs[1]["return_max"] == [5.0, 7.0]
    assert runs[0]["prior_return_mean"] is None
    assert math.isnan(runs[1]["prior_return_mean"][0]) and runs[1]["prior_return_mean"][1] == 2.5


def test_state_mode_renders_in_simulator(tmp_path, capsys):
    run = _untrained_run(tmp_path / "state", ["env.obs_mode=state"])
    rc, paths, err = explain(capsys, "latent", "--run-dir", str(run), "--steps", "20",
                             "--samples", "4", "--policy", "random")
    assert rc == 0, err
    assert_image(by_suffix(paths, "latent.png"))
    data = json.loads(by_suffix(paths, "latent.json").read_text())
    arrays = np.load(by_suffix(paths, "latent.npz"))
    assert data["rendered_in_simulator"] and arrays["real_render"].shape[-1] == 3
    assert arrays["real"].shape == arrays["recon"].shape == (len(data["samples"]), 4)
    for s, r, x in zip(data["samples"], arrays["real"], arrays["recon"], strict=True):
        assert s["mse"] == pytest.approx(mse(r, x), rel=1e-6)
        assert s["psnr"] == pytest.approx(psnr(mse(r, x), data["psnr_peak"]), rel=1e-6)
    rc, paths, err = explain(capsys, "imagine", "--run-dir", str(run), "--steps", "30",
                             "--policy", "random", "--horizon", "3", "--dyn-samples", "2")
    assert rc == 0, err
    assert_image(by_suffix(paths, "imagine.png"))
    assert json.loads(by_suffix(paths, "imagine.json").read_text())["rendered_in_simulator"]


def test_muzero_has_no_latent_pictures_but_a_tree(tmp_path, capsys):
    run = _untrained_run(tmp_path / "muzero", ["model.kind=muzero"])
    for what in ("latent", "imagine"):
        rc, paths, err = explain(capsys, what, "--run-dir", str(run), "--steps", "5")
        assert rc == 2 and not paths
        assert "muzero" in err and "no decoder" in err
    rc, paths, err = explain(capsys, "tree", "--run-dir", str(run), "--simulations", "10")
    assert rc == 0, err
    assert_image(by_suffix(paths, "tree.png"))


def test_no_checkpoint_exits_2(tmp_path, capsys):
    rc, paths, err = explain(capsys, "latent", "--run-dir", str(tmp_path))
    assert rc == 2 and "no readable checkpoint" in err


def test_tensorboard_images(smoke_run):
    from explain.common import load_run, play_episodes
    from explain.pictures import tensorboard_images
    from shared.types import Batch, Segment

    loaded = load_run(smoke_run)
    ep = play_episodes(loaded, 6, policy="random", seed=1)[0]
    n = ep.length
    seg = Segment(actor_run_id="t", seq=0, episode_id=0, start_step=0, weights_version=0,
                  obs=ep.frames, actions=np.r_[ep.actions, -1].astype(np.int64),
                  rewards=np.r_[ep.rewards, 0].astype(np.float32),
                  policies=np.zeros((n + 1, loaded.spec.num_actions), np.float32),
                  root_values=np.zeros(n + 1, np.float32), ends_episode=True, terminated=False)
    k = min(2, n)
    B = 3
    batch = Batch(obs=np.stack([ep.stacks[: k + 1]] * B),
                  obs_mask=np.ones((B, k + 1), np.float32),
                  actions=np.stack([ep.actions[:k]] * B), reward_target=np.zeros((B, k)),
                  reward_mask=np.ones((B, k)), value_target=np.zeros((B, k + 1)),
                  value_mask=np.ones((B, k + 1)), policy_target=np.zeros((B, k + 1, 3)),
                  policy_mask=np.ones((B, k + 1)), weights_version=np.zeros(B, np.int64),
                  indices=np.arange(B))
    for data in (seg, batch):
        imgs = tensorboard_images(loaded.model, loaded.spec, loaded.cfg, data)
        assert set(imgs) == {"explain/latent", "explain/imagine"}
        for img in imgs.values():
            assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
            assert min(img.shape[:2]) >= 200


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def test_report_loads_in_headless_chromium(smoke_run, capsys):
    rc, paths, err = explain(capsys, "report", "--run-dir", str(smoke_run), "--steps", "30",
                             "--simulations", "20", "--policy", "random", "--horizon", "3")
    assert rc == 0, err
    page = by_suffix(paths, "report.html")
    text = page.read_text()
    for png in ("latent.png", "imagine.png", "tree.png", "curves.png"):
        assert f"src='{png}'" in text and (page.parent / png).is_file()
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium is not installed (launch/setup.sh installs it as root: "
                    "apt-get install chromium); the page itself was checked above")
    out = subprocess.run([browser, "--headless=new", "--disable-gpu", "--no-sandbox",
                          "--virtual-time-budget=10000", "--dump-dom", page.resolve().as_uri()],
                         capture_output=True, text=True, timeout=90)
    assert out.returncode == 0, out.stderr[-2000:]
    body = out.stdout[out.stdout.find("<body"):].split(">", 1)[0]
    assert 'data-images-ok="4/4"' in body, body
    assert 'data-images-failed=""' in body and "data-js-error" not in body, body


# -- explain ranking ----------------------------------------------------------------------------


def test_spearman_and_deviations_by_hand():
    from explain.ranking import deviations, spearman
    from shared.config import EnvConfig
    from shared.envs import make_spec

    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ties take their mean rank: ranks (0, 1.5, 1.5, 3) against (0, 1, 2, 3)
    ra, rb = np.array([0, 1.5, 1.5, 3]), np.arange(4.0)
    assert spearman([1, 5, 5, 9], [1, 2, 3, 4]) == pytest.approx(np.corrcoef(ra, rb)[0, 1])
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3]))
    spec = make_spec(EnvConfig(env_id="Hopper-v5", obs_mode="state", bins=4))
    a = 1 * 16 + 2 * 4 + 3  # bins (1, 2, 3)
    devs = deviations(spec, a)
    assert len(devs) == 3 * 3 and a not in devs and len(set(devs)) == 9
    for d in devs:  # exactly one actuator's bin differs
        assert (spec.action_bins(d) != spec.action_bins(a)).sum() == 1


def test_restored_simulator_replays_the_recorded_episode_and_the_rollout_values_add_up(tmp_path):
    """restore() puts the simulator back so that the recorded actions give the recorded rewards
    again; with horizon 0 the true value of a candidate is r + gamma v(o'), the oracle's."""
    from explain.common import load_run, play_episodes
    from explain.ranking import Prober

    run = _untrained_run(tmp_path / "st", ["env.env_id=Hopper-v5", "env.obs_mode=state",
                                          "env.frame_stack=1", "env.max_episode_steps=60"])
    loaded = load_run(run)
    ep = play_episodes(loaded, 40, "random", seed=3)[0]
    assert ep.length >= 10
    prober = Prober(loaded, horizon=0, seed=0)
    try:
        t = 5
        prober.env.restore(ep.qpos[t], ep.qvel[t], t)
        for i in range(t, min(t + 5, ep.length)):
            _, r, _, _ = prober.env.step(int(ep.actions[i]))
            assert r == pytest.approx(float(ep.rewards[i]), abs=1e-6)  # stored as float32
        true, oracle = prober.simulate(ep.qpos[t], ep.qvel[t], t, [ep.frames[t]],
                                       int(ep.actions[t]))
        assert true == pytest.approx(oracle)
        assert float(ep.rewards[t]) + prober.gamma * prober.mode(ep.stacks[t + 1])[1] == \
            pytest.approx(oracle, abs=1e-6)
        prober.horizon = 3  # r_t + gamma r_{t+1}' ... with the policy's mode after the first
        true3, _ = prober.simulate(ep.qpos[t], ep.qvel[t], t, [ep.frames[t]], int(ep.actions[t]))
        prober.env.restore(ep.qpos[t], ep.qvel[t], t)
        obs, r, term, _ = prober.env.step(int(ep.actions[t]))
        want, disc = r, 1.0
        for _ in range(3):
            a, _ = prober.mode(obs)
            disc *= prober.gamma
            obs, r, term, _ = prober.env.step(a)
            want += disc * r
            if term:
                break
        if not term:
            want += disc * prober.gamma * prober.mode(obs)[1]
        assert true3 == pytest.approx(want, abs=1e-6)
    finally:
        prober.close()


def test_explain_ranking_writes_its_picture_and_numbers(smoke_run, capsys):
    rc, paths, err = explain(capsys, "ranking", "--run-dir", str(smoke_run), "--steps", "30",
                             "--samples", "3", "--candidates", "5", "--horizon", "4")
    assert rc == 0, err
    assert_image(by_suffix(paths, "ranking.png"))
    data = json.loads(by_suffix(paths, "ranking.json").read_text())
    assert data["horizon"] == 4 and 1 <= len(data["states"]) <= 3
    for row in data["states"]:
        # smoke: InvertedPendulum with 3 bins: the played action, its 2 one-bin changes, and
        # no other action left to draw
        assert row["deviations"] == 2 and row["candidates"] == 3
        assert 0.0 <= row["beat_played"] <= 1.0
        assert row["best_true_gain"] >= 0.0 and row["best_true_gain"] >= row["model_pick_true_gain"]

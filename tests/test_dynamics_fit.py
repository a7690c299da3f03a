"""`lucidzero bench dynamics-fit`: its probe replays real MuJoCo states, and its R^2 is the
action-effect R^2 it says it is."""

import numpy as np
import torch

from bench.dynamics_fit import _probe_set, _r2, _Sim, bench_dynamics_fit
from shared.config import ModelConfig
from shared.models import MDNRNN


def test_probe_set_replays_each_action_from_the_same_simulator_state():
    sim = _Sim("Hopper-v5", bins=4, repeat=2, seed=0)
    starts, acts, nexts = _probe_set(sim, states=3, rng=np.random.default_rng(0))
    assert starts.shape == (3, 64, 11) and acts.shape == (3, 64, 3) and nexts.shape == (3, 64, 11)
    assert np.all(starts == starts[:, :1])  # one start per state
    np.testing.assert_allclose(np.unique(acts), [-1, -1 / 3, 1 / 3, 1], atol=1e-6)  # the grid
    for i in range(3):  # the same action from the same state gives the same next state ...
        a = acts[i]
        same = [(j, k) for j in range(64) for k in range(j) if np.array_equal(a[j], a[k])]
        assert same, "64 draws of 4^3 actions repeat"
        for j, k in same:
            np.testing.assert_array_equal(nexts[i, j], nexts[i, k])
        assert np.ptp(nexts[i], axis=0).max() > 1e-3  # ... and different ones differ


def test_r2_is_one_minus_error_over_the_spread_across_actions():
    cfg = ModelConfig(latent_dim=3, rnn_hidden=8, mixtures=2)
    torch.manual_seed(0)
    model = MDNRNN(type("S", (), {"act_dim": 2})(), cfg)
    S = torch.randn(4, 5, 3).expand(4, 5, 3).clone()
    S[:] = S[:, :1]
    A = torch.rand(4, 5, 2) * 2 - 1
    with torch.no_grad():
        zeros = torch.zeros(20, 8)
        pred = model.step(S.reshape(20, 3), A.reshape(20, 2), zeros, zeros)[0].mean().view(4, 5, 3)
    assert _r2(model, S, A, pred) == 1.0  # the model's own predictions as the truth
    truth = pred + torch.randn_like(pred)
    by_hand = np.mean([1 - float(((pred[i] - truth[i]) ** 2).sum())
                       / float(((truth[i] - truth[i].mean(0)) ** 2).sum()) for i in range(4)])
    assert abs(_r2(model, S, A, truth) - by_hand) < 1e-5


def test_bench_reports_a_fit_per_width_and_the_mlp_adds_parameters():
    out = bench_dynamics_fit("InvertedPendulum-v5", bins=5, repeat=1, transitions=300,
                             updates=40, hidden=(0, 64), states=4)
    widths = [f["dynamics_hidden"] for f in out["fits"]]
    assert widths == [0, 64]
    assert out["fits"][1]["parameters"] > out["fits"][0]["parameters"]
    assert all(np.isfinite(f["action_effect_r2"]) for f in out["fits"])


def test_bench_fits_each_width_at_each_mean_weight():
    # --mean-weight: the MSE of the mixture mean beside the NLL (train.consistency_on=mean);
    # one fit per (width, weight), widths outermost
    out = bench_dynamics_fit("InvertedPendulum-v5", bins=5, repeat=1, transitions=300,
                             updates=40, hidden=(0, 64), states=4, mean_weights=(0.0, 50.0))
    fits = out["fits"]
    assert [(f["dynamics_hidden"], f["mean_weight"]) for f in fits] == [(0, 0.0), (0, 50.0),
                                                                        (64, 0.0), (64, 50.0)]
    assert fits[0]["parameters"] == fits[1]["parameters"] < fits[2]["parameters"]
    assert all(np.isfinite(f["action_effect_r2"]) for f in fits)

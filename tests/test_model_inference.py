"""The search's fast inference paths compute exactly what the training-time modules compute."""

import itertools

import numpy as np
import torch

from shared.config import EnvConfig, ModelConfig
from shared.envs import make_spec
from shared.models import build_model, grid_bins


def _model(policy_head="joint", bins=3, env_id="Hopper-v5"):
    spec = make_spec(EnvConfig(env_id=env_id, obs_mode="state", bins=bins))
    cfg = ModelConfig(latent_dim=6, rnn_hidden=16, head_hidden=16, mixtures=3, state_hidden=16,
                      action_embed=4, policy_head=policy_head)
    torch.manual_seed(0)
    return build_model(spec, cfg), spec


def test_dynamics_inference_equals_transition_and_mixture_sample():
    model, spec = _model()
    B = 7
    state = torch.randn(B, model.state_dim)
    action = torch.randint(0, spec.num_actions, (B,))
    noise = torch.cat([torch.rand(B, 1), torch.randn(B, model.latent_dim)], 1)
    fast_state, fast_reward = model.dynamics_inference(state, action, noise)
    with torch.no_grad():
        ref_state, ref_reward, _ = model.transition(state, action, noise)
    torch.testing.assert_close(fast_state, ref_state, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast_reward, ref_reward * model.value_scale, rtol=1e-5, atol=1e-6)


def test_action_embedding_cache_follows_weight_updates():
    model, spec = _model()
    state = torch.randn(2, model.state_dim)
    action = torch.tensor([0, 1])
    noise = torch.zeros(2, model.noise_dim)
    before, _ = model.dynamics_inference(state, action, noise)
    with torch.no_grad():
        model.dynamics.action_in.weight.add_(1.0)  # an optimiser step changes weights in place
    after, _ = model.dynamics_inference(state, action, noise)
    with torch.no_grad():
        ref, _, _ = model.transition(state, action, noise)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, ref, rtol=1e-5, atol=1e-6)


def test_factorized_policy_is_the_product_of_per_actuator_softmaxes():
    model, spec = _model("factorized", bins=3)
    state = torch.randn(4, model.state_dim)
    with torch.no_grad():
        logits, _ = model.predict(state)
        raw = model.prediction(model.features(state))[:, :-1].view(4, spec.act_dim, 3)
    per = torch.log_softmax(raw, -1)
    bins, nb = grid_bins(spec.action_table)
    assert nb == 3
    expect = torch.stack([per[:, torch.arange(spec.act_dim), bins[a]].sum(-1)
                          for a in range(spec.num_actions)], 1)
    torch.testing.assert_close(logits, expect, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(logits.exp().sum(-1), torch.ones(4), rtol=1e-5, atol=1e-5)


def test_grid_bins_recognises_product_grids_only():
    table = np.array(list(itertools.product([-1.0, 0.0, 1.0], [-2.0, 2.0])), dtype=np.float32)
    bins, nb = grid_bins(table)
    assert bins is None and nb == 0  # 3 x 2 is no square grid
    table = np.array(list(itertools.product([-1.0, 1.0], [-2.0, 2.0])), dtype=np.float32)
    bins, nb = grid_bins(table)
    assert nb == 2 and bins.tolist() == [[0, 0], [0, 1], [1, 0], [1, 1]]
    assert grid_bins(table[:3])[0] is None

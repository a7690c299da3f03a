"""shared.models and learner.losses: the MDN against torch.distributions, the VAE's KL and
reconstruction, and the full loss on real replay batches (smoke preset, real MuJoCo frames).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import distributions as td

from actor.self_play import SelfPlay
from learner.losses import (
    TorchBatch,
    cmpo_targets,
    compute_losses,
    head_loss,
    policy_terms,
    random_shift,
    single_actuator_q,
    single_actuator_q_head,
)
from learner.trainer import Learner, q_td_targets
from replay.buffer import ReplayBuffer
from shared.config import ConfigError, RunConfig, load_config, preset
from shared.envs import make_spec, marginal_targets, policy_width_for
from shared.models import MixtureOut, build_model, grid_bins
from shared.support import twohot
from shared.types import Batch

# ----------------------------------------------------------------------------------------------
# MDN
# ----------------------------------------------------------------------------------------------


def _random_mixture(B: int, K: int, L: int, seed: int) -> MixtureOut:
    g = torch.Generator().manual_seed(seed)
    return MixtureOut(logit_pi=torch.randn(B, K, generator=g) * 2,
                      mu=torch.randn(B, K, L, generator=g) * 3,
                      log_std=torch.randn(B, K, L, generator=g) * 0.7)


@pytest.mark.parametrize("B,K,L", [(1, 1, 1), (7, 3, 4), (16, 5, 8)])
def test_mixture_log_prob_equals_torch_distributions(B, K, L):
    mix = _random_mixture(B, K, L, seed=K * 10 + L)
    target = torch.randn(B, L, generator=torch.Generator().manual_seed(1)) * 3
    ref = td.MixtureSameFamily(td.Categorical(logits=mix.logit_pi),
                               td.Independent(td.Normal(mix.mu, mix.log_std.exp()), 1))
    torch.testing.assert_close(mix.log_prob(target), ref.log_prob(target), rtol=1e-5, atol=1e-5)


def test_mixture_sample_uses_uniform_column_for_component_and_normals_for_offset():
    B, K, L = 64, 4, 3
    mix = _random_mixture(B, K, L, seed=3)
    g = torch.Generator().manual_seed(4)
    noise = torch.cat([torch.rand(B, 1, generator=g), torch.randn(B, L, generator=g)], -1)
    z = mix.sample(noise)
    cdf = torch.softmax(mix.logit_pi, -1).cumsum(-1).numpy()
    for b in range(B):
        k = min(int(np.searchsorted(cdf[b], float(noise[b, 0]), side="left")), K - 1)
        want = mix.mu[b, k] + mix.log_std[b, k].exp() * noise[b, 1:]
        torch.testing.assert_close(z[b], want)


def test_mixture_sample_component_frequencies_follow_weights_and_grads_flow():
    K, L, N = 3, 2, 20_000
    logit = torch.tensor([[0.0, 1.0, -1.0]])
    mu = torch.tensor([[[-10.0, 0.0], [0.0, 0.0], [10.0, 0.0]]], requires_grad=True)
    log_std = torch.full((1, K, L), -3.0, requires_grad=True)
    mix = MixtureOut(logit.expand(N, K), mu.expand(N, K, L), log_std.expand(N, K, L))
    g = torch.Generator().manual_seed(0)
    noise = torch.cat([torch.rand(N, 1, generator=g), torch.randn(N, L, generator=g)], -1)
    z = mix.sample(noise)
    comp = torch.round(z[:, 0] / 10).long() + 1  # component means are -10, 0, 10 apart
    freq = torch.bincount(comp, minlength=K).float() / N
    torch.testing.assert_close(freq, torch.softmax(logit[0], -1), atol=0.015, rtol=0)
    z.sum().backward()  # reparametrised: gradients reach mu and sigma
    assert mu.grad is not None and mu.grad.abs().sum() > 0
    assert log_std.grad is not None and log_std.grad.abs().sum() > 0


def test_mixture_mean_is_weighted_component_mean():
    mix = _random_mixture(5, 3, 2, seed=9)
    w = torch.softmax(mix.logit_pi, -1)
    torch.testing.assert_close(mix.mean(), torch.einsum("bk,bkl->bl", w, mix.mu))


# ----------------------------------------------------------------------------------------------
# Real batches from self-play
# ----------------------------------------------------------------------------------------------


def _fill_replay(cfg: RunConfig, random_moves: int, search_moves: int, seed: int = 0):
    """Random play (the bootstrap phase) then a few searched moves with an untrained model, so
    the batch has value and policy targets too."""
    spec = make_spec(cfg.env)
    buf = ReplayBuffer(cfg.train.replay_capacity, spec.frame_shape, spec.frame_dtype,
                       spec.num_actions, policy_entries=cfg.search.simulations,
                       frame_stack=spec.frame_stack)
    for mode, moves, model in (("random", random_moves, None),
                               ("train", search_moves, build_model(spec, cfg.model).eval())):
        if moves == 0:
            continue
        sp = SelfPlay(cfg, spec, model, num_envs=cfg.actor.num_envs, seed=seed, mode=mode,
                      actor_run_id=f"test-{mode}")
        if model is not None:
            sp.set_model(model, 1)
        for _ in range(moves):
            for seg in sp.play_move()[1]:
                buf.add(seg)
        for i in range(sp.num_envs):
            if sp.rows[i].actions:
                buf.add(sp._flush(i, ends=False, terminated=False))
        sp.close()
    return spec, buf


@pytest.fixture(scope="module")
def smoke_cfg() -> RunConfig:
    return preset("smoke")


@pytest.fixture(scope="module")
def pixel_data(smoke_cfg):
    spec, buf = _fill_replay(smoke_cfg, random_moves=60, search_moves=30)
    batch = buf.sample(16, smoke_cfg.train.unroll_steps, smoke_cfg.train.td_steps,
                       smoke_cfg.train.discount, np.random.default_rng(0))
    return spec, buf, batch


@pytest.fixture(scope="module")
def state_cfg(smoke_cfg) -> RunConfig:
    return replace(smoke_cfg, env=replace(smoke_cfg.env, obs_mode="state"))


@pytest.fixture(scope="module")
def state_data(state_cfg):
    spec, buf = _fill_replay(state_cfg, random_moves=60, search_moves=30)
    batch = buf.sample(16, state_cfg.train.unroll_steps, state_cfg.train.td_steps,
                       state_cfg.train.discount, np.random.default_rng(0))
    return spec, buf, batch


def test_replay_batch_from_self_play_has_every_kind_of_target(pixel_data, smoke_cfg):
    spec, buf, b = pixel_data
    K = smoke_cfg.train.unroll_steps
    assert b.obs.shape == (16, K + 1, *spec.stacked_shape) and b.obs.dtype == np.uint8
    # random rows bring no value/policy targets; the searched rows do
    rows = buf.sample(400, K, 3, 0.97, np.random.default_rng(1))
    assert rows.value_mask.sum() > 0 and rows.policy_mask.sum() > 0
    assert rows.reward_mask.sum() > 0 and (rows.obs_mask[:, 0] == 1).all()
    pol = rows.policy_target[rows.policy_mask == 1]
    np.testing.assert_allclose(pol.sum(-1), 1.0, atol=1e-5)


def test_factorized_targets_are_marginals_of_the_search_policy():
    """A factorized head on an enumerated grid (hopper-state: 3 actuators x 4 bins): self-play
    writes the per-actuator marginals of the search's joint policy, 12 columns instead of 64,
    and the loss on them is the joint cross-entropy -sum_a pi(a) log p(a) of a factorized p."""
    cfg = preset("hopper-state")
    spec = make_spec(cfg.env)
    assert marginal_targets(spec, cfg.model.policy_head)
    assert policy_width_for(spec, cfg.model.policy_head) == 12 and spec.num_actions == 64
    model = _model(cfg, spec).eval()
    sp = SelfPlay(cfg, spec, model, num_envs=3, seed=0, mode="train")
    sp.set_model(model, 1)
    joint, marg = [], []
    for _ in range(4):
        stats, _ = sp.play_move()
        joint.append(stats.search.policy())
        marg.append(np.stack([rows.policies[-1] for rows in sp.rows]))
    sp.close()
    joint, marg = np.concatenate(joint).astype(np.float32), np.concatenate(marg)  # [12, 64], [12, 12]
    grid = joint.reshape(-1, 4, 4, 4)  # the first actuator slowest
    by_hand = np.concatenate([grid.sum((2, 3)), grid.sum((1, 3)), grid.sum((1, 2))], -1) / 3
    np.testing.assert_allclose(marg, by_hand, atol=1e-6)
    with torch.no_grad():
        state = model.root_from_latent(torch.randn(joint.shape[0], model.latent_dim))
        per_logp, _ = model.predict(state, per_actuator=True)
        joint_logp, _ = model.predict(state)
        ce, _ = policy_terms(model, per_logp[:, None], torch.as_tensor(marg)[:, None])
        ce_joint, _ = policy_terms(model, per_logp[:, None], torch.as_tensor(joint)[:, None])
    want = -(torch.as_tensor(joint) * joint_logp).sum(-1)
    torch.testing.assert_close(ce[:, 0], want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ce_joint[:, 0], want, rtol=1e-5, atol=1e-5)


def _model(cfg: RunConfig, spec, seed: int = 0):
    torch.manual_seed(seed)
    return build_model(spec, cfg.model, cfg.train.value_scale)


@pytest.mark.parametrize("data", ["pixel_data", "state_data"])
def test_kl_term_equals_torch_kl_to_standard_normal(data, request, smoke_cfg, state_cfg):
    spec, _, b = request.getfixturevalue(data)
    cfg = smoke_cfg if data == "pixel_data" else state_cfg
    model = _model(cfg, spec)
    tb = TorchBatch.from_batch(b)
    terms = compute_losses(model, tb, cfg.train)
    with torch.no_grad():
        mu, logvar = model.representation.encode(tb.obs[:, 0])
        std = (0.5 * logvar).exp()
        want = td.kl_divergence(td.Normal(mu, std), td.Normal(0.0, 1.0)).sum(-1).mean()
    torch.testing.assert_close(terms.kl.detach(), want, rtol=1e-5, atol=1e-6)
    assert terms.kl > 0


def test_reconstruction_shapes_and_range(pixel_data, state_data, smoke_cfg, state_cfg):
    spec, _, b = pixel_data
    H, W, C = spec.frame_shape
    obs0 = torch.as_tensor(b.obs[:, 0])
    S = obs0.shape[1]  # stacked channels
    # decode_stack (the default): the loss reconstructs the whole stack, oldest frame first
    model = _model(smoke_cfg, spec)
    with torch.no_grad():
        mu, _ = model.representation.encode(obs0)
        raw = model.representation.decode_raw(mu)
        recon = model.representation.decode(mu)
    target = model.representation.recon_target(obs0)
    assert raw.shape == target.shape == (b.size, S, H, W)
    np.testing.assert_array_equal(target.numpy(), obs0.float().numpy() / 255)
    # decode() is the newest frame: the last C channels of the reconstruction, clamped
    assert recon.shape == (b.size, C, H, W)
    assert recon.min() >= 0 and recon.max() <= 1
    torch.testing.assert_close(recon, raw[:, -C:].clamp(0, 1))
    # the newest frame of the stack is the sampled row's own frame
    np.testing.assert_array_equal(
        b.obs[:, 0, -3:], pixel_data[1].frames[b.indices].transpose(0, 3, 1, 2))

    # decode_stack off: only the newest frame is reconstructed
    cfg1 = replace(smoke_cfg, model=replace(smoke_cfg.model,
                                                                    decode_stack=False))
    model1 = _model(cfg1, spec)
    with torch.no_grad():
        raw1 = model1.representation.decode_raw(model1.representation.encode(obs0)[0])
    target1 = model1.representation.recon_target(obs0)
    assert raw1.shape == target1.shape == (b.size, C, H, W)
    np.testing.assert_array_equal(target1.numpy(), b.obs[:, 0, -3:].astype(np.float32) / 255)

    spec_s, buf_s, bs = state_data
    model_s = _model(state_cfg, spec_s)
    obs0 = torch.as_tensor(bs.obs[:, 0])
    with torch.no_grad():
        recon = model_s.representation.decode(model_s.representation.encode(obs0)[0])
    assert recon.shape == obs0.shape == (bs.size, *spec_s.frame_shape)
    np.testing.assert_array_equal(model_s.representation.recon_target(obs0).numpy(),
                                  buf_s.frames[bs.indices])


def test_all_loss_terms_finite_and_named(pixel_data, smoke_cfg):
    spec, _, b = pixel_data
    terms = compute_losses(_model(smoke_cfg, spec), TorchBatch.from_batch(b), smoke_cfg.train)
    m = terms.metrics()
    assert set(m) == {f"learner/loss/{k}" for k in
                      ("total", "latent_nll", "reward", "value", "policy", "recon", "kl",
                       "consistency")} | {"learner/policy_entropy", "learner/value_pred",
                                          "learner/value_target"}
    assert all(math.isfinite(v) for v in m.values()), m
    for name in ("latent_nll", "reward", "recon", "kl"):
        assert getattr(terms, name) != 0, name


def test_pixel_reconstruction_term_is_huber_of_scaled_errors(pixel_data, smoke_cfg):
    # l_h's reconstruction part is Huber(x/s - y/s) summed per sample, s = recon_pixel_scale;
    # the loss computes it as Huber with threshold s divided by s: the same numbers
    spec, _, b = pixel_data
    model = _model(smoke_cfg, spec)
    s = smoke_cfg.train.recon_pixel_scale
    torch.manual_seed(5)
    got = compute_losses(model, TorchBatch.from_batch(b), smoke_cfg.train).recon
    rep = model.representation
    obs0 = torch.as_tensor(b.obs[:, 0])
    torch.manual_seed(5)
    with torch.no_grad():
        mu, logvar = rep.encode(obs0)
        z = mu + (0.5 * logvar).exp() * torch.randn_like(mu)
        x, y = rep.decode_raw(z) / s, rep.recon_target(obs0) / s
        d = (x - y).abs()
        want = torch.where(d < 1, 0.5 * d * d, d - 0.5).flatten(1).sum(-1).mean()
    torch.testing.assert_close(got.detach(), want, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("mode,head", [("grid", "factorized"), ("sampled", "factorized"),
                                       ("grid", "joint")])
def test_policy_terms_equal_the_joint_priors_cross_entropy_and_entropy(mode, head):
    # Hopper, 3 bins: 27 joint actions, few enough to enumerate for every head. The loss reads
    # a factorized head per actuator (no joint table), against the target's marginals: the
    # same cross-entropy and entropy as the joint distributions give
    cfg = preset("hopper-state")
    cfg = replace(cfg, env=replace(cfg.env, action_mode=mode, bins=3),
                  model=replace(cfg.model, policy_head=head))
    spec = make_spec(cfg.env)
    model = build_model(spec, cfg.model, cfg.train.value_scale)
    torch.manual_seed(1)
    states = torch.randn(6, model.state_dim) * 3
    with torch.no_grad():
        out, _ = model.predict(states, per_actuator=True)
        if head == "factorized":  # the joint prior: the product of the actuators' softmaxes
            per = out.view(6, -1, 3).exp()
            joint = per[:, 0, :, None, None] * per[:, 1, None, :, None] * per[:, 2, None, None, :]
            joint = joint.reshape(6, 27)
            if mode == "grid":  # predict()'s own joint table, in the grid's action order
                torch.testing.assert_close(model.predict(states)[0].exp(), joint)
        else:
            joint = out.softmax(-1)
        joint_target = torch.rand(6, 27)
        joint_target /= joint_target.sum(-1, keepdim=True)
        want_ce = -(joint_target * joint.log()).sum(-1)
        want_h = -(joint * joint.log()).sum(-1)
        if mode == "sampled":  # the replay gives a sampled grid's targets as marginals
            t = joint_target.view(6, 3, 3, 3)
            target = torch.cat([t.sum((2, 3)), t.sum((1, 3)), t.sum((1, 2))], -1)
        else:
            target = joint_target
        ce, ent = policy_terms(model, out.unsqueeze(0), target.unsqueeze(0))
    torch.testing.assert_close(ent[0], want_h, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ce[0], want_ce, rtol=1e-5, atol=1e-5)
    assert (ent[0] > 0).all() and (ent[0] <= math.log(27) + 1e-5).all()


def test_policy_entropy_weight_subtracts_the_entropy_from_the_loss(pixel_data, smoke_cfg):
    spec, _, b = pixel_data
    model = _model(smoke_cfg, spec)
    base = _terms(model, b, smoke_cfg, pretrain=False)
    cfg = replace(smoke_cfg, train=replace(smoke_cfg.train, policy_entropy_weight=0.3))
    bonus = _terms(model, b, cfg, pretrain=False)
    assert 0 < float(base.entropy.detach()) <= math.log(spec.num_actions) + 1e-5
    torch.testing.assert_close(bonus.entropy, base.entropy)
    torch.testing.assert_close(bonus.total, base.total - 0.3 * base.entropy)
    pre = _terms(model, b, cfg, pretrain=True)  # pretraining: l_h + l_g only, no bonus
    torch.testing.assert_close(pre.total, _terms(model, b, smoke_cfg, pretrain=True).total)


def test_random_shift_is_an_edge_padded_crop_one_per_unroll():
    B, K1, C, H, W, s = 5, 3, 6, 16, 12, 3
    x = torch.randint(0, 256, (B, K1, C, H, W), dtype=torch.uint8)
    out = random_shift(x, s, torch.Generator().manual_seed(7))
    d = torch.randint(-s, s + 1, (B, 2), generator=torch.Generator().manual_seed(7)).numpy()
    padded = np.pad(x.numpy(), ((0, 0), (0, 0), (0, 0), (s, s), (s, s)), mode="edge")
    for b, (dy, dx) in enumerate(d):  # every step of the unroll moved alike
        want = padded[b, :, :, s + dy:s + dy + H, s + dx:s + dx + W]
        np.testing.assert_array_equal(out[b].numpy(), want)
    assert out.dtype == torch.uint8 and out.shape == x.shape
    assert (np.abs(d) > 0).any()  # the draw moved something
    assert torch.equal(random_shift(x, 0, torch.Generator().manual_seed(1)), x)


def test_augment_shift_moves_the_frames_the_update_sees(pixel_data, smoke_cfg):
    spec, _, b = pixel_data
    cfg = replace(smoke_cfg, train=replace(smoke_cfg.train, augment_shift=2))
    seen = []
    learner = Learner(cfg, spec)
    real = learner.model.representation.encode
    learner.model.representation.encode = lambda o: (seen.append(o.clone()), real(o))[1]
    learner.update(b)
    # step 0's stacks, as the update encoded them (the fast path's staged bf16 copy holds the
    # same 0..255 values)
    root = seen[0].float()
    assert root.shape == b.obs[:, 0].shape
    assert not torch.equal(root, torch.as_tensor(b.obs[:, 0]).float())
    d = torch.randint(-2, 3, (b.size, 2), generator=torch.Generator().manual_seed(cfg.train.seed + 1))
    want = random_shift(torch.as_tensor(b.obs), 2, torch.Generator().manual_seed(cfg.train.seed + 1))
    torch.testing.assert_close(root, want[:, 0].float())
    assert (d.abs() > 0).any()


def _terms(model, b: Batch, cfg, pretrain: bool, seed: int = 0):
    torch.manual_seed(seed)  # the same reparametrisation and MDN noise for both calls
    return compute_losses(model, TorchBatch.from_batch(b), cfg.train, pretrain=pretrain)


def _rich_batch(buf: ReplayBuffer, cfg: RunConfig, size: int = 16) -> Batch:
    """A batch whose every sample has a value target at step 0 (searched rows only)."""
    rows = np.flatnonzero((buf.action >= 0) & np.isfinite(buf.root_value))
    rows = rows[np.random.default_rng(0).integers(0, rows.size, size)]
    t = cfg.train
    return buf.sample(size, t.unroll_steps, t.td_steps, t.discount, np.random.default_rng(0),
                      rows=rows)


def test_pretrain_excludes_value_and_policy(pixel_data, smoke_cfg):
    spec, buf, _ = pixel_data
    b = _rich_batch(buf, smoke_cfg)
    model = _model(smoke_cfg, spec)
    full = _terms(model, b, smoke_cfg, pretrain=False)
    pre = _terms(model, b, smoke_cfg, pretrain=True)
    assert full.value > 0 and full.policy > 0
    t = smoke_cfg.train
    torch.testing.assert_close(pre.total, pre.latent_nll + pre.reward + pre.recon
                               + t.kl_weight * pre.kl)
    # the same terms are computed either way (same seed); only the total leaves two out
    for name in ("latent_nll", "reward", "recon", "kl", "value", "policy"):
        torch.testing.assert_close(getattr(pre, name), getattr(full, name))
    torch.testing.assert_close(full.total, pre.total + full.value + full.policy)
    # and no gradient reaches the policy/value output layer in pretraining
    model.zero_grad()
    pre.total.backward()
    g = model.prediction.out.weight.grad
    assert g is None or g.abs().sum() == 0
    model.zero_grad()
    full.total.backward()
    assert model.prediction.out.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("value_head", ["scalar", "twohot"])
@pytest.mark.parametrize("kind", ["lucid", "muzero"])
def test_learner_overfits_one_fixed_batch(kind, value_head, pixel_data, smoke_cfg):
    spec, buf, _ = pixel_data
    cfg = replace(smoke_cfg, model=replace(smoke_cfg.model, kind=kind, value_head=value_head))
    b = _rich_batch(buf, cfg)
    learner = Learner(cfg, spec)
    with torch.no_grad():
        before = _terms(learner.model, b, cfg, pretrain=False)
    if kind == "muzero":  # no VAE, no MDN: those terms are exactly zero
        assert before.recon == 0 and before.kl == 0 and before.latent_nll == 0
    for _ in range(40):
        m = learner.update(b)
    assert learner.step == 40
    assert all(math.isfinite(v) for v in m.values())
    with torch.no_grad():
        after = _terms(learner.model, b, cfg, pretrain=False)
    assert after.total < 0.9 * before.total, (float(before.total), float(after.total))
    assert after.value < before.value and after.policy < before.policy
    if kind == "muzero":
        assert after.recon == 0 and after.kl == 0


@pytest.mark.parametrize("root_latent", ["sample", "mean"])
def test_unroll_starts_from_the_configured_root_latent(root_latent, pixel_data, smoke_cfg):
    # train.root_latent=mean: heads and dynamics start from the encoder mean, the latent the
    # search starts from when acting; sample: from the reparametrised sample l_h decodes
    spec, _, b = pixel_data
    cfg = replace(smoke_cfg.train, root_latent=root_latent)
    model = _model(smoke_cfg, spec)
    seen = []
    original = model.root_from_latent
    model.root_from_latent = lambda z: seen.append(z.detach().clone()) or original(z)
    tb = TorchBatch.from_batch(b)
    compute_losses(model, tb, cfg)
    with torch.no_grad():
        mu, logvar = model.representation.encode(tb.obs[:, 0])
    assert len(seen) == 1 and seen[0].shape == mu.shape
    if root_latent == "mean":
        torch.testing.assert_close(seen[0], mu)
    else:
        noise = (seen[0] - mu) / (0.5 * logvar).exp()  # the standard normal draw
        assert noise.abs().max() > 0.1 and abs(float(noise.std()) - 1.0) < 0.2


@pytest.mark.parametrize("unroll_latent", ["sample", "mean"])
def test_unroll_carries_on_from_the_configured_next_latent(unroll_latent, pixel_data, smoke_cfg):
    # train.unroll_latent=mean: every step of the unroll goes on from the mixture's mean, what
    # the search's search.latent=mean steps through; sample: from a draw of the mixture
    spec, _, b = pixel_data
    cfg = replace(smoke_cfg.train, unroll_latent=unroll_latent, root_latent="mean")
    model = _model(smoke_cfg, spec)
    steps = []
    original = model.transition

    def spy(state, action, noise):
        out = original(state, action, noise)
        steps.append((noise, out[0].detach().clone(), out[2]))
        return out

    model.transition = spy
    compute_losses(model, TorchBatch.from_batch(b), cfg)
    assert len(steps) == smoke_cfg.train.unroll_steps
    L = model.latent_dim
    for noise, nxt, mix in steps:
        z = nxt[:, :L]
        if unroll_latent == "mean":
            assert noise is None
            torch.testing.assert_close(z, mix.mean().detach())
        else:
            assert noise is not None and noise.shape == (z.shape[0], 1 + L)
            assert (z - mix.mean().detach()).abs().max() > 1e-3


@pytest.mark.parametrize("on", ["state", "mean"])
def test_consistency_term_is_the_mse_of_the_configured_latent_to_the_encoders_mean(
        on, state_data, state_cfg):
    # train.consistency_on=state: the latent the unroll went on with (a draw here); mean: the
    # MDN's mixture mean, the next latent of search.latent=mean. Each step's MSE (mean over the
    # latent's dims) against the encoder's mean of that step's observation, over the rows
    # with an observation there, averaged over the steps; the total carries it at its weight
    spec, _, b = state_data
    tb = TorchBatch.from_batch(b)
    model = _model(state_cfg, spec)
    steps = []
    original = model.transition

    def spy(state, action, noise):
        out = original(state, action, noise)
        steps.append((out[0].detach().clone(), out[2]))
        return out

    model.transition = spy
    cfg = replace(state_cfg.train, latent_consistency_weight=1.0, consistency_on=on)
    torch.manual_seed(5)
    got = compute_losses(model, tb, cfg)
    model.transition = original
    L = model.latent_dim
    with torch.no_grad():
        mu = model.representation.encode(tb.obs[:, 1:])[0]
    want = []
    for k, (nxt, mix) in enumerate(steps):
        pred = (mix.mean() if on == "mean" else nxt[:, :L]).detach()
        m = tb.obs_mask[:, k + 1]
        want.append((((pred - mu[:, k]) ** 2).mean(-1) * m).sum() / m.sum())
    torch.testing.assert_close(got.consistency.detach(), torch.stack(want).mean(),
                               rtol=1e-5, atol=1e-6)
    assert float(got.consistency.detach()) > 0
    torch.manual_seed(5)
    off = compute_losses(model, tb, replace(cfg, latent_consistency_weight=0.0))
    torch.testing.assert_close((got.total - off.total).detach(), got.consistency.detach(),
                               rtol=1e-4, atol=1e-5)
    if on == "mean":  # the draw and the mean differ, so the two settings fit different things
        assert (steps[0][0][:, :L] - steps[0][1].mean().detach()).abs().max() > 1e-3


def test_consistency_on_the_mixture_mean_needs_the_lucid_model():
    with pytest.raises(ConfigError, match="consistency_on"):
        load_config("smoke", sets=["model.kind=muzero", "train.consistency_on=mean"])
    with pytest.raises(ConfigError, match="consistency_on"):
        load_config("smoke", sets=["train.consistency_on=median"])


# ----------------------------------------------------------------------------------------------
# Value and reward heads: scalar (Huber) and two-hot (cross-entropy on the symlog support)
# ----------------------------------------------------------------------------------------------


def _head_loss_by_hand(raw: list[float], target: float, value_head: str, value_scale: float,
                       bins: int, limit: float) -> float:
    """One entry's loss, element by element in Python floats."""
    if value_head == "scalar":
        d = abs(raw[0] - target / value_scale)
        return 0.5 * d * d if d < 1 else d - 0.5
    y = min(max(math.copysign(math.log1p(abs(target)), target), -limit), limit)
    step = 2 * limit / (bins - 1)
    probs = [0.0] * bins
    for i in range(bins - 1):  # the pair of neighbouring centres around y
        lo, hi = -limit + i * step, -limit + (i + 1) * step
        if lo <= y <= hi:
            probs[i], probs[i + 1] = (hi - y) / step, (y - lo) / step
            break
    top = max(raw)
    log_z = top + math.log(sum(math.exp(v - top) for v in raw))
    return -sum(p * (v - log_z) for p, v in zip(probs, raw, strict=True))


@pytest.mark.parametrize("kind,value_head,value_scale", [("lucid", "scalar", 10.0),
                                                         ("lucid", "twohot", 1.0),
                                                         ("muzero", "twohot", 1.0)])
def test_value_and_reward_losses_equal_a_per_entry_loop(kind, value_head, value_scale,
                                                        state_data, state_cfg):
    spec, buf, _ = state_data
    cfg = replace(state_cfg, model=replace(state_cfg.model, kind=kind, value_head=value_head,
                                           support_bins=31, support_limit=5.0),
                  train=replace(state_cfg.train, value_scale=value_scale))
    b = _rich_batch(buf, cfg)
    model = _model(cfg, spec)
    if value_head == "twohot":  # the heads start uniform: give them some shape
        with torch.no_grad():
            for p in model.parameters():
                p.add_(0.3 * torch.randn_like(p))
    values, rewards = [], []
    predict, transition = model.predict, model.transition

    def seen_predict(state, per_actuator=False):
        out = predict(state, per_actuator)
        values.append(out[1].detach().clone())
        return out

    def seen_transition(state, action, noise):
        out = transition(state, action, noise)
        rewards.append(out[1].detach().clone())
        return out

    model.predict, model.transition = seen_predict, seen_transition
    terms = _terms(model, b, cfg, pretrain=False)
    K1 = b.value_target.shape[1]
    assert len(values) == K1 and len(rewards) == K1 - 1
    m = cfg.model

    def masked_mean(raw_of, target, mask) -> float:
        total = count = 0.0
        for i in range(target.shape[0]):
            if mask[i]:
                raw = raw_of(i)
                total += _head_loss_by_hand(raw, float(target[i]), value_head, value_scale,
                                            m.support_bins, m.support_limit)
                count += 1
        return total / max(count, 1.0)

    def raw_list(t: torch.Tensor, i: int) -> list[float]:
        return [float(v) for v in t[i].reshape(-1)]

    flat_v = torch.stack(values, 1).flatten(0, 1)  # [B * (K+1), ...] in the batch's row order
    want_value = masked_mean(lambda i: raw_list(flat_v, i), b.value_target.reshape(-1),
                             b.value_mask.reshape(-1))
    want_reward = np.mean([masked_mean(lambda i, k=k: raw_list(rewards[k], i),
                                       b.reward_target[:, k], b.reward_mask[:, k])
                           for k in range(K1 - 1)])
    assert b.value_mask.sum() > 0 and b.reward_mask.sum() > 0
    assert float(terms.value.detach()) == pytest.approx(want_value, rel=1e-5, abs=1e-6)
    assert float(terms.reward.detach()) == pytest.approx(want_reward, rel=1e-5, abs=1e-6)

    # the logged value means: step 0's entries with a target, the head decoded by hand
    def decoded(raw: list[float]) -> float:
        if value_head == "scalar":
            return raw[0] * value_scale
        top = max(raw)
        e = [math.exp(v - top) for v in raw]
        step = 2 * m.support_limit / (m.support_bins - 1)
        y = sum(p * (-m.support_limit + i * step) for i, p in enumerate(e)) / sum(e)
        return math.copysign(math.expm1(abs(y)), y)

    keep = [i for i in range(b.value_target.shape[0]) if b.value_mask[i, 0] > 0]
    assert keep
    want_pred = sum(decoded(raw_list(values[0], i)) for i in keep) / len(keep)
    want_tgt = sum(float(b.value_target[i, 0]) for i in keep) / len(keep)
    got = terms.metrics()
    assert got["learner/value_pred"] == pytest.approx(want_pred, rel=1e-4, abs=1e-5)
    assert got["learner/value_target"] == pytest.approx(want_tgt, rel=1e-5, abs=1e-6)


def test_importance_weights_scale_each_samples_loss_linearly(pixel_data, smoke_cfg):
    # Prioritized replay: the loss with weights w is sum_j w_j (the loss with weight e_j), term
    # by term: each unroll's loss scaled by its weight, the count it is averaged over unchanged.
    spec, buf, _ = pixel_data
    b = _rich_batch(buf, smoke_cfg, size=6)
    model = _model(smoke_cfg, spec)
    names = ("latent_nll", "reward", "value", "policy", "recon", "kl", "total")
    plain = _terms(model, b, smoke_cfg, pretrain=False)
    ones = _terms(model, replace(b, importance_weights=np.ones(6, np.float32)), smoke_cfg, False)
    for name in names:
        torch.testing.assert_close(getattr(ones, name), getattr(plain, name))
    assert plain.value_error is None  # no weights: the batch was not drawn by priority
    w = np.random.default_rng(1).random(6).astype(np.float32)
    weighted = _terms(model, replace(b, importance_weights=w), smoke_cfg, False)
    each = [_terms(model, replace(b, importance_weights=np.eye(6, dtype=np.float32)[j]),
                   smoke_cfg, False) for j in range(6)]
    for name in names:
        torch.testing.assert_close(getattr(weighted, name),
                                   sum(float(w[j]) * getattr(each[j], name) for j in range(6)))
    # the priorities sent back: |v_0 - z_0| in real units, per sample (from the encoder mean,
    # so that it can be computed here again)
    mean_cfg = replace(smoke_cfg, train=replace(smoke_cfg.train, root_latent="mean"))
    err = _terms(model, replace(b, importance_weights=w), mean_cfg, False).value_error.numpy()
    with torch.no_grad():
        tb = TorchBatch.from_batch(b)
        _, v0 = model.predict(model.root_from_latent(model.representation.encode(tb.obs[:, 0])[0]))
    assert err.shape == (6,) and np.all(np.isfinite(err)) and np.all(err >= 0)
    np.testing.assert_allclose(err, np.abs(model.real_units(v0).numpy() - b.value_target[:, 0]),
                               rtol=1e-4, atol=1e-5)


def test_state_standardisation_is_set_from_the_first_batch_and_travels_with_the_weights(
        state_data, state_cfg):
    """model.normalize_state: the first update fixes each component's mean and std from its
    batch's valid observations; the encoder reads standardised states, the reconstruction
    target is standardised and decode() gives raw units back; the statistics are part of the
    state_dict (what actors and checkpoints get), and later batches do not move them."""
    spec, _, b = state_data
    cfg = replace(state_cfg, model=replace(state_cfg.model, normalize_state=True))
    learner = Learner(cfg, spec)
    rep = learner.model.representation
    assert not rep.state_stats_set
    learner.update(b, pretrain=True)
    assert rep.state_stats_set
    valid = b.obs[b.obs_mask > 0].astype(np.float64)
    np.testing.assert_allclose(rep.obs_mean.numpy(), valid.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(rep.obs_std.numpy(), np.maximum(valid.std(0), 1e-2), rtol=1e-4)
    mean, std = rep.obs_mean.clone(), rep.obs_std.clone()
    learner.update(b, pretrain=False)
    torch.testing.assert_close(rep.obs_mean, mean)
    torch.testing.assert_close(rep.obs_std, std)

    obs0 = torch.as_tensor(b.obs[:, 0])
    torch.testing.assert_close(rep.recon_target(obs0), (obs0 - mean) / std)
    with torch.no_grad():
        z = rep.encode(obs0)[0]
        torch.testing.assert_close(rep.decode(z), rep.decode_raw(z) * std + mean)
    # an actor's copy built from the config gets them with the weights
    actor = build_model(spec, cfg.model, cfg.train.value_scale)
    assert not actor.representation.state_stats_set
    actor.load_state_dict(learner.weights())
    assert actor.representation.state_stats_set
    torch.testing.assert_close(actor.representation.obs_std, std)
    with torch.no_grad():
        torch.testing.assert_close(actor.initial_inference(obs0)[2],
                                   learner.model.eval().initial_inference(obs0)[2])


@pytest.mark.parametrize("normalize", [False, True])
def test_state_symlog_squashes_what_the_encoder_reads_and_decode_undoes_it(
        state_data, state_cfg, normalize):
    """model.state_symlog: the encoder reads sign(x) ln(1 + |x|) of each component (then
    standardised by the statistics of those squashed values where normalize_state is on too),
    the reconstruction target is in those units, and decode() gives raw units back; a
    component of 4000 (Humanoid's contact forces) reaches the encoder as ~8.3."""
    spec, _, b = state_data
    cfg = replace(state_cfg, model=replace(state_cfg.model, state_symlog=True,
                                           normalize_state=normalize))
    learner = Learner(cfg, spec)
    rep = learner.model.representation
    learner.update(b, pretrain=True)
    obs0 = torch.as_tensor(b.obs[:, 0]).float()
    obs0[:, 0] = 4000.0
    obs0[:, 1] = -0.5
    squashed = torch.sign(obs0) * torch.log1p(obs0.abs())
    assert math.isclose(squashed[0, 0].item(), math.log(4001.0), rel_tol=1e-6)
    if normalize:
        valid = torch.as_tensor(b.obs[b.obs_mask > 0]).double()
        want_mean = (torch.sign(valid) * torch.log1p(valid.abs())).mean(0)
        torch.testing.assert_close(rep.obs_mean.double(), want_mean, rtol=1e-5, atol=1e-6)
        squashed = (squashed - rep.obs_mean) / rep.obs_std
    torch.testing.assert_close(rep.recon_target(obs0), squashed)
    torch.testing.assert_close(rep.prepare(obs0), squashed)
    with torch.no_grad():
        z = rep.encode(obs0)[0]
        torch.testing.assert_close(z, rep.encoder(squashed).chunk(2, -1)[0])
        raw = rep.decode_raw(z)
        if normalize:
            raw = raw * rep.obs_std + rep.obs_mean
        torch.testing.assert_close(rep.decode(z), torch.sign(raw) * torch.expm1(raw.abs()))


# ----------------------------------------------------------------------------------------------
# CMPO (train.cmpo_weight)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["hopper-state", "humanoid-state"])
def test_single_actuator_q_equals_a_plain_loop_over_the_search_calls(name):
    """Every single-actuator change of a drawn joint action, scored in one batch, equals the
    search's own calls (dynamics_inference at the mixture mean, then the value head) made one
    action at a time, with the action index found in the grid's table (hopper-state, an
    enumerated grid) or from its base-5 digits (humanoid-state, a sampled grid)."""
    cfg = preset(name)
    spec = make_spec(cfg.env)
    model = _model(cfg, spec, seed=3).eval()
    g = torch.Generator().manual_seed(0)
    B, D, nb, gamma = 3, model.act_dim, model.bins, 0.97
    state = model.root_from_latent(torch.randn(B, model.latent_dim, generator=g))
    drawn = torch.randint(0, nb, (B, D), generator=g)
    with torch.no_grad():
        q = single_actuator_q(model, state, drawn, gamma)
    want = torch.empty(B, D, nb)
    for r, i, b, a in _single_actuator_changes(spec, drawn):
        nxt, reward = model.dynamics_inference(state[r:r + 1], torch.tensor([a]), None)
        _, value = model.prediction_inference(nxt)
        want[r, i, b] = reward[0] + gamma * value[0]
    torch.testing.assert_close(q, want, rtol=1e-4, atol=1e-4)


def test_sampled_decode_of_joint_indices_past_32_bits_is_exact():
    """Humanoid at env.bins=5 (5^17 ~ 7.6e11 joint actions): the model's decode of an int64
    joint index into per-actuator bins (the dynamics' and the Q head's action input) is
    shared.envs' numpy decode for indices past 2^31 and 2^32 (a float32 or int32 step on the
    way would break it), action_of_bins inverts it, and the search's and the loss's dynamics
    steps take such indices."""
    from shared.envs import grid_bins as np_grid_bins

    cfg = load_config("humanoid-state", None, ["env.bins=5", "model.q_head=true"])
    spec = make_spec(cfg.env)
    model = _model(cfg, spec).eval()
    A, D, nb = spec.num_actions, spec.act_dim, spec.bins
    assert A == 5**17 and model.action_radix.dtype == torch.int64
    rng = np.random.default_rng(0)
    idx = np.r_[[0, 1, 2**31 - 1, 2**31, 2**31 + 1, 2**32 - 1, 2**32, 2**32 + 1, 2**39 + 3,
                 A - 2, A - 1], rng.integers(2**31, A, size=40)].astype(np.int64)
    bins = np_grid_bins(idx, D, nb)  # int64 [n, 17]
    action = torch.from_numpy(idx)
    got = model.action_inputs(action)
    torch.testing.assert_close(got, torch.from_numpy(bins).float() * (2.0 / (nb - 1)) - 1.0,
                               rtol=0, atol=0)
    assert model.action_of_bins(torch.from_numpy(bins)).tolist() == idx.tolist()
    mid = (spec.action_high + spec.action_low) / 2
    half = (spec.action_high - spec.action_low) / 2
    np.testing.assert_allclose(got.numpy(), (spec.action_values(idx) - mid) / half, atol=1e-6)
    # the search's step, the training unroll's and the Q head take them (no 5^17-wide table)
    state = model.root_from_latent(torch.zeros(idx.size, model.latent_dim))
    nxt, reward = model.dynamics_inference(state, action, None)
    with torch.no_grad():
        nxt2, _, _ = model.transition(state, action, None)
        q = model.q_inference(state, action)
    assert torch.isfinite(nxt).all() and torch.isfinite(reward).all()
    assert torch.isfinite(nxt2).all() and torch.isfinite(q).all()
    assert (got[9] != got[10]).sum() == 1  # A - 2 and A - 1 differ in the last actuator only


def _single_actuator_changes(spec, drawn: torch.Tensor):
    """(row, actuator i, bin b, action index) of every single-actuator change of the joint
    actions `drawn` [B, act_dim], one at a time: the index found in the grid's table (an
    enumerated grid) or from its base-`bins` digits (a sampled grid)."""
    B, D = drawn.shape
    nb = spec.bins
    table = None if spec.action_table is None else grid_bins(spec.action_table)[0].tolist()
    for r in range(B):
        for i in range(D):
            for b in range(nb):
                bins = drawn[r].tolist()
                bins[i] = b
                yield r, i, b, (table.index(bins) if table is not None else
                                sum(x * nb ** (D - 1 - j) for j, x in enumerate(bins)))


def test_cmpo_targets_move_each_actuator_toward_its_better_bins_within_the_clip():
    logp = torch.log(torch.tensor([[[0.7, 0.1, 0.1, 0.1], [0.25, 0.25, 0.25, 0.25]]]))
    # alike Q everywhere: the prior is the target
    torch.testing.assert_close(cmpo_targets(logp, torch.full((1, 2, 4), 3.0), 1.0), logp.exp())
    # actuator 0: bin 2 better by far; actuator 1: Q rises with the bin
    q = torch.tensor([[[0.0, 0.0, 50.0, 0.0], [0.0, 1.0, 2.0, 3.0]]])
    t = cmpo_targets(logp, q, 1.0)
    adv = q - (logp.exp() * q).sum(-1, keepdim=True)
    by_hand = logp.exp() * (adv / adv.std()).clamp(-1, 1).exp()
    torch.testing.assert_close(t, by_hand / by_hand.sum(-1, keepdim=True))
    assert t[0, 0, 2] > 0.25 and t[0, 0, 0] < 0.6  # the better bin gains mass ...
    assert t[0, 0, 2] / t[0, 0, 0] <= math.e ** 2 * (0.1 / 0.7) + 1e-6  # ... by exp(2c) at most
    assert (t[0, 1].diff() > 0).all()
    assert torch.allclose(t.sum(-1), torch.ones(1, 2))
    # base=uniform: the prior drops out, bins differ by exp(2c) at most
    u = cmpo_targets(logp, q, 1.0, base="uniform")
    by_hand = (adv / adv.std()).clamp(-1, 1).exp()
    torch.testing.assert_close(u, by_hand / by_hand.sum(-1, keepdim=True))
    assert float(u.max(-1).values.div(u.min(-1).values).max()) <= math.e ** 2 + 1e-4


def test_cmpo_term_trains_the_prior_toward_the_bins_the_model_rates_higher():
    """On hopper-state with the model's reward head set to pay only actuator 0's top bin
    (value head at 0), updates on the CMPO term alone raise that bin's prior probability."""
    cfg = preset("hopper-state")
    cfg = replace(cfg, train=replace(cfg.train, cmpo_weight=1.0, value_loss_weight=0.0,
                                     policy_loss_weight=0.0, dynamics_loss_weight=0.0,
                                     recon_loss_weight=0.0, kl_weight=0.0))
    spec = make_spec(cfg.env)
    model = _model(cfg, spec)
    B, nb = 16, model.bins
    obs = torch.randn(B, 2, *spec.stacked_shape)

    def paying_transition(state, action, noise, _orig=model.transition):
        nxt, r, mix = _orig(state, action, noise)
        top = (model.action_inputs(action)[:, 0] > 0.99).float()  # actuator 0 at its top bin
        logits = torch.log(twohot(top * 5.0, model.cfg.support_bins, model.cfg.support_limit)
                           + 1e-9)
        return nxt, logits, mix

    model.transition = paying_transition
    with torch.no_grad():  # the value head says 0 everywhere
        out = model.prediction.out
        out.weight[-model.value_width:] = 0
        out.bias[-model.value_width:] = torch.log(
            twohot(torch.zeros(1), model.cfg.support_bins, model.cfg.support_limit)[0] + 1e-9)
    tb = TorchBatch(obs=obs, obs_mask=torch.ones(B, 2), actions=torch.zeros(B, 1, dtype=torch.long),
                    reward_target=torch.zeros(B, 1), reward_mask=torch.zeros(B, 1),
                    value_target=torch.zeros(B, 2), value_mask=torch.zeros(B, 2),
                    policy_target=torch.full((B, 2, 12), 0.25), policy_mask=torch.zeros(B, 2))
    opt = torch.optim.Adam(model.prediction.parameters(), lr=1e-2)

    def top_prob() -> float:
        with torch.no_grad():
            mu, _ = model.representation.encode(obs[:, 0])
            logp, _ = model.predict(model.root_from_latent(mu), per_actuator=True)
        return float(logp.view(B, -1, nb)[:, 0, nb - 1].exp().mean())

    before = top_prob()
    for _ in range(30):
        terms = compute_losses(model, tb, cfg.train)
        assert terms.cmpo is not None and torch.isfinite(terms.cmpo)
        opt.zero_grad()
        terms.total.backward()
        opt.step()
    assert top_prob() > before + 0.3, (before, top_prob())


def test_cmpo_needs_a_factorized_head():
    with pytest.raises(ConfigError, match="cmpo_weight needs model.policy_head=factorized"):
        load_config("hopper-state", sets=["train.cmpo_weight=1", "model.policy_head=joint"])


# ----------------------------------------------------------------------------------------------
# The Q head (model.q_head, train.cmpo_source=q)
# ----------------------------------------------------------------------------------------------


def _fit(model, opt, tb: TorchBatch, train, steps: int) -> None:
    """`steps` updates of the whole loss on one fixed batch."""
    for _ in range(steps):
        terms = compute_losses(model, tb, train)
        opt.zero_grad()
        terms.total.backward()
        opt.step()


def _q_cfg(name: str = "hopper-state", **train):
    cfg = preset(name)
    return replace(cfg, model=replace(cfg.model, q_head=True),
                   train=replace(cfg.train, root_latent="mean", unroll_latent="mean", **train))


def test_q_loss_is_each_steps_loss_of_q_of_the_stored_action_against_its_return():
    """The Q term is head_loss(Q(s_k, a_k), z_k) over steps k = 0..K-1 (the unroll's own
    states, each step's stored action), masked where z_k or the transition is missing."""
    cfg = _q_cfg()
    spec = make_spec(cfg.env)
    model = _model(cfg, spec, seed=1)
    g = torch.Generator().manual_seed(2)
    B, K = 5, 3
    obs = torch.randn(B, K + 1, *spec.stacked_shape, generator=g)
    actions = torch.randint(0, spec.num_actions, (B, K), generator=g)
    z = torch.randn(B, K + 1, generator=g) * 30
    value_mask = torch.ones(B, K + 1)
    value_mask[0, 1] = 0
    reward_mask = torch.ones(B, K)
    reward_mask[3, 2] = 0
    tb = TorchBatch(obs=obs, obs_mask=torch.ones(B, K + 1), actions=actions,
                    reward_target=torch.zeros(B, K), reward_mask=reward_mask,
                    value_target=z, value_mask=value_mask,
                    policy_target=torch.full((B, K + 1, spec.policy_width), 0.25),
                    policy_mask=torch.ones(B, K + 1))
    with torch.no_grad():
        terms = compute_losses(model, tb, cfg.train)
        state = model.root_from_latent(model.representation.encode(obs[:, 0])[0])
        total, count = 0.0, 0.0
        for k in range(K):
            per = head_loss(model, model.q_raw(state, actions[:, k]), z[:, k])
            m = value_mask[:, k] * reward_mask[:, k]
            total, count = total + float((per * m).sum()), count + float(m.sum())
            state, _, _ = model.transition(state, actions[:, k], None)
    assert terms.q is not None
    assert float(terms.q) == pytest.approx(total / count, rel=1e-5)
    assert "learner/loss/q" in terms.metrics()


@pytest.mark.parametrize("name", ["hopper-state", "humanoid-state"])
def test_single_actuator_q_head_equals_the_q_head_one_action_at_a_time(name):
    cfg = _q_cfg(name)
    spec = make_spec(cfg.env)
    model = _model(cfg, spec, seed=3).eval()
    g = torch.Generator().manual_seed(0)
    B, D, nb = 3, model.act_dim, model.bins
    state = model.root_from_latent(torch.randn(B, model.latent_dim, generator=g))
    drawn = torch.randint(0, nb, (B, D), generator=g)
    with torch.no_grad():
        q = single_actuator_q_head(model, state, drawn)
        want = torch.empty(B, D, nb)
        for r, i, b, a in _single_actuator_changes(spec, drawn):
            want[r, i, b] = model.real_units(model.q_raw(state[r:r + 1], torch.tensor([a])))[0]
    torch.testing.assert_close(q, want, rtol=1e-4, atol=1e-4)


def test_q_head_learns_which_bin_pays_and_cmpo_from_it_moves_the_prior_there():
    """Returns that pay only for actuator 0 at its top bin: the Q head, fitted to them, rates
    that bin highest, and the CMPO term with cmpo_source=q raises its prior probability. No
    reward or value head is patched: the ranking comes from the stored returns alone."""
    cfg = _q_cfg(cmpo_weight=1.0, cmpo_source="q", value_loss_weight=0.0, policy_loss_weight=0.0,
                 dynamics_loss_weight=0.0, recon_loss_weight=0.0, kl_weight=0.0)
    spec = make_spec(cfg.env)
    model = _model(cfg, spec)
    B, nb = 64, model.bins
    g = torch.Generator().manual_seed(4)
    obs = torch.randn(B, 2, *spec.stacked_shape, generator=g)
    actions = torch.randint(0, spec.num_actions, (B, 1), generator=g)
    pays = (model.action_inputs(actions[:, 0])[:, 0] > 0.99).float() * 20.0
    tb = TorchBatch(obs=obs, obs_mask=torch.ones(B, 2), actions=actions,
                    reward_target=torch.zeros(B, 1), reward_mask=torch.ones(B, 1),
                    value_target=torch.stack([pays, torch.zeros(B)], 1),
                    value_mask=torch.ones(B, 2),
                    policy_target=torch.full((B, 2, spec.policy_width), 0.25),
                    policy_mask=torch.zeros(B, 2))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def top_prob() -> float:
        with torch.no_grad():
            mu, _ = model.representation.encode(obs[:, 0])
            logp, _ = model.predict(model.root_from_latent(mu), per_actuator=True)
        return float(logp.view(B, -1, nb)[:, 0, nb - 1].exp().mean())

    before = top_prob()
    _fit(model, opt, tb, cfg.train, 150)
    with torch.no_grad():
        state = model.root_from_latent(model.representation.encode(obs[:, 0])[0])
        q = single_actuator_q_head(model, state, torch.zeros(B, model.act_dim, dtype=torch.long))
    assert (q[:, 0].argmax(-1) == nb - 1).float().mean() > 0.9
    assert float(q[:, 0, nb - 1].mean()) == pytest.approx(20.0, abs=4.0)
    assert top_prob() > before + 0.3, (before, top_prob())


def test_cmpo_from_the_q_head_needs_one():
    with pytest.raises(ConfigError, match="cmpo_source=q needs model.q_head=true"):
        load_config("hopper-state", sets=["train.cmpo_weight=1", "train.cmpo_source=q"])
    model = _model(preset("hopper-state"), make_spec(preset("hopper-state").env))
    with pytest.raises(ValueError, match="no Q head"):
        model.q_raw(torch.zeros(1, model.state_dim), torch.zeros(1, dtype=torch.long))


def _td_batch(spec, B: int, K: int, seed: int):
    """Hand-made unrolls with every case of a next step: live, a terminated episode's final
    row, absorbing after it (no observation), and a row the replay does not hold."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, K + 1, *spec.stacked_shape, generator=g)
    obs_mask = torch.ones(B, K + 1)
    terminal = np.zeros((B, K + 1), dtype=np.float32)
    reward_mask = torch.ones(B, K)
    terminal[0, 2:] = 1  # step 2 is the final row of a termination, 3.. absorbing
    obs_mask[0, 3:] = 0
    obs_mask[1, 2:] = 0  # the replay holds nothing after step 1
    reward_mask[1, 1:] = 0
    tb = TorchBatch(obs=obs, obs_mask=obs_mask,
                    actions=torch.randint(0, spec.num_actions, (B, K), generator=g),
                    reward_target=torch.randn(B, K, generator=g) * 3, reward_mask=reward_mask,
                    value_target=torch.randn(B, K + 1, generator=g), value_mask=torch.ones(B, K + 1),
                    policy_target=torch.full((B, K + 1, spec.policy_width), 0.25),
                    policy_mask=torch.ones(B, K + 1))
    return tb, terminal


def _perturbed(model, seed: int):
    """The model with noise on every weight: the value and Q heads start at a uniform two-hot
    (0 whatever the input), which would make any target look right."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.1)
    return model


@pytest.mark.parametrize("kind", ["td_value", "td_q"])
@pytest.mark.parametrize("name", ["hopper-state", "humanoid-state"])
def test_q_td_targets_equal_a_loop_over_the_target_networks_calls(kind, name):
    """y_k = r_k + gamma b(o_{k+1}): b the target network's value there (td_value) or its Q of
    its policy's most probable action (td_q; a sampled grid: each actuator's top bin), 0 into a
    terminated episode's end; masked where no next row is held."""
    cfg = _q_cfg(name, q_target=kind)
    spec = make_spec(cfg.env)
    target = _perturbed(_model(cfg, spec, seed=5), seed=8).eval()
    B, K, gamma = 4, 4, cfg.train.discount
    tb, terminal = _td_batch(spec, B, K, seed=6)
    q_td_targets(target, tb, terminal, kind, gamma)
    for b in range(B):
        for k in range(K):
            r = float(tb.reward_target[b, k])
            if tb.reward_mask[b, k] == 0:
                assert tb.q_mask[b, k] == 0
                continue
            assert tb.q_mask[b, k] == 1
            if terminal[b, k + 1]:
                assert float(tb.q_target[b, k]) == pytest.approx(r, abs=1e-5)
                continue
            state, logits, v = target.initial_inference(tb.obs[b:b + 1, k + 1])
            if kind == "td_q":
                if spec.sampled:  # each actuator's most probable bin
                    bins = logits.view(-1, model_bins := target.bins).argmax(-1)
                    radix = model_bins ** torch.arange(target.act_dim - 1, -1, -1)
                    a = int((bins * radix).sum())
                else:
                    a = int(logits[0].argmax())
                v = target.q_inference(state, torch.tensor([a]))
            assert abs(float(v[0])) > 1e-3  # a bootstrap that is there
            assert float(tb.q_target[b, k]) == pytest.approx(r + gamma * float(v[0]), rel=1e-4,
                                                             abs=1e-4)


def test_learner_fits_the_q_head_to_td_targets_from_its_target_network():
    """Learner.update with train.q_target=td_q: the Q term it reports is the loss of Q(s_k, a_k)
    against q_td_targets from a target network that is the model as it was (the first update
    refreshes it), not against the stored returns."""
    cfg = _q_cfg("hopper-state", q_target="td_q")
    spec = make_spec(cfg.env)
    learner = Learner(cfg, spec)
    _perturbed(learner.model, seed=9)
    assert learner.target_model is not None
    B, K = 6, cfg.train.unroll_steps
    tb, terminal = _td_batch(spec, B, K, seed=7)
    batch = Batch(obs=tb.obs.numpy(), obs_mask=tb.obs_mask.numpy(), actions=tb.actions.numpy(),
                  reward_target=tb.reward_target.numpy(), reward_mask=tb.reward_mask.numpy(),
                  value_target=tb.value_target.numpy(), value_mask=tb.value_mask.numpy(),
                  policy_target=tb.policy_target.numpy(), policy_mask=tb.policy_mask.numpy(),
                  weights_version=np.zeros(B, np.int64), indices=np.arange(B),
                  terminal=terminal)
    before = build_model(spec, cfg.model).eval()
    before.load_state_dict(learner.model.state_dict())
    want_tb, _ = _td_batch(spec, B, K, seed=7)
    q_td_targets(before, want_tb, terminal, "td_q", cfg.train.discount)
    with torch.no_grad():
        want = compute_losses(before, want_tb, cfg.train).q
        stored = compute_losses(before, _td_batch(spec, B, K, seed=7)[0], cfg.train).q
    got = learner.update(batch)["learner/loss/q"]
    assert got == pytest.approx(float(want), rel=1e-4)
    assert abs(float(stored) - float(want)) > 1e-3  # the targets did change


def test_a_q_target_needs_a_q_head():
    with pytest.raises(ConfigError, match="q_target=td_q needs model.q_head=true"):
        load_config("hopper-state", sets=["train.q_target=td_q"])
    with pytest.raises(ConfigError, match="train.q_target: 'bogus'"):
        load_config("hopper-state", sets=["model.q_head=true", "train.q_target=bogus"])


def test_head_resets_renew_the_heads_only_at_their_steps_and_leave_the_rest(state_data, state_cfg):
    """train.head_reset_every: after every Nth update (at most head_resets times) the policy and
    value heads hold freshly initialised weights (a fresh two-hot value head says 0) with
    their Adam moments gone; the representation and the dynamics are those of the same update
    without the reset, and the reset draws nothing from the learner's random stream."""
    spec, _, b = state_data
    base = replace(state_cfg, model=replace(state_cfg.model, value_head="twohot"))
    cfg = replace(base, train=replace(base.train, head_reset_every=3, head_resets=1))
    learner, twin = Learner(cfg, spec), Learner(base, spec)
    resets = []
    for step in range(1, 8):
        torch.manual_seed(step)
        out = learner.update(b)
        after = torch.rand(4)
        torch.manual_seed(step)
        twin.update(b)
        torch.testing.assert_close(after, torch.rand(4), rtol=0, atol=0)  # no draw of ours
        resets.append(out.get("learner/heads_reset", 0.0))
        if step == 3:
            model = learner.model
            for name, p in model.state_dict().items():
                q = twin.model.state_dict()[name]
                if name.startswith("prediction."):
                    continue
                torch.testing.assert_close(p, q, rtol=0, atol=0, msg=name)
            assert not any(p in learner.opt.state for p in model.prediction.parameters())
            assert all(p in learner.opt.state for p in model.dynamics.parameters())
            with torch.no_grad():
                tb = TorchBatch.from_batch(b)
                z = model.representation.encode(tb.obs[:, 0])[0]
                _, v = model.predict(model.root_from_latent(z))
                _, v_twin = twin.model.predict(twin.model.root_from_latent(z))
            np.testing.assert_allclose(model.real_units(v).numpy(), 0.0, atol=1e-6)
            assert np.abs(twin.model.real_units(v_twin).numpy()).max() > 1e-3
    assert resets == [0, 0, 1, 0, 0, 0, 0]  # at 3, not at 6 (head_resets=1)
    assert any(p in learner.opt.state for p in learner.model.prediction.parameters())


@pytest.mark.parametrize("fraction", [0.25, 1.0])
def test_reanalysed_policy_targets_equal_a_plain_loop_of_one_tree_searches(state_data, state_cfg,
                                                                          fraction):
    """train.reanalyse_policy_fraction: the first ceil(f B) samples' policy rows at every step
    with an observation are the visit distribution of a fresh search at that observation, the
    one-tree reference searching each alone (actor.mcts_reference; the mean latent and no root
    noise, so no draw differs); the other rows are the stored ones; steps without an
    observation keep their mask."""
    from actor.mcts_reference import search_one
    from actor.reanalyse import policy_search
    from learner.losses import TorchBatch
    from learner.trainer import reanalyse_policies

    spec, _, b = state_data
    cfg = replace(state_cfg, search=replace(state_cfg.search, latent="mean"))
    torch.manual_seed(3)
    model = build_model(spec, cfg.model, cfg.train.value_scale).eval()
    tb = TorchBatch.from_batch(b)
    stored_t, stored_m = tb.policy_target.clone(), tb.policy_mask.clone()
    n = reanalyse_policies(model, policy_search(cfg, spec), tb, fraction, seed=5)
    B, K1 = b.obs_mask.shape
    assert n == math.ceil(fraction * B)
    checked = 0
    for i in range(B):
        for k in range(K1):
            if i >= n or b.obs_mask[i, k] == 0:
                torch.testing.assert_close(tb.policy_target[i, k], stored_t[i, k])
                assert tb.policy_mask[i, k] == stored_m[i, k]
                continue
            with torch.no_grad():
                s, lg, v = model.initial_inference(torch.as_tensor(b.obs[i, k][None]))
            visits, _, _ = search_one(model, s, lg.numpy()[0], float(v[0]), cfg.search,
                                      cfg.train.discount, np.random.default_rng(0), False)
            np.testing.assert_allclose(tb.policy_target[i, k].numpy(), visits / visits.sum(),
                                       atol=1e-6)
            assert tb.policy_mask[i, k] == 1.0
            checked += 1
    assert checked >= n  # every reanalysed sample has at least its step 0
    if fraction == 1.0:  # random bootstrap rows held no policy target; now they do
        assert (tb.policy_mask > stored_m).any()


def test_learner_reanalyses_policies_with_its_target_network(state_data, state_cfg):
    from actor.reanalyse import policy_search

    spec, _, b = state_data
    cfg = replace(state_cfg, train=replace(state_cfg.train, reanalyse_policy_fraction=0.5))
    with pytest.raises(ValueError, match="inline runs only"):  # no search handed in
        Learner(cfg, spec)
    learner = Learner(cfg, spec, policy_search=policy_search(cfg, spec))
    assert learner.target_model is not None
    out = learner.update(b)
    assert out["learner/policy_reanalysed_frac"] == math.ceil(0.5 * b.size) / b.size
    assert "learner/policy_reanalysed_frac" not in Learner(state_cfg, spec).update(b)


# The actor (train.actor_weight): DDPG's objective through the Q head
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["hopper-state", "humanoid-state"])
def test_bin_values_are_each_actuators_action_inputs(name):
    """Row i of bin_values() holds actuator i's value in [-1, 1] at each bin, what the
    dynamics and the Q head read for an action with that bin (grid and sampled grid)."""
    cfg = _q_cfg(name)
    spec = make_spec(cfg.env)
    model = _model(cfg, spec)
    g = torch.Generator().manual_seed(5)
    bins = torch.randint(0, model.bins, (20, model.act_dim), generator=g)
    want = model.action_inputs(model.action_of_bins(bins))
    got = model.bin_values().gather(1, bins.t()).t()
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(model.bin_values()[0], torch.linspace(-1, 1, model.bins))


def _actor_batch(spec, B: int, seed: int) -> TorchBatch:
    g = torch.Generator().manual_seed(seed)
    return TorchBatch(obs=torch.randn(B, 2, *spec.stacked_shape, generator=g),
                      obs_mask=torch.ones(B, 2),
                      actions=torch.randint(0, spec.num_actions, (B, 1), generator=g),
                      reward_target=torch.zeros(B, 1), reward_mask=torch.ones(B, 1),
                      value_target=torch.zeros(B, 2), value_mask=torch.ones(B, 2),
                      policy_target=torch.full((B, 2, spec.policy_width), 0.25),
                      policy_mask=torch.ones(B, 2))


def test_actor_term_is_minus_q_at_the_expected_action_and_leaves_the_q_head_alone():
    """The term equals -mean Q(s_0, a) / mean |Q|, a_i = sum_b pi_i(b) v_b, computed here by
    hand from the Q head's own layers; its gradient reaches the policy head and not the Q
    head's weights."""
    cfg = _q_cfg(actor_weight=1.0, value_loss_weight=0.0, policy_loss_weight=0.0,
                 q_loss_weight=0.0, dynamics_loss_weight=0.0, recon_loss_weight=0.0,
                 kl_weight=0.0)
    spec = make_spec(cfg.env)
    model = _perturbed(_model(cfg, spec, seed=2), seed=7)  # Q starts at 0 otherwise
    tb = _actor_batch(spec, 6, seed=3)
    terms = compute_losses(model, tb, cfg.train)
    with torch.no_grad():
        state = model.root_from_latent(model.representation.encode(tb.obs[:, 0])[0])
        logp, _ = model.predict(state, per_actuator=True)
        p = logp.view(6, model.act_dim, model.bins).exp()
        values = torch.linspace(-1, 1, model.bins)
        a = (p * values).sum(-1)
        q = model.real_units(model.q_net(torch.cat([model.features(state), a], -1)))
        want = -(q / q.abs().mean()).mean()
    assert terms.actor is not None and "learner/loss/actor" in terms.metrics()
    assert float(want) != pytest.approx(0.0, abs=0.05)
    assert float(terms.actor.detach()) == pytest.approx(float(want), rel=1e-4)
    model.zero_grad()
    terms.total.backward()
    assert all(p.grad is None or float(p.grad.abs().max()) == 0 for p in model.q_net.parameters())
    assert float(model.prediction.out.weight.grad.abs().max()) > 0


def test_actor_moves_the_policy_toward_the_bins_the_q_head_rates_higher():
    """Returns that pay only for actuator 0 near its top value: the Q head fits them from
    random moves, and the actor term alone (no visit target) moves actuator 0's expected
    action up and its top bin's probability with it, while actuators the returns ignore do
    not go far."""
    cfg = _q_cfg(actor_weight=1.0, value_loss_weight=0.0, policy_loss_weight=0.0,
                 dynamics_loss_weight=0.0, recon_loss_weight=0.0, kl_weight=0.0)
    spec = make_spec(cfg.env)
    model = _model(cfg, spec)
    B, nb = 64, model.bins
    tb = _actor_batch(spec, B, seed=4)
    pays = (model.action_inputs(tb.actions[:, 0])[:, 0] + 1.0) * 10.0  # 0 at -1, 20 at +1
    tb.value_target = torch.stack([pays, torch.zeros(B)], 1)
    tb.policy_mask = torch.zeros(B, 2)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def probs() -> torch.Tensor:
        with torch.no_grad():
            mu, _ = model.representation.encode(tb.obs[:, 0])
            logp, _ = model.predict(model.root_from_latent(mu), per_actuator=True)
        return logp.view(B, -1, nb).exp().mean(0)  # [act_dim, bins]

    before = probs()
    _fit(model, opt, tb, cfg.train, 200)
    after = probs()
    assert float(after[0, nb - 1]) > float(before[0, nb - 1]) + 0.4, (before[0], after[0])
    values = model.bin_values()
    assert float((after[0] * values[0]).sum()) > 0.6


def test_actor_needs_a_q_head_and_a_factorized_head():
    with pytest.raises(ConfigError, match="actor_weight needs model.q_head=true"):
        load_config("hopper-state", sets=["train.actor_weight=1"])
    with pytest.raises(ConfigError, match="actor_weight needs model.policy_head=factorized"):
        load_config("hopper-state", sets=["train.actor_weight=1", "model.q_head=true",
                                          "model.policy_head=joint"])


def test_q_on_encoded_states_fits_each_real_observations_mean_latent():
    """train.q_states=encoded: the Q term is head_loss(Q(h(o_k), a_k), z_k) with h(o_k) the
    encoder's mean of step k's own observation (not the unroll's imagined state), and the
    actor reads Q at step 0's mean as well."""
    cfg = _q_cfg(q_states="encoded", actor_weight=1.0)
    cfg = replace(cfg, train=replace(cfg.train, root_latent="sample", unroll_latent="sample"))
    spec = make_spec(cfg.env)
    model = _perturbed(_model(cfg, spec, seed=1), seed=8)
    g = torch.Generator().manual_seed(6)
    B, K = 5, 3
    obs = torch.randn(B, K + 1, *spec.stacked_shape, generator=g)
    actions = torch.randint(0, spec.num_actions, (B, K), generator=g)
    z = torch.randn(B, K + 1, generator=g) * 30
    reward_mask = torch.ones(B, K)
    reward_mask[2, 1] = 0
    tb = TorchBatch(obs=obs, obs_mask=torch.ones(B, K + 1), actions=actions,
                    reward_target=torch.zeros(B, K), reward_mask=reward_mask,
                    value_target=z, value_mask=torch.ones(B, K + 1),
                    policy_target=torch.full((B, K + 1, spec.policy_width), 0.25),
                    policy_mask=torch.ones(B, K + 1))
    torch.manual_seed(0)  # z0's draw is the loss's first
    terms = compute_losses(model, tb, cfg.train)
    with torch.no_grad():
        total, count = 0.0, 0.0
        for k in range(K):
            s_k = model.root_from_latent(model.representation.encode(obs[:, k])[0])
            per = head_loss(model, model.q_raw(s_k, actions[:, k]), z[:, k])
            total, count = total + float((per * reward_mask[:, k]).sum()), \
                count + float(reward_mask[:, k].sum())
        # the actor: the policy at the draw the unroll starts from, Q at step 0's mean
        mu0, logvar0 = model.representation.encode(obs[:, 0])
        torch.manual_seed(0)
        z0 = mu0 + (0.5 * logvar0).exp() * torch.randn_like(mu0)
        logp, _ = model.predict(model.root_from_latent(z0), per_actuator=True)
        a = (logp.view(B, model.act_dim, model.bins).exp() * model.bin_values()).sum(-1)
        q = model.q_of_values(model.root_from_latent(mu0), a)
        want = -(q / q.abs().mean()).mean()
    assert float(terms.q.detach()) == pytest.approx(total / count, rel=1e-5)
    assert float(terms.actor.detach()) == pytest.approx(float(want), rel=1e-4)


def test_q_states_must_be_known():
    with pytest.raises(ConfigError, match="train.q_states"):
        load_config("hopper-state", sets=["train.q_states=imagined"])


def test_twin_critics_give_the_smaller_q_and_are_both_fitted():
    """model.q_twin: q_inference (the TD targets', the search's) is the minimum of the two
    critics' Qs, each read off its own layers here; the Q term is the sum of the two critics'
    losses; the actor climbs the first critic alone."""
    cfg = _q_cfg(actor_weight=1.0)
    cfg = replace(cfg, model=replace(cfg.model, q_twin=True))
    spec = make_spec(cfg.env)
    model = _perturbed(_model(cfg, spec, seed=3), seed=9)
    assert model.q_net2 is not None
    g = torch.Generator().manual_seed(1)
    B, K = 6, 2
    obs = torch.randn(B, K + 1, *spec.stacked_shape, generator=g)
    actions = torch.randint(0, spec.num_actions, (B, K), generator=g)
    z = torch.randn(B, K + 1, generator=g) * 30
    tb = TorchBatch(obs=obs, obs_mask=torch.ones(B, K + 1), actions=actions,
                    reward_target=torch.zeros(B, K), reward_mask=torch.ones(B, K),
                    value_target=z, value_mask=torch.ones(B, K + 1),
                    policy_target=torch.full((B, K + 1, spec.policy_width), 0.25),
                    policy_mask=torch.ones(B, K + 1))
    terms = compute_losses(model, tb, cfg.train)
    with torch.no_grad():
        state = model.root_from_latent(model.representation.encode(obs[:, 0])[0])
        x = torch.cat([model.features(state), model.action_inputs(actions[:, 0])], -1)
        q1, q2 = model.real_units(model.q_net(x)), model.real_units(model.q_net2(x))
        assert float((q1 - q2).abs().max()) > 1e-3
        torch.testing.assert_close(model.q_inference(state, actions[:, 0]), torch.minimum(q1, q2))
        total = 0.0
        for net in (model.q_net, model.q_net2):
            s, per = state, []
            for k in range(K):
                xk = torch.cat([model.features(s), model.action_inputs(actions[:, k])], -1)
                per.append(head_loss(model, net(xk), z[:, k]).mean())
                s, _, _ = model.transition(s, actions[:, k], None)
            total += float(torch.stack(per).mean())
        logp, _ = model.predict(state, per_actuator=True)
        a = (logp.view(B, model.act_dim, model.bins).exp() * model.bin_values()).sum(-1)
        q = model.real_units(model.q_net(torch.cat([model.features(state), a], -1)))
        want_actor = -(q / q.abs().mean()).mean()
    assert float(terms.q.detach()) == pytest.approx(total, rel=1e-5)
    assert float(terms.actor.detach()) == pytest.approx(float(want_actor), rel=1e-4)
    with pytest.raises(ConfigError, match="q_twin needs model.q_head=true"):
        load_config("hopper-state", sets=["model.q_twin=true"])


@pytest.mark.parametrize("steps", [2, 3, 5])
def test_n_step_q_targets_equal_a_plain_loop(steps):
    """train.q_td_steps=n: y_k sums r_k .. r_(k+n-1) discounted and bootstraps from the target
    network's Q at the policy's mode where the sum ends; it ends early at a termination
    (bootstrap 0) and before a transition the replay does not hold (bootstrap at the
    observation reached), computed one row and one step at a time here."""
    cfg = _q_cfg("hopper-state", q_target="td_q")
    spec = make_spec(cfg.env)
    target = _perturbed(_model(cfg, spec, seed=5), seed=8).eval()
    B, K, gamma = 4, 5, cfg.train.discount
    tb, terminal = _td_batch(spec, B, K, seed=6)
    tb.reward_mask[2, 3] = 0  # a hole after step 2 in row 2: sums from 0..2 stop at o_3
    q_td_targets(target, tb, terminal, "td_q", gamma, steps)

    def boot(b: int, j: int) -> float:  # b(o_j)
        state, logits, _ = target.initial_inference(tb.obs[b:b + 1, j])
        return float(target.q_inference(state, logits.argmax(-1))[0])

    for b in range(B):
        for k in range(K):
            if tb.reward_mask[b, k] == 0:
                assert tb.q_mask[b, k] == 0
                continue
            y, j, want_mask = 0.0, k, 1.0
            while True:
                y += gamma ** (j - k) * float(tb.reward_target[b, j])
                j += 1
                if terminal[b, j]:
                    break
                if j == min(k + steps, K) or tb.reward_mask[b, j] == 0:
                    if tb.obs_mask[b, j] > 0:
                        y += gamma ** (j - k) * boot(b, j)
                    else:
                        want_mask = 0.0
                    break
            assert float(tb.q_mask[b, k]) == want_mask, (b, k)
            if want_mask:
                assert float(tb.q_target[b, k]) == pytest.approx(y, rel=1e-4, abs=1e-4), (b, k)
    with pytest.raises(ConfigError, match="train.q_td_steps"):
        load_config("hopper-state", sets=["model.q_head=true", "train.q_target=td_q",
                                          "train.q_td_steps=6"])


def test_real_support_mean_is_what_the_heads_fit_and_the_search_reads():
    """model.support_mean=real: head_loss is the cross-entropy to twohot_real of the target,
    and real_units decodes logits as the mean of the bins' real values, so the log of a
    target's two-hot reads back as the target."""
    from shared.support import twohot_real

    cfg = preset("hopper-state")
    cfg = replace(cfg, model=replace(cfg.model, support_mean="real"))
    model = _model(cfg, make_spec(cfg.env))
    x = torch.tensor([-250.0, -3.0, 0.0, 0.4, 17.0, 860.0])
    p = twohot_real(x, model.value_support)
    torch.testing.assert_close(model.real_units(p.clamp_min(1e-30).log()), x, rtol=1e-4, atol=1e-3)
    raw = torch.randn(len(x), model.value_width, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(head_loss(model, raw, x),
                               -(p * torch.log_softmax(raw, -1)).sum(-1))
    symlog_model = _model(preset("hopper-state"), make_spec(cfg.env))
    assert not torch.allclose(symlog_model.real_units(raw), model.real_units(raw))
    with pytest.raises(ConfigError, match="model.support_mean"):
        load_config("hopper-state", sets=["model.support_mean=geometric"])


def test_td_targets_carry_values_one_discounted_step_per_target_refresh():
    """On fixed data whose every reward is 1 (HalfCheetah random play cut at 100 steps: no
    terminations), every value is 1 / (1 - gamma). Targets bootstrapped from a target network
    refreshed every R updates can carry at most n discounted steps per refresh: after m
    refreshes the Q head on one-step TD targets holds at most (1 - gamma^m) / (1 - gamma), the
    value head on reanalysed 5-step targets (1 - gamma^(5m)) / (1 - gamma). The learner gets
    near both bounds, and the Q head stays well below the fixed point: the TD path propagates
    what its targets allow, and that rate is the critic's limit (train.q_td_steps,
    train.target_update_every)."""
    base = preset("halfcheetah-state")
    R, refreshes, gamma = 50, 6, 0.9
    cfg = replace(
        base, env=replace(base.env, max_episode_steps=100),
        model=replace(base.model, q_head=True),
        train=replace(base.train, q_target="td_q", q_states="encoded", reanalyse_fraction=1.0,
                      target_update_every=R, discount=gamma, td_steps=5, batch_size=128))
    from replay.buffer import make_replay

    spec = make_spec(cfg.env)
    buf = make_replay(cfg, spec)
    sp = SelfPlay(cfg, spec, None, num_envs=4, seed=3, mode="random")
    for _ in range(300):
        for seg in sp.play_move()[1]:
            buf.add(seg)
    sp.close()
    buf.reward[:] = 1.0
    torch.manual_seed(0)
    learner = Learner(cfg, spec)
    rng = np.random.default_rng(0)
    t = cfg.train
    for _ in range(R * refreshes):
        learner.update(buf.sample(t.batch_size, t.unroll_steps, t.td_steps, gamma, rng,
                                  bootstrap_obs=True))
    b = buf.sample(512, t.unroll_steps, t.td_steps, gamma, rng)
    with torch.no_grad():
        state, _, v = learner.model.initial_inference(torch.as_tensor(b.obs[:, 0]))
        q = learner.model.q_inference(state, torch.as_tensor(b.actions[:, 0]))
    # the last refresh was at update R * (refreshes - 1): the Q head fits targets from a
    # network that had `refreshes - 1` refreshes' worth, one more step on top
    q_bound = (1 - gamma ** refreshes) / (1 - gamma)
    v_bound = (1 - gamma ** (5 * refreshes)) / (1 - gamma)
    fixed = 1 / (1 - gamma)
    assert 0.75 * q_bound < float(q.mean()) < 1.05 * q_bound < 0.6 * fixed
    assert 0.8 * v_bound < float(v.mean()) < 1.05 * fixed

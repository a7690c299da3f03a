"""The learner's fast path (bf16 convolutions, NHWC layout, batched heads, fused Adam) against
the plain fp32 eager step, on the same batch and weights; the `device` setting."""

from __future__ import annotations

import io
from dataclasses import replace

import pytest
import torch

from bench.learner import synthetic_batch
from learner.losses import TorchBatch, compute_losses
from learner.trainer import Learner
from shared.config import ConfigError, apply_overrides, preset
from shared.device import cuda_available, resolve_conv_dtype, resolve_device
from shared.envs import make_spec
from shared.models import build_model

TERMS = ("total", "latent_nll", "reward", "value", "policy", "recon", "kl")


@pytest.fixture(scope="module")
def setup():
    # the smoke preset's pixel model (32x32 frames, two per stack) with the hopper preset's
    # heads: factorized policy, two-hot value and reward, decoder rebuilding the whole stack
    cfg = apply_overrides(preset("smoke"), {"model.policy_head": "factorized",
                                            "model.value_head": "twohot",
                                            "model.decode_stack": True, "device": "cpu"})
    spec = make_spec(cfg.env)
    return cfg, spec, synthetic_batch(cfg, spec, seed=3)


def _terms_and_grads(learner: Learner, batch, seed: int = 7):
    """Loss terms and the flat gradient of `total`, one forward/backward, no optimiser step."""
    tb = TorchBatch.from_batch(batch, learner.device)
    learner.model.train()
    learner.model.zero_grad(set_to_none=True)
    torch.manual_seed(seed)  # the same reparametrisation and MDN noise draws on both paths
    terms = compute_losses(learner.model, tb, learner.cfg.train, batched_heads=not learner.plain)
    terms.total.backward()
    grads = torch.cat([p.grad.reshape(-1) for p in learner.model.parameters()])
    return {k: float(getattr(terms, k).detach()) for k in TERMS}, grads


def _pair(cfg, spec, precision: str):
    cfg = replace(cfg, train=replace(cfg.train, precision=precision, channels_last=True))
    plain, fast = Learner(cfg, spec, plain=True), Learner(cfg, spec)
    fast.model.load_state_dict(plain.model.state_dict())
    return plain, fast


def test_fp32_fast_path_equals_plain_step(setup):
    """NHWC layout, batched heads, one-pass uint8 -> float: the same numbers to float rounding."""
    cfg, spec, batch = setup
    plain, fast = _pair(cfg, spec, "fp32")
    assert fast.conv_dtype is None and fast.model.representation.channels_last
    tp, gp = _terms_and_grads(plain, batch)
    tf, gf = _terms_and_grads(fast, batch)
    for k in TERMS:
        assert tf[k] == pytest.approx(tp[k], rel=1e-5, abs=1e-6), k
    assert torch.allclose(gf, gp, rtol=1e-4, atol=1e-6)


def test_bf16_fast_path_matches_plain_step_within_tolerance(setup):
    """bf16 convolutions (forced, whatever the CPU): every loss term within 0.5% (1e-4
    absolute) of the fp32 step's, the gradient within 1% in norm and 0.999 in cosine (measured
    on this batch: 4e-4 on the KL, 1e-5 on recon, cosine 0.999998)."""
    cfg, spec, batch = setup
    plain, fast = _pair(cfg, spec, "bf16")
    assert fast.conv_dtype == torch.bfloat16
    tp, gp = _terms_and_grads(plain, batch)
    tf, gf = _terms_and_grads(fast, batch)
    for k in TERMS:
        assert tf[k] == pytest.approx(tp[k], rel=5e-3, abs=1e-4), (k, tf[k], tp[k])
    cos = float(torch.nn.functional.cosine_similarity(gf, gp, dim=0))
    assert cos > 0.999, cos
    assert float(gf.norm() / gp.norm()) == pytest.approx(1.0, abs=0.01)


def test_fast_learner_updates_track_plain_and_checkpoint_loads_anywhere(setup):
    """A few real updates of both paths from the same weights stay close; the fast learner's
    weights (NHWC parameters) load into a plain model, through torch.save / weights_only."""
    cfg, spec, batch = setup
    plain, fast = _pair(cfg, spec, "auto")
    for _ in range(3):
        torch.manual_seed(0)
        mp = plain.update(batch)
        torch.manual_seed(0)
        mf = fast.update(batch)
    assert mf["learner/loss/total"] == pytest.approx(mp["learner/loss/total"], rel=3e-2)
    buf = io.BytesIO()
    torch.save(fast.model.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, map_location="cpu", weights_only=True)
    plain.model.load_state_dict(state)
    for (k, a), b in zip(plain.model.state_dict().items(), fast.model.state_dict().values(),
                         strict=True):
        assert torch.equal(a, b), k
    assert all(v.is_contiguous() for v in fast.weights().values())


def test_device_setting_resolves_and_refuses():
    if cuda_available():
        assert resolve_device("auto").type == "cuda"
    else:
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(ConfigError, match="no CUDA device"):
            resolve_device("cuda")
        with pytest.raises(ConfigError, match="no CUDA device"):
            Learner(apply_overrides(preset("smoke"), {"device": "cuda"}), None)
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match="device"):
        apply_overrides(preset("smoke"), {"device": "tpu"})
    assert resolve_conv_dtype("fp32", torch.device("cpu")) is None
    assert resolve_conv_dtype("bf16", torch.device("cpu")) == torch.bfloat16
    assert resolve_conv_dtype("auto", torch.device("cuda")) == torch.bfloat16


def test_learners_own_model_searches_with_its_current_weights():
    """Inline evaluation searches with the learner's own model between updates. The fused Adam
    changes the weights in place without bumping their version counters, which the search's
    cached action embedding was keyed on: before December 24 the embedding kept the weights of
    its first use, so inline evaluations of enumerated-grid presets searched a stale model
    (hop-lh01-s3: 4.4 in eval.csv where its checkpoint scores 1013). Here the dynamics step the
    search calls, after real updates, equals a fresh copy's to the last bit."""
    cfg = apply_overrides(preset("hopper-state"), {"device": "cpu", "train.batch_size": 8})
    spec = make_spec(cfg.env)
    learner = Learner(cfg, spec)
    assert learner.opt.defaults.get("fused"), "the path under test is the fused Adam"
    batch = synthetic_batch(cfg, spec, seed=3)
    model = learner.model
    gen = torch.Generator().manual_seed(0)
    state = torch.randn(6, sum(model._fast_params().sizes), generator=gen)
    actions = torch.arange(6)
    before = model.dynamics_inference(state, actions, None)  # builds the cache
    for _ in range(3):
        learner.update(batch)
    fresh = build_model(spec, cfg.model, cfg.train.value_scale)
    fresh.load_state_dict(model.state_dict())
    got, want = model.dynamics_inference(state, actions, None), fresh.dynamics_inference(
        state, actions, None)
    assert not torch.equal(before[0], want[0])  # the updates moved the dynamics
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])

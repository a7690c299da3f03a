"""shared.support: symlog, the two-hot encoding and its decoding on the categorical support."""

from __future__ import annotations

import math

import pytest
import torch

from shared.support import centres, decode, decode_real_on, symexp, symlog, twohot, twohot_real

BINS, LIMIT = 101, 10.0


def test_symexp_inverts_symlog_and_symlog_is_odd():
    x = torch.linspace(-5000, 5000, 2001, dtype=torch.float64)
    torch.testing.assert_close(symexp(symlog(x)), x, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(symlog(-x), -symlog(x))
    assert float(symlog(torch.tensor(math.e - 1))) == pytest.approx(1.0)


def test_centres_span_the_support_symmetrically_with_zero_in_the_middle():
    c = centres(BINS, LIMIT)
    assert c.shape == (BINS,) and float(c[0]) == -LIMIT and float(c[-1]) == LIMIT
    assert float(c[BINS // 2]) == 0.0
    torch.testing.assert_close(c, -c.flip(0), rtol=0, atol=0)
    torch.testing.assert_close(c.diff(), torch.full((BINS - 1,), 2 * LIMIT / (BINS - 1)))


@pytest.mark.parametrize("bins,limit", [(BINS, LIMIT), (21, 5.0), (4, 3.0)])
def test_twohot_rows_sum_to_one_on_two_neighbouring_bins_with_mean_symlog_x(bins, limit):
    x = torch.cat([torch.linspace(-5000, 5000, 4001), torch.tensor([0.0, 1e-3, -1e-3])])
    p = twohot(x, bins, limit)
    assert p.shape == (x.numel(), bins) and (p >= 0).all()
    torch.testing.assert_close(p.sum(-1), torch.ones(x.numel()))
    nz = (p > 0).float()
    lowest, highest = nz.argmax(-1), bins - 1 - nz.flip(-1).argmax(-1)
    assert (highest - lowest <= 1).all()  # one bin, or two neighbours
    mean = p @ centres(bins, limit)
    torch.testing.assert_close(mean, symlog(x).clamp(-limit, limit), rtol=1e-5, atol=1e-5)


def test_twohot_puts_all_mass_on_a_bin_centre():
    c = centres(BINS, LIMIT)
    p = twohot(symexp(c), BINS, LIMIT)
    torch.testing.assert_close(p, torch.eye(BINS), rtol=0, atol=1e-4)
    assert (p.argmax(-1) == torch.arange(BINS)).all()
    # half way between two centres: half on each
    mid = twohot(symexp((c[10] + c[11]) / 2).unsqueeze(0), BINS, LIMIT)[0]
    torch.testing.assert_close(mid[10:12], torch.tensor([0.5, 0.5]), rtol=0, atol=1e-4)
    assert mid.sum() - mid[10:12].sum() == 0


def test_twohot_clips_to_the_end_bins_outside_the_support():
    p = twohot(torch.tensor([-1e9, 1e9, float("inf"), -float("inf")]), BINS, LIMIT)
    want = torch.zeros(4, BINS)
    want[0, 0] = want[1, -1] = want[2, -1] = want[3, 0] = 1
    torch.testing.assert_close(p, want, rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_decode_of_log_twohot_round_trips(dtype):
    x = torch.cat([torch.linspace(-5000, 5000, 10_001, dtype=dtype),
                   torch.tensor([0.0, 1e-4, -0.37, 0.5, 21000.0], dtype=dtype)])
    back = decode(twohot(x, BINS, LIMIT).log(), BINS, LIMIT)
    assert back.dtype == dtype
    # inside the support: float rounding of symlog, the interpolation and symexp only
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(back, x, rtol=tol, atol=tol)
    assert float(decode(twohot(torch.zeros(1), BINS, LIMIT).log(), BINS, LIMIT)) == 0.0
    # outside it the end centre comes back: symexp(limit)
    small = decode(twohot(x, 21, 5.0).log(), 21, 5.0)
    edge = math.expm1(5.0)
    inside = x.abs() < edge
    torch.testing.assert_close(small[inside], x[inside], rtol=tol, atol=tol)
    torch.testing.assert_close(small[~inside].abs(), torch.full_like(small[~inside], edge))


def test_decode_of_uniform_logits_is_zero_and_follows_batch_dims():
    assert float(decode(torch.zeros(BINS), BINS, LIMIT).abs()) < 1e-6
    logits = torch.randn(3, 4, BINS)
    out = decode(logits, BINS, LIMIT)
    assert out.shape == (3, 4)
    want = symexp((logits.softmax(-1) * centres(BINS, LIMIT)).sum(-1))
    torch.testing.assert_close(out, want)


@pytest.mark.parametrize("bins,limit", [(BINS, LIMIT), (21, 5.0)])
def test_real_twohot_has_mean_x_in_real_units_on_twohots_two_bins(bins, limit):
    c = centres(bins, limit)
    x = torch.tensor([-3000.0, -42.5, -1.0, -0.3, 0.0, 0.01, 0.7, 3.0, 55.0, 140.0, 9000.0])
    x = x.clamp(float(symexp(c[0])), float(symexp(c[-1])))
    p = twohot_real(x, c)
    torch.testing.assert_close(p.sum(-1), torch.ones(len(x)))
    torch.testing.assert_close(p @ symexp(c).double().float(), x, rtol=1e-5, atol=1e-4)
    # the same two bins twohot() uses, each weight in [0, 1]
    assert ((twohot(x, bins, limit) > 0) | (p == 0)).all()
    assert (p >= 0).all() and ((p > 0).sum(-1) <= 2).all()
    # decode_real_on of its log gives x back
    back = decode_real_on(p.clamp_min(1e-30).log(), symexp(c))
    torch.testing.assert_close(back, x, rtol=1e-4, atol=1e-3)
    # outside the support: the end bin
    ends = twohot_real(torch.tensor([-1e12, 1e12]), c)
    assert float(ends[0, 0]) == 1.0 and float(ends[1, -1]) == 1.0


def test_a_head_fitted_to_spread_targets_predicts_their_mean_only_in_real_units():
    """Logits fitted by cross-entropy to targets -5 and 100 in equal parts: decoded in real
    units they give the targets' mean, 47.5; the symlog decoding gives symexp of the mean
    symlog, ~3.1: the shrinkage model.support_mean=real removes."""
    c = centres(BINS, LIMIT)
    targets = torch.tensor([-5.0, 100.0])
    for kind in ("real", "symlog"):
        logits = torch.zeros(BINS, requires_grad=True)
        opt = torch.optim.Adam([logits], lr=0.1)
        probs = twohot_real(targets, c) if kind == "real" else twohot(targets, BINS, LIMIT)
        for _ in range(1500):
            loss = -(probs * torch.log_softmax(logits, -1)).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            real = float(decode_real_on(logits, symexp(c)))
            sym = float(decode(logits, BINS, LIMIT))
        if kind == "real":
            assert real == pytest.approx(47.5, abs=0.5)
        else:
            want = float(symexp((symlog(targets)).mean()))
            assert sym == pytest.approx(want, abs=0.1) and want < 3.5

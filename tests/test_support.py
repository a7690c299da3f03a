"""shared.support: symlog, the two-hot encoding and its decoding on the categorical support."""

from __future__ import annotations

import math

import pytest
import torch

from shared.support import centres, decode, symexp, symlog, twohot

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

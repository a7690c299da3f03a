"""The fused convolution + ReLU of the learner's CPU fast path against F.conv2d / F.relu:
outputs and the gradients of input, weight and bias."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from shared.fused_convs import conv_relu, deconv_relu, fused_available, onednn_bf16

pytestmark = pytest.mark.skipif(not fused_available(torch.zeros(1)),
                                reason="torch built without oneDNN (mkldnn)")


def _case(transposed: bool, dtype: torch.dtype, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    cin, cout = (16, 8) if transposed else (6, 16)
    side = 8 if transposed else 32
    x = torch.randn(4, cin, side, side, generator=g)
    w = torch.randn(cin, cout, 4, 4, generator=g) * 0.2 if transposed else \
        torch.randn(cout, cin, 4, 4, generator=g) * 0.2
    b = torch.randn(cout, generator=g) * 0.1
    grad_out = torch.randn(4, cout, side * 2 if transposed else side // 2,
                           side * 2 if transposed else side // 2, generator=g)
    cl = torch.channels_last
    leaves = [t.to(dtype).contiguous(memory_format=cl if t.dim() == 4 else torch.contiguous_format)
              .requires_grad_() for t in (x, w, b)]
    return leaves, grad_out.to(dtype).contiguous(memory_format=cl)


def _fns(transposed: bool):
    """(fused, unfused reference) of relu(conv) or relu(conv_transpose), stride 2, padding 1."""
    if transposed:
        return (lambda x, w, b: deconv_relu(x, w, b, 2, 1),
                lambda x, w, b: F.relu(F.conv_transpose2d(x, w, b, 2, 1)))
    return (lambda x, w, b: conv_relu(x, w, b, 2, 1),
            lambda x, w, b: F.relu(F.conv2d(x, w, b, 2, 1)))


def _run(fn, leaves, grad_out):
    ins = [t.detach().clone().requires_grad_() for t in leaves]
    y = fn(*ins)
    y.backward(grad_out)
    return y.detach().float(), [t.grad.float() for t in ins]


@pytest.mark.parametrize("transposed", [False, True])
def test_fused_equals_unfused_fp32(transposed):
    leaves, grad_out = _case(transposed, torch.float32)
    fused, plain = _fns(transposed)
    y_f, g_f = _run(fused, leaves, grad_out)
    y_p, g_p = _run(plain, leaves, grad_out)
    assert (y_p == 0).float().mean() > 0.2  # the ReLU cut part of the map: its mask is tested
    torch.testing.assert_close(y_f, y_p, rtol=1e-5, atol=1e-5)
    for name, a, b in zip(("input", "weight", "bias"), g_f, g_p, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4, msg=name)


@pytest.mark.skipif(not fused_available(torch.zeros(1)) or not onednn_bf16(),
                    reason="this CPU's oneDNN has no bf16 convolutions (the fast path then "
                           "takes the autocast route, tests/test_fast_update.py)")
@pytest.mark.parametrize("transposed", [False, True])
def test_fused_equals_unfused_bf16(transposed):
    """In bf16 (the fast path's dtype, NHWC) the fused call gives what conv + relu give in bf16,
    to bf16 rounding (a relative norm: an output that rounds to the other side of 0 moves its
    whole gradient), and keeps the NHWC layout."""
    leaves, grad_out = _case(transposed, torch.bfloat16)
    fused, plain = _fns(transposed)
    y_f, g_f = _run(fused, leaves, grad_out)
    y_p, g_p = _run(plain, leaves, grad_out)
    assert fused(*leaves).is_contiguous(memory_format=torch.channels_last)
    rel = lambda a, b: float((a - b).norm() / b.norm())  # noqa: E731
    assert rel(y_f, y_p) < 1e-2
    for name, a, b in zip(("input", "weight", "bias"), g_f, g_p, strict=True):
        assert rel(a, b) < 2e-2, name

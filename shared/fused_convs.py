"""Convolution + ReLU in one oneDNN call on the CPU, with its backward: the learner's fast path.

On a CPU core a separate ReLU pass over a bf16 feature map costs about half of its convolution
(measured on a hopper batch: conv 1.7 ms, ReLU 1.2 ms on the 160 x 16 x 32 x 32 map; the
fused call 2.1 ms), because bf16 elementwise kernels are slow there. oneDNN applies the ReLU
as a post-op of the convolution while the output is still in cache. PyTorch exposes that op
(`torch.ops.mkldnn._convolution_pointwise`, what torch.compile's CPU backend emits) without an
autograd formula; the Functions below give it the plain backward: the ReLU's mask from the
saved output, then aten's own `convolution_backward`. The same numbers as F.conv2d + F.relu
(tests/test_fused_convs.py); the plain fp32 path never uses them.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F


@functools.cache
def onednn_bf16() -> bool:
    """True where oneDNN runs bf16 convolutions on this CPU (AVX512 BW/VL/DQ or AVX-NE-CONVERT;
    an AMD EPYC without AVX512 has neither, and the op then raises)."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def fused_available(x: torch.Tensor, dtype: torch.dtype | None = None) -> bool:
    """True where the fused op can run on x in `dtype` (default x's): a CPU tensor, a torch
    build with oneDNN and, for bf16, a CPU whose oneDNN has bf16 convolutions."""
    if not (x.device.type == "cpu" and torch.backends.mkldnn.is_available()
            and hasattr(torch.ops.mkldnn, "_convolution_pointwise")):
        return False
    return (dtype or x.dtype) != torch.bfloat16 or onednn_bf16()


class _ConvReLU(torch.autograd.Function):
    """relu(conv) or, `transposed`, relu(conv_transpose) as one oneDNN call; the backward is
    the ReLU's mask from the saved output, then aten's convolution_backward."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride: int, padding: int,  # type: ignore[override]
                transposed: bool):
        if transposed:
            y = torch.ops.mkldnn._convolution_transpose_pointwise(
                x, weight, bias, [padding] * 2, [0, 0], [stride] * 2, [1, 1], 1, "relu", [], "")
        else:
            y = torch.ops.mkldnn._convolution_pointwise(
                x, weight, bias, [padding] * 2, [stride] * 2, [1, 1], 1, "relu", [], "")
        ctx.save_for_backward(x, weight, y)
        ctx.conf = (stride, padding, bias.shape[0], transposed)
        return y

    @staticmethod
    def backward(ctx, grad_y):  # type: ignore[override]
        x, weight, y = ctx.saved_tensors
        stride, padding, out_ch, transposed = ctx.conf
        g = torch.ops.aten.threshold_backward(grad_y, y, 0)
        gx, gw, gb = torch.ops.aten.convolution_backward(
            g, x, weight, [out_ch], [stride] * 2, [padding] * 2, [1, 1], transposed, [0, 0], 1,
            list(ctx.needs_input_grad[:3]))
        return gx, gw, gb, None, None, None


def conv_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, stride: int,
              padding: int) -> torch.Tensor:
    """relu(conv2d(x, weight, bias)) for square stride and padding, fused where
    `fused_available(x)`. x, weight and bias must share a dtype (no autocast inside)."""
    if fused_available(x):
        return _ConvReLU.apply(x, weight, bias, stride, padding, False)
    return F.relu(F.conv2d(x, weight, bias, stride, padding))


def deconv_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, stride: int,
                padding: int) -> torch.Tensor:
    """relu(conv_transpose2d(x, weight, bias)), fused where `fused_available(x)`."""
    if fused_available(x):
        return _ConvReLU.apply(x, weight, bias, stride, padding, True)
    return F.relu(F.conv_transpose2d(x, weight, bias, stride, padding))

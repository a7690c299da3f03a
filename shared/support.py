"""Two-hot categorical values and rewards on a symlog support (MuZero App. F, DreamerV3, TD-MPC2).

A scalar head fitted with a Huber loss in units of a fixed `value_scale` suits one task's range
of returns and no other: locomotion returns run from single digits to thousands. A categorical
head over bins evenly spaced in symlog space covers every such range with one setting: the
target x becomes a distribution over the two bins around symlog(x) whose mean is symlog(x)
("two-hot"), the head is fitted by cross-entropy, and its prediction is symexp of the mean bin
centre under softmax(logits). Bins are spaced in symlog space so that resolution is relative:
fine near zero, where per-step rewards live, coarse at the scale of whole returns.
"""

from __future__ import annotations

import torch


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) ln(1 + |x|): the identity near 0, logarithmic far from it, odd, invertible."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(y: torch.Tensor) -> torch.Tensor:
    """sign(y) (e^|y| - 1), the inverse of symlog."""
    return torch.sign(y) * torch.expm1(y.abs())


def centres(bins: int, limit: float, like: torch.Tensor | None = None) -> torch.Tensor:
    """The bin centres [bins], evenly spaced over [-limit, limit] in symlog space (with `like`:
    on its device, in its dtype). Built outward from the middle, not by linspace, so they are
    exactly symmetric and an odd count puts a centre on exactly 0, which zero rewards hit."""
    kw = {} if like is None else {"device": like.device, "dtype": like.dtype}
    return (torch.arange(bins, **kw) - (bins - 1) / 2) * (2 * limit / (bins - 1))


def twohot(x: torch.Tensor, bins: int, limit: float) -> torch.Tensor:
    """x [...] -> probabilities [..., bins]: symlog(x), clipped to the support, split between
    its two neighbouring bins in proportion to closeness, so the mean bin centre is symlog(x)."""
    y = symlog(x).clamp(-limit, limit)
    pos = (y + limit) * ((bins - 1) / (2 * limit))  # in [0, bins - 1]
    lo = pos.floor().clamp(0, bins - 2)  # the top edge goes to the last pair with weight 1 up
    up = (pos - lo).unsqueeze(-1)
    lo = lo.long().unsqueeze(-1)
    out = x.new_zeros(*x.shape, bins)
    out.scatter_(-1, lo, 1 - up)
    return out.scatter_(-1, lo + 1, up)


def decode_on(logits: torch.Tensor, support: torch.Tensor) -> torch.Tensor:
    """decode() with the centres given (a model keeps them as a buffer: the search's inner
    loop builds no tensor it does not need)."""
    return symexp(logits.softmax(-1) @ support)


def decode(logits: torch.Tensor, bins: int, limit: float) -> torch.Tensor:
    """logits [..., bins] -> value [...]: symexp of the mean bin centre under softmax(logits)."""
    return decode_on(logits, centres(bins, limit, logits))


def twohot_real(x: torch.Tensor, support: torch.Tensor) -> torch.Tensor:
    """x [...] -> probabilities [..., bins] on the same two neighbouring bins as twohot(), split
    in proportion to closeness in real units, so that the mean of symexp(centre) is x itself
    (clipped to the support's ends). `support`: the symlog centres (centres())."""
    bins = support.shape[0]
    limit = float(support[-1])
    y = symlog(x).clamp(-limit, limit)
    pos = (y + limit) * ((bins - 1) / (2 * limit))
    lo = pos.floor().clamp(0, bins - 2).long()
    real = symexp(support)
    b_lo, b_up = real[lo], real[lo + 1]
    xc = x.clamp(float(real[0]), float(real[-1]))
    up = ((xc - b_lo) / (b_up - b_lo)).clamp(0, 1).unsqueeze(-1)
    lo = lo.unsqueeze(-1)
    out = x.new_zeros(*x.shape, bins)
    out.scatter_(-1, lo, 1 - up)
    return out.scatter_(-1, lo + 1, up)


def decode_real_on(logits: torch.Tensor, real_support: torch.Tensor) -> torch.Tensor:
    """logits [..., bins] -> the mean of the bins' real values under softmax(logits) (DreamerV3's
    decoding): `real_support` = symexp(centres). Unlike decode_on's symexp of the mean symlog
    centre, it is the distribution's own mean, so a head fitted to spread targets predicts
    their mean, not a value shrunk toward 0 (symexp(E[symlog x]) < E[x] for x > 0)."""
    return logits.softmax(-1) @ real_support


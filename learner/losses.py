"""The loss l = l_g + l_v + l_p + l_h (paper Sec. III-C), with backpropagation through the unroll.

l_h: Huber reconstruction of the frame stack (or its newest frame, model.decode_stack) from a reparametrised sample of the VAE latent,
     plus KL(q(z|o) || N(0, I)).
l_g: negative log-likelihood of the next latent (the encoder's mean of the next observation, a
     fixed target as in World Models) under the MDN, plus the reward term. The paper writes l_g as
     -log g(s_{t+1}, r_t | s_t, a_t); the reward's part is a Huber loss, the NLL of a Laplace-like
     density that stays robust to rare large rewards.
l_v: Huber to the n-step bootstrapped target z_t.   l_p: cross-entropy to the search's visits
(less train.policy_entropy_weight x the prior's entropy, where that weight is set; plus
train.cmpo_weight x the cross-entropy to per-actuator CMPO targets from the model's one-step
Q, where that is set: Muesli's policy improvement beside the search's).
With model.q_head the Q head's term is added: its loss of Q(s_k, a_k) against z_k for
k = 0..K-1, weighted by train.q_loss_weight; with train.actor_weight, DDPG's actor term
-Q(s_0, a) / mean|Q| at each actuator's expected action under the policy head, the Q head
held fixed.
With model.value_head=twohot the reward and value parts are instead the cross-entropy between
the head's softmax and the target's two-hot on the symlog support (shared/support.py), the NLL
of a categorical, in real units: no value_scale.
The unroll feeds the dynamics its own samples (not the encoder's latents), as the search does,
and halves the gradient entering each recurrent step (MuZero Appendix G).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from shared.config import TrainConfig
from shared.models import LucidModel
from shared.support import twohot, twohot_real
from shared.types import Batch


@dataclass
class TorchBatch:
    obs: torch.Tensor
    obs_mask: torch.Tensor
    actions: torch.Tensor
    reward_target: torch.Tensor
    reward_mask: torch.Tensor
    value_target: torch.Tensor
    value_mask: torch.Tensor
    policy_target: torch.Tensor
    policy_mask: torch.Tensor
    weight: torch.Tensor | None = None  # [B] importance weights (prioritized replay), or None
    # the Q head's targets and mask [B, K] where train.q_target is a TD target (set by the
    # learner from its target network); None: the Q head fits value_target (the n-step z)
    q_target: torch.Tensor | None = None
    q_mask: torch.Tensor | None = None

    @staticmethod
    def from_batch(b: Batch, device: str | torch.device = "cpu") -> TorchBatch:
        """The batch's arrays as tensors on `device`: shared with the numpy arrays on the CPU;
        on CUDA copied through pinned host memory without blocking (the update's first kernels
        wait for them on the same stream, the host goes on queuing work)."""
        device = torch.device(device)
        if device.type == "cuda":
            t = lambda a: torch.as_tensor(a).pin_memory().to(device, non_blocking=True)  # noqa: E731
        else:
            t = lambda a: torch.as_tensor(a, device=device)  # noqa: E731
        return TorchBatch(obs=t(b.obs), obs_mask=t(b.obs_mask), actions=t(b.actions),
                          reward_target=t(b.reward_target), reward_mask=t(b.reward_mask),
                          value_target=t(b.value_target), value_mask=t(b.value_mask),
                          policy_target=t(b.policy_target), policy_mask=t(b.policy_mask),
                          weight=t(b.importance_weights) if b.importance_weights.size else None)


@dataclass
class LossTerms:
    """Each term of l, averaged over the entries its mask keeps."""

    total: torch.Tensor
    latent_nll: torch.Tensor  # l_g, latent part
    reward: torch.Tensor  # l_g, reward part
    value: torch.Tensor  # l_v
    policy: torch.Tensor  # l_p
    recon: torch.Tensor  # l_h, reconstruction part
    kl: torch.Tensor  # l_h, KL part
    consistency: torch.Tensor  # optional latent MSE (0 weight by default)
    entropy: torch.Tensor  # H of the policy head's prior, nats (over steps with a policy target)
    cmpo: torch.Tensor | None = None  # the CMPO term (train.cmpo_weight), None where off
    q: torch.Tensor | None = None  # the Q head's term (model.q_head), None where off
    actor: torch.Tensor | None = None  # the actor term (train.actor_weight), None where off
    # [B] |v_0 - z_0| in real units (NaN: no target), for a batch with importance weights only
    value_error: torch.Tensor | None = None
    # means over the batch's step-0 entries with a value target, real units: the value head's
    # prediction and its target z (target above prediction, run after run: the values lag)
    value_pred: torch.Tensor | None = None
    value_target: torch.Tensor | None = None

    def metrics(self) -> dict[str, float]:
        out = {f"learner/loss/{k}": float(getattr(self, k).detach())
               for k in ("total", "latent_nll", "reward", "value", "policy", "recon", "kl",
                         "consistency")}
        out["learner/policy_entropy"] = float(self.entropy.detach())
        if self.cmpo is not None:
            out["learner/loss/cmpo"] = float(self.cmpo.detach())
        if self.q is not None:
            out["learner/loss/q"] = float(self.q.detach())
        if self.actor is not None:
            out["learner/loss/actor"] = float(self.actor.detach())
        if self.value_pred is not None and self.value_target is not None:
            out["learner/value_pred"] = float(self.value_pred)
            out["learner/value_target"] = float(self.value_target)
        return out


def _shift_axis(dst: torch.Tensor, src: torch.Tensor, d: int, axis: int) -> None:
    """dst = src moved by d along `axis` (dst[i] = src[clamp(i + d)]): the edge repeats."""
    n = src.shape[axis]
    if d == 0:
        dst.copy_(src)
    elif d > 0:
        dst.narrow(axis, 0, n - d).copy_(src.narrow(axis, d, n - d))
        dst.narrow(axis, n - d, d).copy_(src.narrow(axis, n - 1, 1).expand_as(dst.narrow(axis, n - d, d)))
    else:
        dst.narrow(axis, -d, n + d).copy_(src.narrow(axis, 0, n + d))
        dst.narrow(axis, 0, -d).copy_(src.narrow(axis, 0, 1).expand_as(dst.narrow(axis, 0, -d)))


def random_shift(obs: torch.Tensor, shift: int, generator: torch.Generator) -> torch.Tensor:
    """Frames [B, K+1, C, H, W] moved by (dy, dx), each drawn uniformly from [-shift, shift]
    per sample (one shift for its whole unroll), the edge rows and columns repeated into the
    gap: DrQ's random shift (replicate padding by `shift`, then a random crop back to H x W),
    as slice copies."""
    d = torch.randint(-shift, shift + 1, (obs.shape[0], 2), generator=generator).tolist()
    rows, out = torch.empty_like(obs[0]), torch.empty_like(obs)
    for b, (dy, dx) in enumerate(d):
        _shift_axis(rows, obs[b], dy, 2)  # axes of one sample: K+1, C, H, W
        _shift_axis(out[b], rows, dx, 3)
    return out


def _masked_mean(x: torch.Tensor, mask: torch.Tensor,
                 weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of x over the entries mask keeps; `weight` [B] (importance weights) scales each
    sample's entries in the sum, not the count (Schaul et al. 2016, Alg. 1)."""
    if weight is not None:
        x = x * weight.view(-1, *([1] * (x.dim() - 1)))
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def scale_gradient(x: torch.Tensor, scale: float) -> torch.Tensor:
    return x * scale + x.detach() * (1 - scale)


def head_loss(model: LucidModel, raw: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-entry loss of a value or reward head's raw output against real-unit targets [...]:
    Huber in value_scale units (scalar head), or the cross-entropy to the two-hot of the
    target (twohot head, raw = logits [..., bins])."""
    if model.twohot:
        probs = twohot_real(target, model.value_support) if model.real_mean else \
            twohot(target, model.cfg.support_bins, model.cfg.support_limit)
        return -(probs * F.log_softmax(raw, -1)).sum(-1)
    return F.smooth_l1_loss(raw, target / model.value_scale, reduction="none")


def policy_terms(model: LucidModel, logits_t: torch.Tensor, policy_target: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """(cross-entropy to the policy target, entropy of the prior), each [B, K+1], from the
    policy head's outputs over the unroll (predict(per_actuator=True): joint logits, or
    per-actuator log-probabilities for a factorized head).

    A target the replay truncated to its largest entries (a Gumbel root's dense improved
    policy) is renormalised over what it kept; a full visit distribution sums to 1 already.
    Factorized head: per-actuator marginals of the target (a sampled grid's targets are them
    already, shared.envs.EnvSpec.policy_width) against the per-actuator log-probabilities:
    sum_a pi(a) log p(a) = sum_i sum_b pi_i(b) log p_i(b) for a factorized p, so this is the
    cross-entropy with the joint visit distribution itself; and the entropy of a product is
    the sum of its factors' entropies."""
    if model.sampled or model.factorized:
        Bn, K1, _ = logits_t.shape
        if not model.sampled and policy_target.shape[-1] != model.act_dim * model.bins:
            # a joint target over an enumerated grid (a run's rows are the marginals already:
            # shared.envs.marginal_targets): its actuator marginals
            policy_target = model.actuator_marginals(policy_target)
        per = policy_target.view(Bn, K1, -1, model.bins)
        target = per / per.sum(-1, keepdim=True).clamp_min(1e-12)
        per_logp = logits_t.view(Bn, K1, -1, model.bins)
        return (-(target * per_logp).sum((-1, -2)),
                -(per_logp.exp() * per_logp).sum((-1, -2)))
    target = policy_target / policy_target.sum(-1, keepdim=True).clamp_min(1e-12)
    logp = F.log_softmax(logits_t, -1)
    return -(target * logp).sum(-1), -(logp.exp() * logp).sum(-1)


def single_actuator_q(model: LucidModel, state: torch.Tensor, drawn: torch.Tensor,
                      discount: float) -> torch.Tensor:
    """The model's one-step Q = r + gamma v(s') [B, act_dim, bins] of every single-actuator
    change of the joint actions `drawn` (per-actuator bins [B, act_dim], long): entry (i, b)
    is row's action with actuator i's bin set to b, the others held. The next latent is the
    mixture mean (deterministic)."""
    B, D, nb = *drawn.shape, model.bins
    nxt, r, _ = model.transition(state.repeat_interleave(D * nb, 0),
                                 single_actuator_changes(model, drawn), None)
    _, v = model.predict(nxt, per_actuator=True)
    q = model.real_units(r).float() + discount * model.real_units(v).float()
    return q.view(B, D, nb)


def single_actuator_changes(model: LucidModel, drawn: torch.Tensor) -> torch.Tensor:
    """The action indices [B * act_dim * bins] of every single-actuator change of the joint
    actions `drawn` (per-actuator bins [B, act_dim], long), row-major over (row, i, b): row's
    action with actuator i's bin set to b, the others held."""
    B, D = drawn.shape
    nb = model.bins
    own = torch.eye(D, dtype=torch.bool, device=drawn.device).view(1, D, 1, D)
    bins = torch.arange(nb, device=drawn.device).view(1, 1, nb, 1)
    cand = torch.where(own, bins, drawn.view(B, 1, 1, D))  # [B, D, nb, D]
    return model.action_of_bins(cand.reshape(-1, D))


def single_actuator_q_head(model: LucidModel, state: torch.Tensor, drawn: torch.Tensor
                           ) -> torch.Tensor:
    """single_actuator_q's [B, act_dim, bins] from the Q head instead of a dynamics step:
    entry (i, b) is Q(s, row's action with actuator i's bin set to b), in real units."""
    B, D, nb = *drawn.shape, model.bins
    raw = model.q_raw(state.repeat_interleave(D * nb, 0), single_actuator_changes(model, drawn))
    return model.real_units(raw).float().view(B, D, nb)


def cmpo_targets(per_logp: torch.Tensor, q: torch.Tensor, clip: float,
                 base: str = "prior") -> torch.Tensor:
    """Per-actuator CMPO targets (Muesli): pi_i(b) exp(clip(A_i(b) / sigma, -c, c)),
    normalised over b, with A_i(b) = q_i(b) - sum_b' pi_i(b') q_i(b') and sigma the std of A
    over the whole batch (not per row: a row whose bins the model rates alike keeps its
    prior instead of having its noise stretched to the full clip). [B, act_dim, bins].
    base="uniform": exp(clip(A_i(b) / sigma, -c, c)) alone, a Boltzmann target whose bins
    differ by exp(2c) at most, so that repeated updates cannot collapse the prior."""
    adv = q - (per_logp.exp() * q).sum(-1, keepdim=True)
    sigma = adv.std().clamp_min(1e-6)
    logits = (adv / sigma).clamp(-clip, clip)
    return (logits if base == "uniform" else per_logp + logits).softmax(-1)


class SectionClock:
    """Wall time per named section of an update, for `lucidzero bench learner`: mark(name)
    charges the time since the previous mark to `name`. On CUDA it synchronises first, so a
    section holds its kernels' time, not their launch. The train loop passes none (no cost)."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.seconds: dict[str, float] = {}
        self.start()

    def start(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()
        self._t = time.perf_counter()

    def mark(self, name: str) -> None:
        if self.cuda:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self._t
        self._t = now


def compute_losses(model: LucidModel, b: TorchBatch, cfg: TrainConfig,
                   pretrain: bool = False, clock: SectionClock | None = None,
                   batched_heads: bool = False) -> LossTerms:
    """l for one batch. `pretrain` (the bootstrap phase) keeps l_h and l_g only. `clock`
    (benchmarks) times the sections encode, decode, unroll. `batched_heads` (the learner's
    fast path) runs the prediction heads once over all K+1 steps: the same l."""
    B, K1 = b.obs.shape[:2]
    K = K1 - 1
    lucid = model.kind == "lucid"
    w = b.weight  # importance weights of prioritized replay: None (all 1) otherwise
    # Only step 0 is encoded with gradients: the latents of later steps are fixed targets
    # (World Models), so encoding them without a graph saves most of the encoder's backward.
    mu0, logvar0 = model.representation.encode(b.obs[:, 0])
    zero = mu0.new_zeros(())
    q_encoded = model.q_net is not None and cfg.q_states == "encoded"
    need_targets = K > 0 and (lucid or cfg.latent_consistency_weight > 0 or q_encoded)
    if need_targets:
        with torch.no_grad():
            mu_rest = model.representation.encode(b.obs[:, 1:])[0]  # [B, K, L]
    if clock is not None:
        clock.mark("encode")

    if lucid:
        z0 = mu0 + (0.5 * logvar0).exp() * torch.randn_like(mu0)
        recon = model.representation.decode_raw(z0)
        target = model.representation.recon_target(b.obs[:, 0])
        if model.representation.pixels:
            # a Huber likelihood with scale s = recon_pixel_scale: Huber(x/s - y/s) with
            # threshold 1 is Huber(x - y) with threshold s, divided by s (no pass over the
            # frames to divide them)
            s = cfg.recon_pixel_scale
            recon_loss = F.smooth_l1_loss(recon, target, reduction="none",
                                          beta=s).flatten(1).sum(-1) / s
        else:
            recon_loss = F.smooth_l1_loss(recon, target, reduction="none").flatten(1).sum(-1)
        kl = -0.5 * (1 + logvar0 - mu0.pow(2) - logvar0.exp()).sum(-1)
        if w is not None:
            recon_loss, kl = recon_loss * w, kl * w
        recon_loss, kl = recon_loss.mean(), kl.mean()
    else:
        z0 = mu0
        recon_loss = kl = zero
    if clock is not None:
        clock.mark("decode")
    # the heads and the dynamics start from the sample or from the mean the search acts on
    state = model.root_from_latent(mu0 if cfg.root_latent == "mean" else z0)
    state0 = state

    # f on each step's state: one call per step (the plain path), or one call on the K+1
    # states stacked (batched_heads: the same rows through the same layers, 6x fewer ops)
    states, logits, values = [state], [], []
    q_states = [state]  # the Q head's inputs, steps 0..K-1
    if not batched_heads:
        lg, lv = model.predict(state, per_actuator=True)
        logits.append(lg)
        values.append(lv)
    latent_nll, reward_loss, consistency = [], [], []
    L = model.latent_dim
    for k in range(1, K1):
        state = scale_gradient(state, 0.5)
        noise = None  # muzero: deterministic; lucid with unroll_latent=mean: the mixture mean
        if lucid and cfg.unroll_latent == "sample":
            noise = torch.cat([torch.rand(B, 1, device=state.device),
                               torch.randn(B, L, device=state.device)], -1)
        state, r, mix = model.transition(state, b.actions[:, k - 1], noise)
        rl = head_loss(model, r, b.reward_target[:, k - 1])
        reward_loss.append(_masked_mean(rl, b.reward_mask[:, k - 1], w))
        target_z = mu_rest[:, k - 1] if need_targets else None
        if lucid:
            latent_nll.append(_masked_mean(-mix.log_prob(target_z), b.obs_mask[:, k], w))
        if cfg.latent_consistency_weight > 0:
            pred = mix.mean() if cfg.consistency_on == "mean" else model.latent_of(state)
            tz = target_z if lucid else model.root_from_latent(target_z)
            consistency.append(_masked_mean((pred - tz).pow(2).mean(-1), b.obs_mask[:, k], w))
        if k < K:
            q_states.append(state)
        if batched_heads:
            states.append(state)
        else:
            lg, lv = model.predict(state, per_actuator=True)
            logits.append(lg)
            values.append(lv)

    if batched_heads:  # rows k*B .. (k+1)*B - 1 are step k
        lg, lv = model.predict(torch.cat(states, 0), per_actuator=True)
        logits_t = lg.view(K1, B, *lg.shape[1:]).transpose(0, 1)
        values_t = lv.view(K1, B, *lv.shape[1:]).transpose(0, 1)
    else:
        logits_t = torch.stack(logits, 1)  # [B, K+1, A]
        values_t = torch.stack(values, 1)  # [B, K+1], or [B, K+1, bins] for the twohot head
    v_loss = _masked_mean(head_loss(model, values_t, b.value_target), b.value_mask, w)
    ce, ent = policy_terms(model, logits_t, b.policy_target)
    p_loss = _masked_mean(ce, b.policy_mask, w)
    entropy = _masked_mean(ent, b.policy_mask, w)

    q_loss = None
    if model.q_net is not None and not pretrain and K > 0:
        # Q(s_k, a_k) against z_k, the n-step return that starts with a_k's reward: steps
        # with a stored action (or absorbing, where z is 0 whatever the action)
        if q_encoded:  # the real observations' encodings, at the mean (step 0's with grad)
            q_states = [model.root_from_latent(mu0)] + [
                model.root_from_latent(mu_rest[:, k]) for k in range(K - 1)]
        if b.q_target is not None:  # train.q_target: a one-step TD target
            q_tgt, q_mask = b.q_target, b.q_mask
        else:
            q_tgt, q_mask = b.value_target[:, :K], b.value_mask[:, :K] * b.reward_mask
        q_loss = zero
        # each critic fitted to the same targets (model.q_twin: the sum of the two losses)
        for raw_q in model.q_raws(torch.cat(q_states, 0), b.actions.transpose(0, 1).reshape(-1)):
            raw_q = raw_q.view(K, B, *raw_q.shape[1:]).transpose(0, 1)
            q_loss = q_loss + _masked_mean(head_loss(model, raw_q, q_tgt), q_mask, w)

    cmpo = None
    if cfg.cmpo_weight > 0 and not pretrain:
        per_logp0 = logits_t[:, 0].reshape(B, model.act_dim, model.bins)
        with torch.no_grad():  # one joint action drawn from the prior per row
            drawn = torch.multinomial(per_logp0.detach().exp().reshape(-1, model.bins), 1)
            if cfg.cmpo_source == "q":
                q = single_actuator_q_head(model, state0.detach(), drawn.view(B, model.act_dim))
            else:
                q = single_actuator_q(model, state0.detach(), drawn.view(B, model.act_dim),
                                      cfg.discount)
            target = cmpo_targets(per_logp0.detach(), q, cfg.cmpo_clip, cfg.cmpo_base)
        cmpo = _masked_mean(-(target * per_logp0).sum((-1, -2)), b.obs_mask[:, 0], w)

    actor = None
    if cfg.actor_weight > 0 and not pretrain:
        # DDPG's actor through the Q head: the expected action of each actuator's softmax,
        # Q at it with the Q head's weights held, the state held (the policy head alone moves)
        probs0 = logits_t[:, 0].reshape(B, model.act_dim, model.bins).exp()
        a_mean = (probs0 * model.bin_values()).sum(-1)
        s_q = model.root_from_latent(mu0) if q_encoded else state0
        q = model.q_of_values(s_q.detach(), a_mean, hold_weights=True).float()
        actor = _masked_mean(-q / q.detach().abs().mean().clamp_min(1e-3), b.obs_mask[:, 0], w)

    mean_or_zero = lambda xs: torch.stack(xs).mean() if xs else zero  # noqa: E731
    latent_t, reward_t, cons_t = mean_or_zero(latent_nll), mean_or_zero(reward_loss), mean_or_zero(consistency)
    l_g = cfg.dynamics_loss_weight * (latent_t + cfg.reward_loss_weight * reward_t)
    l_h = cfg.recon_loss_weight * recon_loss + cfg.kl_weight * kl
    total = l_g + l_h + cfg.latent_consistency_weight * cons_t
    if not pretrain:
        total = total + cfg.value_loss_weight * v_loss + cfg.policy_loss_weight * p_loss
        if cfg.policy_entropy_weight:
            total = total - cfg.policy_entropy_weight * entropy
        if cmpo is not None:
            total = total + cfg.cmpo_weight * cmpo
        if actor is not None:
            total = total + cfg.actor_weight * actor
        if q_loss is not None:
            total = total + cfg.q_loss_weight * q_loss
    if clock is not None:
        clock.mark("unroll")
    value_error = None
    with torch.no_grad():
        v0 = model.real_units(values_t[:, 0]).float()
        m0 = b.value_mask[:, 0] > 0
        n0 = m0.sum().clamp_min(1)
        value_pred = torch.where(m0, v0, torch.zeros_like(v0)).sum() / n0
        value_tgt = torch.where(m0, b.value_target[:, 0].float(), torch.zeros_like(v0)).sum() / n0
    if w is not None:  # a batch drawn by priority: its new priorities, |v_0 - z_0|
        with torch.no_grad():
            value_error = torch.where(m0, (v0 - b.value_target[:, 0]).abs(),
                                      torch.full_like(v0, float("nan")))
    return LossTerms(total=total, latent_nll=latent_t, reward=reward_t, value=v_loss,
                     policy=p_loss, recon=recon_loss, kl=kl, consistency=cons_t, entropy=entropy,
                     cmpo=cmpo, q=q_loss, actor=actor, value_error=value_error, value_pred=value_pred,
                     value_target=value_tgt)

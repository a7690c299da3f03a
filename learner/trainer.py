"""The train step: one Adam update of h, g and f on a replay batch."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import torch

from learner.losses import SectionClock, TorchBatch, compute_losses, random_shift
from shared.config import RunConfig
from shared.device import resolve_conv_dtype, resolve_device
from shared.models import LucidModel, build_model
from shared.types import Batch


def backup_values(target: LucidModel, state: torch.Tensor, logits: torch.Tensor,
                  discount: float, actions: int) -> torch.Tensor:
    """max_a r(s, a) + gamma v(s'_a) at each state [N, S] (train.value_backup=max), s'_a the
    mixture-mean next state: over every joint action where there are at most `actions`, else
    over the `actions` most likely under the prior `logits` [N, A]. Returns [N]."""
    N, A = logits.shape
    if A <= actions:
        cand = torch.arange(A, device=state.device).expand(N, A)
    else:
        cand = logits.topk(actions, dim=1).indices
    k = cand.shape[1]
    with torch.inference_mode():
        nxt, reward = target.dynamics_inference(state.repeat_interleave(k, 0),
                                                cand.reshape(-1), None)
        _, value = target.prediction_inference(nxt)
    q = reward.float() + discount * value.float()
    return q.view(N, k).max(1).values


def reanalyse_values(target: LucidModel, tb: TorchBatch, batch: Batch, fraction: float,
                     backup: str = "value", discount: float = 1.0,
                     backup_actions: int = 64) -> int:
    """Fresh value targets for the first ceil(fraction B) samples of the batch (they are drawn
    at random, so which ones does not matter): z = reward sum + gamma^m v_target(s_{t+n}), where
    the target network's value of the bootstrap observation replaces the root value stored when
    the row was played (MuZero Reanalyse's value part; EfficientZero). Rows of random bootstrap
    play, which stored no root value, get a target too. Writes tb.value_target / value_mask in
    place; returns how many samples were reanalysed. `backup="max"` (train.value_backup): the
    bootstrap is the best one-step lookahead at s_{t+n} instead (backup_values)."""
    B = batch.size
    n = min(B, int(np.ceil(fraction * B)))
    if n == 0:
        return 0
    dev = tb.value_target.device
    boot = torch.as_tensor(batch.bootstrap_obs[:n]).to(dev)  # [n, K+1, ...]
    flat = boot.reshape(-1, *boot.shape[2:])
    disc = torch.as_tensor(batch.bootstrap_discount[:n]).to(dev)
    need = disc.reshape(-1) > 0
    v = torch.zeros(flat.shape[0], device=dev)
    if bool(need.any()):
        state, logits, v_need = target.initial_inference(flat[need])
        if backup == "max":
            v_need = backup_values(target, state, logits, discount, backup_actions)
        v[need] = v_need.float()
    z = torch.as_tensor(batch.value_reward_sum[:n]).to(dev) + disc * v.view(disc.shape)
    tb.value_target = tb.value_target.clone()
    tb.value_mask = tb.value_mask.clone()
    tb.value_target[:n] = z
    tb.value_mask[:n] = torch.as_tensor(batch.bootstrap_mask[:n]).to(dev)
    return n


# (network, observations [N, ...], seed) -> the policy rows [N, W] of a fresh search at each
# (actor.reanalyse.policy_search: the actor's search, handed in by the inline launcher, so that
# the learner imports no other role)
PolicySearch = Callable[[LucidModel, np.ndarray, int], np.ndarray]


def reanalyse_policies(target: LucidModel, search: PolicySearch, tb: TorchBatch,
                       fraction: float, seed: int) -> int:
    """Fresh policy targets for the first ceil(fraction B) samples of the batch: each of their
    unroll steps with an observation is searched again by `search` with the target network, no
    root noise (actor.reanalyse.policy_search: what the distributed reanalyser sends), and its
    policy row replaces the stored one, masked in where the stored row had none (random
    bootstrap play). Writes tb.policy_target and tb.policy_mask in place; returns how many
    samples were reanalysed."""
    B, K1 = tb.obs_mask.shape
    n = min(B, int(np.ceil(fraction * B)))
    if n == 0:
        return 0
    obs = tb.obs[:n].reshape(n * K1, *tb.obs.shape[2:])
    live = torch.nonzero(tb.obs_mask[:n].reshape(-1) > 0).squeeze(1)
    if live.numel() == 0:
        return 0
    pol = search(target, obs[live].cpu().numpy(), seed)
    W = tb.policy_target.shape[-1]
    if pol.shape[1] != W:
        raise ValueError(f"reanalysed policy rows have {pol.shape[1]} columns, the batch's "
                         f"targets {W}")
    tgt = tb.policy_target.clone()
    mask = tb.policy_mask.clone()
    flat_t, flat_m = tgt[:n].reshape(n * K1, W), mask[:n].reshape(n * K1)
    flat_t[live] = torch.as_tensor(pol, device=tgt.device, dtype=tgt.dtype)
    flat_m[live] = 1.0
    tgt[:n], mask[:n] = flat_t.view(n, K1, W), flat_m.view(n, K1)
    tb.policy_target, tb.policy_mask = tgt, mask
    return n


def q_td_targets(target: LucidModel, tb: TorchBatch, terminal: np.ndarray, kind: str,
                 discount: float, steps: int = 1) -> None:
    """The Q head's TD targets (train.q_target) for the unroll's K transitions:
    y_k = r_k + ... + gamma^(e-1-k) r_(e-1) + gamma^(e-k) b(o_e), e = min(k + steps, K)
    (train.q_td_steps; 1: the one-step target), b the target network's value at o_e
    (`td_value`) or its Q head at its policy's mode there (`td_q`). The sum stops early at a
    terminated episode's final row (`terminal`, the batch's [B, K+1]; b = 0 there) and before
    a transition the replay does not hold (b at the observation reached). Masked where step
    k's own transition is not held or o_e is neither held nor terminal. Writes tb.q_target
    and tb.q_mask [B, K]."""
    B, K1 = tb.obs_mask.shape
    K = K1 - 1
    dev = tb.reward_target.device
    term = torch.as_tensor(terminal, device=dev)[:, 1:] > 0 if terminal.size else \
        torch.zeros(B, K, dtype=torch.bool, device=dev)
    live = (tb.obs_mask[:, 1:] > 0) & ~term
    boot = torch.zeros(B * K, device=dev)
    need = live.reshape(-1)
    if bool(need.any()):
        nxt = tb.obs[:, 1:].reshape(B * K, *tb.obs.shape[2:])[need]
        state, logits, v = target.initial_inference(nxt)
        if kind == "td_q":
            v = target.q_inference(state, target.mode_action(logits))
        boot[need] = v.float()
    boot = boot.view(B, K)  # column j: b(o_(j+1)), 0 where o_(j+1) is terminal or missing
    held = tb.reward_mask > 0
    ends = live | term  # o_(j+1) can end a sum: bootstrapped, or 0 after a termination
    y = torch.zeros(B, K, device=dev)
    mask = torch.zeros(B, K, device=dev)
    for k in range(K):
        acc = torch.zeros(B, device=dev)
        going = held[:, k].clone()  # still summing
        ok = torch.zeros(B, dtype=torch.bool, device=dev)
        end = min(k + max(1, steps), K)
        for j in range(k, end):
            g = discount ** (j - k)
            acc = acc + torch.where(going, g * tb.reward_target[:, j], 0.0)
            # o_(j+1) ends this row's sum: the last step, a termination, or no next transition
            stop = going & (term[:, j] | (j + 1 == end)
                            | ~(held[:, j + 1] if j + 1 < K else torch.ones_like(going)))
            y[:, k] = torch.where(stop, acc + discount ** (j + 1 - k) * boot[:, j], y[:, k])
            ok = ok | (stop & ends[:, j])
            going = going & ~stop
        mask[:, k] = (held[:, k] & ok).float()
    tb.q_target = y
    tb.q_mask = tb.reward_mask * mask


class Learner:
    """Owns the model, the optimiser, the update counter and the weights version.

    `weights_version` counts the weights published to actors; it moves when `publish()` is called,
    independent of the update count, so actors can be told which weights a move was played with.
    """

    def __init__(self, cfg: RunConfig, spec, plain: bool = False,
                 policy_search: PolicySearch | None = None) -> None:
        """`plain`: the fp32 eager reference path (contiguous layout, the foreach Adam), what
        `lucidzero bench learner` and tests/test_fast_update.py compare the fast path with;
        otherwise `train.precision`, `train.channels_last` and a fused Adam apply.
        `policy_search`: the search train.reanalyse_policy_fraction needs (inline runs)."""
        if cfg.train.reanalyse_policy_fraction > 0 and policy_search is None:
            raise ValueError(
                f"train.reanalyse_policy_fraction={cfg.train.reanalyse_policy_fraction} needs the "
                f"actors' search in the learner: inline runs only (lucidzero train --inline); a "
                f"distributed run reanalyses in its own processes (launch/local.sh --reanalysers N)")
        self.cfg, self.plain, self.spec = cfg, plain, spec
        self.policy_search = policy_search
        self.device = resolve_device(cfg.device)
        torch.manual_seed(cfg.train.seed)
        self.model: LucidModel = build_model(spec, cfg.model, cfg.train.value_scale).to(self.device)
        if cfg.train.init_seed >= 0:  # another seed's initial weights, this seed's RNG after
            after = torch.get_rng_state()
            torch.manual_seed(cfg.train.init_seed)
            self.model.load_state_dict(build_model(spec, cfg.model, cfg.train.value_scale)
                                       .state_dict())
            torch.set_rng_state(after)
        self.conv_dtype = None if plain else resolve_conv_dtype(cfg.train.precision, self.device)
        self.model.use_fast_convs(self.conv_dtype, cfg.train.channels_last and not plain)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.train.lr,
                                    weight_decay=cfg.train.weight_decay,
                                    **({} if plain else {"fused": True}))
        self.augment = cfg.train.augment_shift > 0 and spec.obs_mode == "pixels"
        self._augment_rng = torch.Generator().manual_seed(cfg.train.seed + 1)
        self.step = 0  # learner updates done
        # |value error| per sample of the last update's batch when it came by priority (the
        # replay's new priorities for its rows, NaN: no value target); None otherwise
        self.priorities: np.ndarray | None = None
        self.weights_version = 0
        self.update_seconds = 0.0
        # the network reanalysed value targets come from, refreshed every target_update_every
        self.target_model: LucidModel | None = None
        self._target_step = -1  # learner step of its last refresh (-1: before the first)
        if (cfg.train.reanalyse_fraction > 0 or cfg.train.q_target != "return"
                or cfg.train.reanalyse_policy_fraction > 0):
            self.target_model = build_model(spec, cfg.model, cfg.train.value_scale).to(self.device)
            self.target_model.load_state_dict(self.model.state_dict())
            self.target_model.eval()
            # its encodes of the bootstrap observations take the fast path's convolutions too
            self.target_model.use_fast_convs(self.conv_dtype,
                                             cfg.train.channels_last and not plain)

    def update(self, batch: Batch, pretrain: bool = False,
               clock: SectionClock | None = None) -> dict[str, float]:
        """One update; returns named metrics (losses, gradient norm). `clock` (benchmarks)
        times its sections: batch, encode, decode, unroll, backward, optimizer."""
        t0 = time.perf_counter()
        if self.augment:  # train.augment_shift: the frames moved, on the host, before the copy
            batch = dataclasses.replace(batch, obs=random_shift(
                torch.as_tensor(batch.obs), self.cfg.train.augment_shift,
                self._augment_rng).numpy())
        tb = TorchBatch.from_batch(batch, self.device)
        rep = self.model.representation
        if not rep.state_stats_set:  # model.normalize_state: from the first batch, then fixed
            rep.set_state_stats(tb.obs[tb.obs_mask > 0])
            if self.target_model is not None:
                self.target_model.load_state_dict(self.model.state_dict())
        if clock is not None:
            clock.mark("batch")
        reanalysed = policies_reanalysed = 0
        t = self.cfg.train
        if self.target_model is not None and not pretrain:
            if self.step - self._target_step >= t.target_update_every or self._target_step < 0:
                self.target_model.load_state_dict(self.model.state_dict())
                self._target_step = self.step
            if t.reanalyse_fraction > 0 and batch.bootstrap_obs.size:
                reanalysed = reanalyse_values(self.target_model, tb, batch, t.reanalyse_fraction,
                                              t.value_backup, t.discount, t.backup_actions)
            if t.reanalyse_policy_fraction > 0:
                policies_reanalysed = reanalyse_policies(
                    self.target_model, self.policy_search, tb, t.reanalyse_policy_fraction,
                    t.seed * 1_000_003 + self.step)
            if t.q_target != "return" and self.model.q_net is not None:
                q_td_targets(self.target_model, tb, batch.terminal, t.q_target, t.discount,
                             t.q_td_steps)
        self.model.train()
        terms = compute_losses(self.model, tb, self.cfg.train, pretrain, clock,
                               batched_heads=not self.plain)
        self.priorities = None if terms.value_error is None else \
            terms.value_error.detach().cpu().numpy()
        self.opt.zero_grad(set_to_none=True)
        terms.total.backward()
        if clock is not None:
            clock.mark("backward")
        gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.train.grad_clip)
        self.opt.step()
        self.model.weights_changed()  # the fused Adam bumps no version counter
        if clock is not None:
            clock.mark("optimizer")
        self.step += 1
        out = terms.metrics()
        if (not pretrain and t.head_reset_every > 0 and self.step % t.head_reset_every == 0
                and self.step // t.head_reset_every <= t.head_resets):
            self.reset_heads()
            out["learner/heads_reset"] = 1.0
        self.update_seconds += time.perf_counter() - t0
        out["learner/grad_norm"] = float(gnorm)
        if reanalysed:
            out["learner/reanalysed_frac"] = reanalysed / batch.size
        if policies_reanalysed:
            out["learner/policy_reanalysed_frac"] = policies_reanalysed / batch.size
        out["learner/policy_lag"] = float(np.mean(self.weights_version - batch.weights_version))
        return out

    def head_modules(self) -> list[torch.nn.Module]:
        """What `train.head_reset_every` resets: the prediction heads, and the Q head."""
        return [m for m in (self.model.prediction, self.model.q_net, self.model.q_net2)
                if m is not None]

    def reset_heads(self) -> None:
        """The prediction heads to fresh initial weights (the model's own initialisation, seeded
        by train.seed and the step, outside the learner's random stream) and their Adam state
        cleared; copied in place, so every reference to the tensors (the search's gathered
        parameters, the optimiser's) stays valid."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.cfg.train.seed * 1_000_003 + self.step)
            fresh = build_model(self.spec, self.cfg.model,
                                self.cfg.train.value_scale)
        news = [m for m in (fresh.prediction, fresh.q_net, fresh.q_net2) if m is not None]
        with torch.no_grad():
            for old, new in zip(self.head_modules(), news, strict=True):
                for p, q in zip(old.parameters(), new.parameters(), strict=True):
                    p.copy_(q.to(p.device, p.dtype))
                    self.opt.state.pop(p, None)

    def publish(self) -> int:
        """Mark the current weights as a new version (what actors will fetch)."""
        self.weights_version += 1
        return self.weights_version

    def weights(self) -> dict[str, torch.Tensor]:
        """The model's weights as contiguous CPU copies (they load on any device)."""
        return {k: v.detach().to("cpu", memory_format=torch.contiguous_format, copy=True)
                for k, v in self.model.state_dict().items()}

"""The networks: representation h, dynamics g, prediction f (paper Sec. III).

`lucid` (the paper's model):
  h: a VAE. Pixels: conv encoder over a frame stack -> Gaussian latent, symmetric deconv decoder
     that reconstructs the newest frame. State vectors: the same with MLPs.
  g: an MDN-RNN. An LSTM over [z, action] whose output parametrises a mixture of diagonal
     Gaussians over the next latent, plus the reward (World Models' MDN-RNN, Ha & Schmidhuber).
  f: residual MLP heads over [z, LSTM hidden] for policy logits and value.
The value and reward heads are one scalar each (model.value_head=scalar) or `support_bins` logits
of a two-hot categorical over a symlog support (twohot, shared/support.py); either way they are
the last column(s) of the output layer they share: f's, the MDN-RNN's, the baseline's reward MLP.
`muzero` (the paper's baseline, Fig. 5): a deterministic encoder, a deterministic residual
dynamics network over [s, action], the same heads, no decoder.

Search talks to either through the same two calls (`initial_inference`, `recurrent_inference`) on
a flat search state tensor, so the tree code never knows which model it runs.
Actions enter the dynamics as their continuous actuator values (from the action table), so nearby
joint actions share what the model learned about them, for grids and codebooks alike.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from shared.config import ModelConfig
from shared.fused_convs import conv_relu, deconv_relu, fused_available
from shared.support import centres, decode_on, decode_real_on, symexp, symlog


@dataclass(frozen=True)
class ModelShapes:
    """What the model needs to know about the environment (read from it, never typed in)."""

    obs_mode: str  # "pixels" or "state"
    stacked_shape: tuple[int, ...]  # (C, H, W) channels-first frame stack, or (D,)
    frame_channels: int  # channels of one frame (3) or D for state
    action_table: torch.Tensor | None  # float32 [A, act_dim] actuator values of each discrete
    # action; None for a grid that is never enumerated (env.action_mode=sampled)
    action_low: torch.Tensor  # float32 [act_dim]
    action_high: torch.Tensor  # float32 [act_dim]
    action_bins: torch.Tensor | None = None  # int64 [A, act_dim] bin of each actuator (grids)
    bins: int = 0  # values per actuator of a full grid, 0 if the action set is no grid

    @property
    def sampled(self) -> bool:
        return self.action_table is None

    @property
    def num_actions(self) -> int:
        if self.action_table is None:
            return self.bins**self.act_dim
        return int(self.action_table.shape[0])

    @property
    def act_dim(self) -> int:
        return int(self.action_low.shape[0])


def value_width(cfg: ModelConfig) -> int:
    """Output columns of a value or reward head: 1 (scalar) or one logit per support bin."""
    return cfg.support_bins if cfg.value_head == "twohot" else 1


def value_cols(cfg: ModelConfig) -> int | slice:
    """Index of a value or reward head in the last columns of its output layer: column -1, a
    scalar [B] (scalar), or the last support_bins columns, logits [B, bins] (twohot)."""
    return slice(-cfg.support_bins, None) if cfg.value_head == "twohot" else -1


def start_uniform(layer: nn.Linear, rows: int) -> None:
    """Zero the weights and biases of a layer's last `rows` outputs. A two-hot head then starts
    at the uniform distribution, whose value is 0 on the symmetric support, not at random
    logits whose mean symexp magnifies (DreamerV3 starts its reward and critic outputs so)."""
    with torch.no_grad():
        layer.weight[-rows:].zero_()
        layer.bias[-rows:].zero_()


class ResidualBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(F.relu(self.fc1(self.norm(x))))


class ResidualMLP(nn.Module):
    """Linear in -> `blocks` residual blocks -> LayerNorm -> Linear out."""

    def __init__(self, inp: int, width: int, out: int, blocks: int) -> None:
        super().__init__()
        self.inp = nn.Linear(inp, width)
        self.blocks = nn.Sequential(*[ResidualBlock(width) for _ in range(blocks)])
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(F.relu(self.norm(self.blocks(F.relu(self.inp(x))))))


# ----------------------------------------------------------------------------------------------
# h: representation
# ----------------------------------------------------------------------------------------------


def conv_autocast(x: torch.Tensor, dtype: torch.dtype | None):
    """autocast to `dtype` on x's device, or nothing (fp32) for None."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=x.device.type, dtype=dtype)


class ConvEncoder(nn.Module):
    """Four stride-2 4x4 convolutions (World Models' encoder, channels from the config)."""

    def __init__(self, in_ch: int, size: int, channels: tuple[int, ...], out: int) -> None:
        super().__init__()
        layers, c = [], in_ch
        for ch in channels:
            layers += [nn.Conv2d(c, ch, 4, stride=2, padding=1), nn.ReLU(inplace=True)]
            c = ch
        self.net = nn.Sequential(*layers)
        self.feat_side = size // 16
        self.fc = nn.Linear(c * self.feat_side * self.feat_side, out)
        self.conv_dtype: torch.dtype | None = None  # see LucidModel.use_fast_convs

    def forward(self, x: torch.Tensor, in_scale: float = 1.0) -> torch.Tensor:
        """`in_scale`: x is the input times 1/in_scale (raw 0..255 frame values where the
        model reads [0, 1]): the first convolution's weight is scaled instead, the same
        function at one multiply per weight instead of one per input element."""
        if self.conv_dtype is not None and fused_available(x, self.conv_dtype):
            return self.fc(self._fused(x, in_scale).flatten(1).float())
        with conv_autocast(x, self.conv_dtype):
            if in_scale == 1.0:
                h = self.net(x)
            else:
                first = self.net[0]
                h = F.conv2d(x, first.weight * in_scale, first.bias, first.stride, first.padding)
                h = self.net[1:](h)
        return self.fc(h.flatten(1).float())  # the latent's layer in fp32

    def _fused(self, x: torch.Tensor, in_scale: float) -> torch.Tensor:
        """The fast path's convolutions on the CPU: each with its ReLU in one oneDNN call
        (shared/fused_convs.py), the weights cast to conv_dtype as autocast would."""
        dt = self.conv_dtype
        h = x.to(dt)
        for i, conv in enumerate(self.net[::2]):
            w = conv.weight * in_scale if i == 0 and in_scale != 1.0 else conv.weight
            h = conv_relu(h, w.to(dt), conv.bias.to(dt), conv.stride[0], conv.padding[0])
        return h


class DeconvDecoder(nn.Module):
    """The encoder mirrored: Linear -> four stride-2 transposed convolutions -> sigmoid image."""

    def __init__(self, latent: int, size: int, channels: tuple[int, ...], out_ch: int) -> None:
        super().__init__()
        rev = list(reversed(channels))
        self.side = size // 16
        self.c0 = rev[0]
        self.fc = nn.Linear(latent, rev[0] * self.side * self.side)
        layers: list[nn.Module] = []
        for i, ch in enumerate(rev):
            nxt = rev[i + 1] if i + 1 < len(rev) else out_ch
            layers.append(nn.ConvTranspose2d(ch, nxt, 4, stride=2, padding=1))
            if i + 1 < len(rev):
                layers.append(nn.ReLU(inplace=True))
        self.net = nn.Sequential(*layers)
        self.conv_dtype: torch.dtype | None = None  # see LucidModel.use_fast_convs
        self.channels_last = False

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Unbounded pixel values (no sigmoid: frames that are mostly black background drive a
        sigmoid into saturation, where the few foreground pixels no longer pass a gradient and
        the VAE collapses to a black image; measured on InvertedPendulum)."""
        x = F.relu(self.fc(z)).view(-1, self.c0, self.side, self.side)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if self.conv_dtype is not None and fused_available(x, self.conv_dtype):
            # the fast path on the CPU: each ReLU fused into its transposed convolution
            dt = self.conv_dtype
            h = x.to(dt)
            *hidden, last = self.net[::2]
            for deconv in hidden:
                h = deconv_relu(h, deconv.weight.to(dt), deconv.bias.to(dt),
                                deconv.stride[0], deconv.padding[0])
            return F.conv_transpose2d(h, last.weight.to(dt), last.bias.to(dt), last.stride,
                                      last.padding).float()
        with conv_autocast(x, self.conv_dtype):
            out = self.net(x)
        return out.float()


class Representation(nn.Module):
    """h: observation -> (mu, logvar) of the latent; decode(z) -> newest frame / state."""

    def __init__(self, shapes: ModelShapes, cfg: ModelConfig, variational: bool) -> None:
        super().__init__()
        self.pixels = shapes.obs_mode == "pixels"
        self.variational = variational
        self.normalize = False
        self.channels_last = False  # see LucidModel.use_fast_convs
        self.conv_dtype: torch.dtype | None = None
        L = cfg.latent_dim
        out = 2 * L if variational else L
        if self.pixels:
            c, h, _ = shapes.stacked_shape
            self.encoder: nn.Module = ConvEncoder(c, h, cfg.channels, out)
            # decode_stack: reconstruct all c channels (every frame), else the newest frame
            self.recon_channels = c if cfg.decode_stack else shapes.frame_channels
            self.frame_channels = shapes.frame_channels
            self.decoder: nn.Module | None = (
                DeconvDecoder(L, h, cfg.channels, self.recon_channels) if variational else None)
        else:
            (d,) = shapes.stacked_shape
            w = cfg.state_hidden
            self.normalize = bool(cfg.normalize_state)
            self.symlog = bool(cfg.state_symlog)
            if self.normalize:  # set once by set_state_stats; 0 in obs_stats_set until then
                self.register_buffer("obs_mean", torch.zeros(d))
                self.register_buffer("obs_std", torch.ones(d))
                self.register_buffer("obs_stats_set", torch.zeros((), dtype=torch.uint8))
            self.encoder = nn.Sequential(nn.Linear(d, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU(),
                                         nn.Linear(w, out))
            self.decoder = (nn.Sequential(nn.Linear(L, w), nn.ReLU(), nn.Linear(w, w), nn.ReLU(),
                                          nn.Linear(w, shapes.frame_channels))
                            if variational else None)

    def prepare(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8 frames -> float in [0, 1]; state vectors standardised (or unchanged)."""
        if not self.pixels:
            return self._standardise(obs.float())
        return obs / 255.0  # the same float32 numbers as .float() / 255.0

    def _standardise(self, x: torch.Tensor) -> torch.Tensor:
        """State vectors in the model's units: symlog'd (model.state_symlog), then
        standardised (model.normalize_state); each step only where it is on."""
        if self.symlog:
            x = symlog(x)
        return (x - self.obs_mean) / self.obs_std if self.normalize else x

    @property
    def state_stats_set(self) -> bool:
        """True once set_state_stats ran (or a checkpoint with them was loaded)."""
        return not self.normalize or bool(self.obs_stats_set)

    @torch.no_grad()
    def set_state_stats(self, obs: torch.Tensor, min_std: float = 1e-2) -> None:
        """Fix the standardisation (model.normalize_state) from state vectors [..., d]: each
        component's mean and std (at least `min_std`: a component random play hardly moves
        must not blow up)."""
        flat = obs.reshape(-1, obs.shape[-1]).float()
        if self.symlog:  # the statistics of what the encoder reads
            flat = symlog(flat)
        self.obs_mean.copy_(flat.mean(0))
        self.obs_std.copy_(flat.std(0, unbiased=False).clamp_min(min_std))
        self.obs_stats_set.fill_(1)

    def encode(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, logvar) of q(z|o) for observations of any leading shape: frames uint8
        [..., C, H, W], state vectors [..., D]; both [..., latent_dim]."""
        if not self.pixels:
            out = self.encoder(self.prepare(obs))
        elif self.conv_dtype is not None:
            # bf16 convolutions (use_fast_convs): the uint8 values go to bf16 as they are
            # (0..255 are exact in bf16) and the 1/255 moves into the first convolution's
            # weight: no fp32 copy of the frames and no pass over them to divide (measured on
            # a hopper batch: 14 ms for the fp32 route, 3 ms + 4 ms for bf16 then the divide).
            # The NHWC transpose is done on the uint8 frames, before the bf16 copy: it moves
            # half the bytes. (Converting to bf16 first is faster only while the frames sit in
            # cache; on a batch fresh from the replay it was not: 9.0 against 8.0 ms.)
            x = obs.reshape(-1, *obs.shape[-3:])
            if self.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            out = self.encoder(x.to(self.conv_dtype), in_scale=1.0 / 255.0)
        else:
            x = obs.reshape(-1, *obs.shape[-3:])
            if self.channels_last:  # convert the uint8 frames: 4x fewer bytes than floats
                x = x.contiguous(memory_format=torch.channels_last)
            out = self.encoder(self.prepare(x))
        if self.pixels:
            out = out.view(*obs.shape[:-3], out.shape[-1])
        if not self.variational:
            return out, torch.zeros_like(out)
        mu, logvar = out.chunk(2, dim=-1)
        return mu, logvar.clamp(-8.0, 4.0)

    def recon_target(self, obs: torch.Tensor) -> torch.Tensor:
        """What decode_raw reconstructs from obs: the whole stack or its newest frame, in
        [0, 1] (pixels); the newest state vector, standardised where model.normalize_state
        (state)."""
        if self.pixels:
            frames = obs[:, -self.recon_channels:]
            if self.channels_last:  # the decoder's output layout: the loss reads both alike
                frames = frames.contiguous(memory_format=torch.channels_last)
            return frames / 255.0
        return self._standardise(obs.float())

    def decode_raw(self, z: torch.Tensor) -> torch.Tensor:
        """The decoder's output before clamping: what the reconstruction loss sees (pixels: the
        whole stack when model.decode_stack, oldest frame first)."""
        if self.decoder is None:
            raise RuntimeError("the muzero model has no decoder")
        return self.decoder(z)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """The reconstruction of the newest frame in [0, 1] (pixels) or the state vector (in
        the observation's own units: standardisation undone)."""
        out = self.decode_raw(z)
        if not self.pixels:
            if self.normalize:
                out = out * self.obs_std + self.obs_mean
            return symexp(out) if self.symlog else out
        return out[:, -self.frame_channels:].clamp(0.0, 1.0)


# ----------------------------------------------------------------------------------------------
# g: dynamics
# ----------------------------------------------------------------------------------------------


@dataclass
class MixtureOut:
    """A mixture of K diagonal Gaussians over the next latent (per batch row)."""

    logit_pi: torch.Tensor  # [B, K]
    mu: torch.Tensor  # [B, K, L]
    log_std: torch.Tensor  # [B, K, L]

    def log_prob(self, target: torch.Tensor) -> torch.Tensor:
        """log p(target) under the mixture, [B] (paper's l_g is its negative)."""
        t = target.unsqueeze(1)
        comp = (-0.5 * ((t - self.mu) / self.log_std.exp()) ** 2 - self.log_std
                - 0.5 * math.log(2 * math.pi)).sum(-1)
        return torch.logsumexp(F.log_softmax(self.logit_pi, -1) + comp, dim=-1)

    def sample(self, noise: torch.Tensor) -> torch.Tensor:
        """Draw z given noise [B, 1+L]: column 0 uniform in [0,1) picks the component, the rest
        are standard normals. Reparametrised in mu and sigma, so gradients flow through them."""
        u, eps = noise[:, :1], noise[:, 1:]
        cdf = F.softmax(self.logit_pi, -1).cumsum(-1).detach()
        # component = number of cdf entries below u (inverse-cdf sampling)
        k = (cdf[:, :-1] < u).sum(-1)
        rows = torch.arange(k.shape[0], device=k.device)
        return self.mu[rows, k] + self.log_std[rows, k].exp() * eps

    def mean(self) -> torch.Tensor:
        return (F.softmax(self.logit_pi, -1).unsqueeze(-1) * self.mu).sum(1)


class MDNRNN(nn.Module):
    """g (lucid): LSTM over [z, a]; MDN head over z'; reward head. State = (z, h, c)."""

    def __init__(self, shapes: ModelShapes, cfg: ModelConfig) -> None:
        super().__init__()
        L, H, K = cfg.latent_dim, cfg.rnn_hidden, cfg.mixtures
        self.L, self.H, self.K = L, H, K
        self.min_log_std = cfg.min_log_std
        self.action_in = nn.Linear(shapes.act_dim, cfg.action_embed)
        inp = L + cfg.action_embed
        # model.dynamics_hidden: an MLP between [z, a] and the cell (None: the paper's)
        self.pre: nn.Sequential | None = None
        if cfg.dynamics_hidden > 0:
            D, layers = cfg.dynamics_hidden, []
            for i in range(cfg.dynamics_layers):
                layers += [nn.Linear(inp if i == 0 else D, D), nn.LayerNorm(D), nn.ELU()]
            self.pre, inp = nn.Sequential(*layers), D
        self.cell = nn.LSTMCell(inp, H)
        # one output layer for the mixture and the reward (World Models' MDN-RNN predicts
        # its extra signals from the same LSTM output); one matmul per search step.
        # Columns: K mixture logits, K*L means, K*L log stds, then the reward head's.
        W = value_width(cfg)
        self.reward_cols = value_cols(cfg)
        self.mdn = nn.Linear(H, K * (2 * L + 1) + W)
        if cfg.value_head == "twohot":
            start_uniform(self.mdn, W)

    def step(self, z: torch.Tensor, a: torch.Tensor, h: torch.Tensor, c: torch.Tensor
             ) -> tuple[MixtureOut, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One transition; a is the normalised actuator vector [B, act_dim] in [-1, 1]. The
        reward is the head's raw output (LucidModel.real_units turns it into real units)."""
        x = torch.cat([z, F.relu(self.action_in(a))], -1)
        if self.pre is not None:
            x = self.pre(x)
        h, c = self.cell(x, (h, c))
        out = self.mdn(h)
        B, K, L = z.shape[0], self.K, self.L
        logit_pi = out[:, :K]
        mu = out[:, K:K + K * L].view(B, K, L)
        log_std = out[:, K + K * L:K + 2 * K * L].reshape(B, K, L).clamp(self.min_log_std, 2.0)
        reward = out[:, self.reward_cols]
        return MixtureOut(logit_pi, mu, log_std), reward, h, c


class ResidualDynamics(nn.Module):
    """g (muzero baseline): s' = normalise(s + MLP([s, a])), reward from [s, a]."""

    def __init__(self, shapes: ModelShapes, cfg: ModelConfig) -> None:
        super().__init__()
        L = cfg.latent_dim
        self.action_in = nn.Linear(shapes.act_dim, cfg.action_embed)
        self.net = ResidualMLP(L + cfg.action_embed, cfg.head_hidden, L, cfg.res_blocks)
        W = value_width(cfg)
        self.reward_cols = value_cols(cfg)
        self.reward = ResidualMLP(L + cfg.action_embed, cfg.head_hidden, W, 0)
        if cfg.value_head == "twohot":
            start_uniform(self.reward.out, W)

    def step(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(next state, the reward head's raw output) for the normalised actuator vector a."""
        x = torch.cat([s, F.relu(self.action_in(a))], -1)
        return normalize_hidden(s + self.net(x)), self.reward(x)[:, self.reward_cols]


def normalize_hidden(s: torch.Tensor) -> torch.Tensor:
    """MuZero's min-max scaling of hidden states to [0, 1] per sample (Appendix G)."""
    lo = s.min(-1, keepdim=True).values
    hi = s.max(-1, keepdim=True).values
    return (s - lo) / (hi - lo).clamp_min(1e-5)


# ----------------------------------------------------------------------------------------------
# The whole model
# ----------------------------------------------------------------------------------------------


class LucidModel(nn.Module):
    """h, g and f together, with the two inference calls the search uses.

    The training-time calls (predict, transition) return the value and reward heads' raw output,
    what the losses fit: scalars in units of `value_scale` (the Huber loss is applied there), or
    two-hot logits [B, support_bins]. `real_units` turns either into real units [B], in which the
    search-facing calls (initial/prediction/dynamics_inference) return them.
    """

    def __init__(self, shapes: ModelShapes, cfg: ModelConfig, value_scale: float = 1.0) -> None:
        super().__init__()
        self.cfg = cfg
        self.kind = cfg.kind
        self.value_scale = float(value_scale)
        self.twohot = cfg.value_head == "twohot"
        self.real_mean = False  # model.support_mean=real (twohot only)
        self.value_width, self.value_cols = value_width(cfg), value_cols(cfg)
        if self.twohot:  # not persistent: the state dict holds learned tensors only
            self.register_buffer("value_support", centres(cfg.support_bins, cfg.support_limit),
                                 persistent=False)
            # model.support_mean=real: the bins' real values, what a prediction averages
            self.real_mean = cfg.support_mean == "real"
            self.register_buffer("value_support_real", symexp(self.value_support),
                                 persistent=False)
        self.sampled = shapes.sampled
        self._num_actions = shapes.num_actions
        if self.sampled:  # an index's bins are its base-`bins` digits (first actuator slowest)
            self.register_buffer("action_radix", shapes.bins ** torch.arange(
                shapes.act_dim - 1, -1, -1, dtype=torch.long), persistent=False)
        else:
            self.register_buffer("action_table", shapes.action_table.float().clone())
            mid = (shapes.action_high + shapes.action_low) / 2
            half = ((shapes.action_high - shapes.action_low) / 2).clamp_min(1e-6)
            self.register_buffer("action_norm", ((shapes.action_table - mid) / half).float())
        L = cfg.latent_dim
        self.latent_dim = L
        self.act_dim = shapes.act_dim
        if cfg.kind == "lucid":
            self.representation = Representation(shapes, cfg, variational=True)
            self.dynamics: nn.Module = MDNRNN(shapes, cfg)
            feat = L + cfg.rnn_hidden
            self.state_dim = L + 2 * cfg.rnn_hidden
            self.noise_dim = 1 + L
        elif cfg.kind == "muzero":
            self.representation = Representation(shapes, cfg, variational=False)
            self.dynamics = ResidualDynamics(shapes, cfg)
            feat = L
            self.state_dim = L
            self.noise_dim = 1  # unused: the baseline's dynamics is deterministic
        else:
            raise ValueError(f"model.kind: {cfg.kind!r} is not one of 'lucid', 'muzero'")
        # f: one residual trunk with a policy and a value output (one call per search leaf)
        self.factorized = cfg.policy_head == "factorized"
        if self.sampled:
            # the search draws joint actions from the per-actuator softmaxes themselves:
            # predict() returns their log-probabilities, [B, act_dim * bins], no joint table
            if not self.factorized:
                raise ValueError("env.action_mode='sampled' needs model.policy_head='factorized'")
            self.bins = shapes.bins
            n_policy = shapes.act_dim * shapes.bins
        elif self.factorized:
            if shapes.action_bins is None:
                raise ValueError("model.policy_head='factorized' needs a grid action set "
                                 "(env.action_mode='grid'); use policy_head='joint'")
            self.bins = shapes.bins
            # position of each action in the product-order enumeration of the grid
            weights = shapes.bins ** torch.arange(shapes.act_dim - 1, -1, -1)
            order = (shapes.action_bins * weights).sum(-1)
            self.product_order = bool((order == torch.arange(shapes.num_actions)).all())
            self.register_buffer("joint_order", order)
            n_policy = shapes.act_dim * shapes.bins
        else:
            n_policy = shapes.num_actions
        # columns: the policy's, then the value head's
        self.prediction = ResidualMLP(feat, cfg.head_hidden, n_policy + self.value_width,
                                      cfg.res_blocks)
        if self.twohot:
            start_uniform(self.prediction.out, self.value_width)
        # Q(s, a): the return of taking action a in s, read off the state and the action
        # directly (no dynamics step, no value at s'), in the value head's units
        self.q_net: ResidualMLP | None = None
        self.q_net2: ResidualMLP | None = None  # model.q_twin: TD3's second critic
        if cfg.q_head:
            self.q_net = ResidualMLP(feat + shapes.act_dim, cfg.head_hidden, self.value_width,
                                     cfg.res_blocks)
            if self.twohot:
                start_uniform(self.q_net.out, self.value_width)
            if cfg.q_twin:
                self.q_net2 = ResidualMLP(feat + shapes.act_dim, cfg.head_hidden,
                                          self.value_width, cfg.res_blocks)
                if self.twohot:
                    start_uniform(self.q_net2.out, self.value_width)

    @property
    def num_actions(self) -> int:
        return self._num_actions

    def use_fast_convs(self, conv_dtype: torch.dtype | None, channels_last: bool) -> LucidModel:
        """The learner's fast path for pixels (learner.trainer, bench/learner.py): the VAE's
        convolutions under autocast to `conv_dtype` (None: fp32; their latent-side linear
        layers stay fp32) and in the NHWC layout. Only the convolutions' arithmetic and layout
        change; the parameters stay fp32 and state_dict() loads into any model. A no-op for
        state observations."""
        rep = self.representation
        if not rep.pixels:
            return self
        rep.channels_last, rep.conv_dtype = channels_last, conv_dtype
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        for part in (rep.encoder, rep.decoder):
            if part is None:
                continue
            part.conv_dtype = conv_dtype
            part.net.to(memory_format=fmt)
            if isinstance(part, DeconvDecoder):
                part.channels_last = channels_last
        return self

    def action_inputs(self, action: torch.Tensor) -> torch.Tensor:
        """The dynamics' action input: actuator values normalised to [-1, 1], [B, act_dim]."""
        if self.sampled:
            b = torch.div(action.unsqueeze(-1), self.action_radix, rounding_mode="floor") \
                % self.bins
            return b.float() * (2.0 / (self.bins - 1)) - 1.0
        return self.action_norm[action]

    # --- pieces used by training and the pictures ---------------------------------------------

    def root_from_latent(self, z: torch.Tensor) -> torch.Tensor:
        """Search state at the root: (z, h=0, c=0) for lucid; normalised s for muzero."""
        if self.kind == "lucid":
            zeros = z.new_zeros(z.shape[0], 2 * self.cfg.rnn_hidden)
            return torch.cat([z, zeros], -1)
        return normalize_hidden(z)

    def split_state(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        L, H = self.latent_dim, self.cfg.rnn_hidden
        return state[:, :L], state[:, L:L + H], state[:, L + H:]

    def features(self, state: torch.Tensor) -> torch.Tensor:
        """Input of the prediction heads: [z, h] for lucid, s for muzero."""
        if self.kind == "lucid":
            return state[:, : self.latent_dim + self.cfg.rnn_hidden]
        return state

    def real_units(self, raw: torch.Tensor) -> torch.Tensor:
        """The raw output of the value or reward head (predict(), transition()) in real units
        [B]: the scalar times value_scale, or the two-hot logits decoded (shared.support)."""
        if self.twohot:
            if self.real_mean:
                return decode_real_on(raw, self.value_support_real)
            return decode_on(raw, self.value_support)
        if self.value_scale != 1.0:  # x * 1.0 is x: skip a dispatch in the common case
            return raw * self.value_scale
        return raw

    def predict(self, state: torch.Tensor, per_actuator: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """f: (policy logits [B, A], the value head's raw output: [B] in value_scale units, or
        two-hot logits [B, support_bins]; see real_units). A factorized head gives the joint
        log-probabilities, or with `per_actuator` (the loss: no joint table of bins^act_dim
        entries to build and differentiate) each actuator's, [B, act_dim * bins], as a sampled
        grid always does."""
        out = self.prediction(self.features(state))
        logits, value = out[:, :-self.value_width], out[:, self.value_cols]
        if self.sampled or (self.factorized and per_actuator):
            B = logits.shape[0]
            logits = F.log_softmax(logits.view(B, -1, self.bins), -1).reshape(B, -1)
        elif self.factorized:
            # log p(a) = sum_i log p_i(a_i): already normalised over the joint actions.
            # The grid enumerates actions in product order (first actuator slowest), so the
            # joint table is an outer sum, built one actuator at a time.
            B = logits.shape[0]
            per = F.log_softmax(logits.view(B, -1, self.bins), -1)
            joint = per[:, 0]
            for i in range(1, per.shape[1]):
                joint = (joint.unsqueeze(-1) + per[:, i].unsqueeze(1)).reshape(B, -1)
            logits = joint if self.product_order else joint[:, self.joint_order]
        return logits, value

    def q_raw(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The Q head's raw output (as predict()'s value) for action indices `action` [B] in
        states [B, S]; model.q_head must be on."""
        if self.q_net is None:
            raise ValueError("this model has no Q head (model.q_head=false)")
        a_in = self.action_inputs(action).to(state.dtype)
        return self.q_net(torch.cat([self.features(state), a_in], -1))

    def q_raws(self, state: torch.Tensor, action: torch.Tensor) -> list[torch.Tensor]:
        """q_raw() of every critic: the Q head's, and model.q_twin's second one."""
        if self.q_net is None:
            raise ValueError("this model has no Q head (model.q_head=false)")
        x = torch.cat([self.features(state), self.action_inputs(action).to(state.dtype)], -1)
        return [net(x) for net in (self.q_net, self.q_net2) if net is not None]

    def bin_values(self) -> torch.Tensor:
        """Each actuator's bin values normalised to [-1, 1] (the dynamics' and the Q head's
        action inputs), [act_dim, bins]: a factorized head's grid or a sampled grid."""
        b = torch.arange(self.bins, device=next(self.parameters()).device)
        bins = b.view(-1, 1).expand(self.bins, self.act_dim)  # row b: every actuator at b
        return self.action_inputs(self.action_of_bins(bins)).t().float()

    def q_of_values(self, state: torch.Tensor, a_in: torch.Tensor,
                    hold_weights: bool = False) -> torch.Tensor:
        """Q in real units [B] of actuator values `a_in` [B, act_dim] in [-1, 1] (any values,
        not only the grid's). `hold_weights`: the Q head's weights enter as constants, so the
        gradient reaches a_in (and the state) only: train.actor_weight's critic."""
        if self.q_net is None:
            raise ValueError("this model has no Q head (model.q_head=false)")
        x = torch.cat([self.features(state), a_in.to(state.dtype)], -1)
        if hold_weights:
            params = {k: v.detach() for k, v in self.q_net.named_parameters()}
            raw = torch.func.functional_call(self.q_net, params, (x,))
        else:
            raw = self.q_net(x)
        return self.real_units(raw)

    def mode_action(self, logits: torch.Tensor) -> torch.Tensor:
        """The policy's most probable action index [B] from predict()'s logits (a sampled
        grid's per-actuator ones: each actuator's most probable bin)."""
        if self.sampled:
            return self.action_of_bins(logits.view(logits.shape[0], -1, self.bins).argmax(-1))
        return logits.argmax(-1)

    def actuator_marginals(self, joint: torch.Tensor) -> torch.Tensor:
        """A distribution over the grid's joint actions [..., A] (a factorized head's enumerated
        grid) -> each actuator's marginal [..., act_dim * bins], in predict(per_actuator)'s
        order."""
        lead = joint.shape[:-1]
        if not self.product_order:  # into the product-order enumeration first
            joint = joint.new_zeros(joint.shape).index_copy_(-1, self.joint_order, joint)
        n = self.act_dim
        if n == 1:  # one actuator: the joint distribution is its marginal
            return joint
        grid = joint.reshape(*lead, *([self.bins] * n))
        d = len(lead)
        axes = range(d, d + n)
        return torch.stack([grid.sum(tuple(a for a in axes if a != d + i)) for i in range(n)],
                           -2).reshape(*lead, n * self.bins)

    def action_of_bins(self, bins: torch.Tensor) -> torch.Tensor:
        """Per-actuator bins [..., act_dim] (long) -> the action index the dynamics and the
        search take [...] (a factorized head's grid or a sampled grid)."""
        radix = self.bins ** torch.arange(self.act_dim - 1, -1, -1, device=bins.device)
        product = (bins * radix).sum(-1)  # position in the product-order enumeration
        if self.sampled or self.product_order:
            return product
        return torch.argsort(self.joint_order)[product]

    def transition(self, state: torch.Tensor, action: torch.Tensor, noise: torch.Tensor | None
                   ) -> tuple[torch.Tensor, torch.Tensor, MixtureOut | None]:
        """g: (next state, the reward head's raw output as in predict(), mixture or None).
        noise [B, 1+L] samples the next latent; None takes the mixture mean (deterministic, used
        by some pictures)."""
        a = self.action_inputs(action)
        if self.kind == "lucid":
            z, h, c = self.split_state(state)
            mix, reward, h, c = self.dynamics.step(z, a, h, c)
            z_next = mix.sample(noise) if noise is not None else mix.mean()
            return torch.cat([z_next, h, c], -1), reward, mix
        s, reward = self.dynamics.step(state, a)
        return s, reward, None

    def latent_of(self, state: torch.Tensor) -> torch.Tensor:
        """The latent part of a search state (what the decoder turns into a picture)."""
        return state[:, : self.latent_dim]

    # --- the search's two calls ----------------------------------------------------------------

    @torch.inference_mode()
    def initial_inference(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """obs -> (root state [B, S], policy logits [B, A], value [B] in real units).
        The root latent is the encoder mean: the search's randomness is the dynamics'."""
        mu, _ = self.representation.encode(obs)
        state = self.root_from_latent(mu)
        logits, value = self.prediction_inference(state)  # = predict(), fewer dispatches
        return state, logits, value

    @torch.inference_mode()
    def q_inference(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The Q head for the search and the TD targets: (state [B, S], action [B] long) -> Q
        in real units [B]; with model.q_twin the smaller of the two critics' (TD3's clipped
        double Q)."""
        if self.q_net2 is None:
            return self.real_units(self.q_raw(state, action))
        return torch.minimum(*[self.real_units(r) for r in self.q_raws(state, action)])

    def dynamics_inference(self, state: torch.Tensor, action: torch.Tensor,
                           noise: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """g for the search: (state, action [B] long, noise [B, noise_dim]) -> (next state,
        reward in real units). The latent is sampled from the MDN with the noise (open-loop
        re-sampling), or is the mixture's mean where noise is None (`search.latent=mean`)."""
        if not torch.is_inference_mode_enabled():  # the batched search enters it once per run
            with torch.inference_mode():
                return self.dynamics_inference(state, action, noise)
        if self.kind != "lucid":
            nxt, reward, _ = self.transition(state, action, None)
            return nxt, self.real_units(reward)
        # The same computation as transition() + MixtureOut.sample(), with fewer tensor ops:
        # this runs once per depth level of every simulation, the search's inner loop, where
        # each small op costs microseconds of dispatch whatever its size.
        fp = self._fast_params()
        # torch.split_with_sizes and chunk: Tensor.split is a Python wrapper that costs more
        z, h, c = torch.split_with_sizes(state, fp.sizes, 1)
        if self.sampled:  # no table of every action's embedding: embed the ones searched
            emb = F.relu(F.linear(self.action_inputs(action), fp.emb_weight, fp.emb_bias))
        else:
            emb = self._action_embedding().index_select(0, action)
        x = torch.cat([z, emb], 1)
        for lin, ln in fp.pre:  # model.dynamics_hidden's layers (none by default)
            x = F.elu(F.layer_norm(F.linear(x, *lin), *ln))
        h, c = torch.lstm_cell(x, (h, c), fp.w_ih, fp.w_hh, fp.b_ih, fp.b_hh)
        out = F.linear(h, fp.w_out, fp.b_out)
        if noise is None:  # MixtureOut.mean(): the components' means weighted by pi
            pi = out[:, :fp.K].softmax(-1)
            mus = out[:, fp.K:fp.K + fp.K * fp.L].view(-1, fp.K, fp.L)
            z = (pi.unsqueeze(-1) * mus).sum(1)
            return torch.cat([z, h, c], 1), self.real_units(out[:, fp.reward_cols])
        u, eps = torch.split_with_sizes(noise, fp.noise_sizes, 1)
        cdf = out[:, :fp.K].softmax(-1).cumsum(-1)
        k = (cdf[:, :-1] < u).sum(-1, keepdim=True)  # inverse-cdf component
        # mu and log std of component k in one gather: columns K + k L + [0, L) and + K L
        mu, log_std = out.gather(1, torch.add(fp.mix_cols, k, alpha=fp.L)).chunk(2, 1)
        z = torch.addcmul(mu, log_std.clamp(fp.min_log_std, 2.0).exp(), eps)
        return torch.cat([z, h, c], 1), self.real_units(out[:, fp.reward_cols])

    def weights_changed(self) -> None:
        """Say that the parameters were changed in place by something that does not bump their
        version counters: the fused Adam (learner/trainer.py) does not, so without this call the
        cached action embedding below kept the weights of its first use, and every inline
        evaluation searched with it (fixed December 24; tests/test_fast_update.py checks it)."""
        self._weights_epoch = getattr(self, "_weights_epoch", 0) + 1

    def _action_embedding(self) -> torch.Tensor:
        """relu(action_in(a)) for every discrete action, cached until the weights change: a
        load_state_dict or plain optimiser step bumps the tensors' version counters, the fused
        Adam calls weights_changed()."""
        fp = self._fast_params()
        w, b = fp.emb_weight, fp.emb_bias
        key = (w._version, b._version, w.data_ptr(), getattr(self, "_weights_epoch", 0))
        if getattr(self, "_emb_key", None) != key:
            with torch.inference_mode():
                self._emb = F.relu(F.linear(self.action_norm, w, b))
            self._emb_key = key
        return self._emb

    def _fast_params(self) -> _StepParams:
        """The tensors of the MDN-RNN step, looked up once: module attribute access costs more
        than the small ops it feeds. Optimiser steps and load_state_dict update these tensors in
        place, so the references stay current."""
        fp = getattr(self, "_fp", None)
        if fp is None:
            d: MDNRNN = self.dynamics
            L, K = d.L, d.K
            lat = torch.arange(L, device=d.mdn.weight.device)
            fp = self._fp = _StepParams(
                L=L, K=K, sizes=[L, d.H, d.H], noise_sizes=[1, L],
                w_ih=d.cell.weight_ih, w_hh=d.cell.weight_hh, b_ih=d.cell.bias_ih,
                b_hh=d.cell.bias_hh, w_out=d.mdn.weight, b_out=d.mdn.bias,
                min_log_std=d.min_log_std, mix_cols=torch.cat([K + lat, K + K * L + lat]),
                reward_cols=d.reward_cols,
                emb_weight=d.action_in.weight, emb_bias=d.action_in.bias,
                pre=_pre_params(d.pre))
        return fp

    def prediction_inference(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """f for the search: state -> (policy logits, value in real units).

        predict() with the trunk's layers called as functions on tensors looked up once (module
        calls cost more than these batch-8 layers) and the factorized joint table built with
        fewer ops; the same float operations in the same order, so the same numbers."""
        if not torch.is_inference_mode_enabled():  # the batched search enters it once per run
            with torch.inference_mode():
                return self.prediction_inference(state)
        inp, blocks, norm, head = self._trunk_params()
        x = F.relu(F.linear(self.features(state), *inp))
        for ln, fc1, fc2 in blocks:
            x = x + F.linear(F.relu(F.linear(F.layer_norm(x, *ln), *fc1)), *fc2)
        out = F.linear(F.relu(F.layer_norm(x, *norm)), *head)
        logits, value = out[:, :-self.value_width], out[:, self.value_cols]
        if self.sampled:
            B = logits.shape[0]
            logits = F.log_softmax(logits.view(B, -1, self.bins), -1).view(B, -1)
        elif self.factorized:
            B = logits.shape[0]
            # [B, act_dim, 1, bins]: per[i] broadcasts against the table so far as a new last axis
            per = F.log_softmax(logits.view(B, -1, self.bins), -1).unsqueeze(2).unbind(1)
            joint = per[0].view(B, -1)
            for p in per[1:]:
                joint = (joint.unsqueeze(-1) + p).view(B, -1)
            logits = joint if self.product_order else joint[:, self.joint_order]
        return logits, self.real_units(value)

    def _trunk_params(self) -> tuple:
        """The prediction trunk's tensors as F.linear / F.layer_norm arguments (see
        _fast_params: updated in place, so the references stay current)."""
        tp = getattr(self, "_tp", None)
        if tp is None:
            m: ResidualMLP = self.prediction

            def ln(n: nn.LayerNorm) -> tuple:
                return (n.normalized_shape, n.weight, n.bias, n.eps)

            def lin(f: nn.Linear) -> tuple:
                return (f.weight, f.bias)

            tp = self._tp = (lin(m.inp), [(ln(b.norm), lin(b.fc1), lin(b.fc2)) for b in m.blocks],
                             ln(m.norm), lin(m.out))
        return tp


def _pre_params(pre: nn.Sequential | None) -> tuple:
    """MDNRNN.pre's (Linear, LayerNorm, ELU) layers as ((weight, bias), layer_norm args) pairs
    for the fast step; () where there is no MLP."""
    layers = list(pre or [])
    return tuple(((lin.weight, lin.bias), (ln.normalized_shape, ln.weight, ln.bias, ln.eps))
                 for lin, ln in zip(layers[0::3], layers[1::3], strict=True))


class _StepParams(NamedTuple):
    """What LucidModel.dynamics_inference reads of the MDN-RNN, gathered once."""

    L: int
    K: int
    sizes: list[int]  # (z, h, c) widths of the search state
    noise_sizes: list[int]  # (component uniform, latent normals)
    w_ih: torch.Tensor
    w_hh: torch.Tensor
    b_ih: torch.Tensor
    b_hh: torch.Tensor
    w_out: torch.Tensor
    b_out: torch.Tensor
    min_log_std: float
    mix_cols: torch.Tensor  # [2L] output columns of component 0's mu, then its log std
    reward_cols: int | slice  # the reward head's output columns, the last (MDNRNN.reward_cols)
    emb_weight: torch.Tensor
    emb_bias: torch.Tensor
    # model.dynamics_hidden's layers: ((weight, bias), layer_norm args) each, () without them
    pre: tuple = ()


def grid_bins(table) -> tuple[torch.Tensor | None, int]:
    """(bin index [A, act_dim], bins) if the action table is a full grid, else (None, 0)."""
    table = np.asarray(table)
    cols = [np.unique(table[:, i], return_inverse=True) for i in range(table.shape[1])]
    bins = {len(u) for u, _ in cols}
    if len(bins) != 1 or bins.pop() ** table.shape[1] != table.shape[0]:
        return None, 0
    idx = np.stack([inv.reshape(-1) for _, inv in cols], 1)
    if len({tuple(r) for r in idx.tolist()}) != table.shape[0]:
        return None, 0
    return torch.as_tensor(idx, dtype=torch.long), len(cols[0][0])


def shapes_from_spec(spec) -> ModelShapes:  # spec: shared.envs.EnvSpec (kept untyped: no import cycle)
    """ModelShapes read from an EnvSpec."""
    if spec.action_table is None:  # a sampled grid: no table to read the bins from
        action_bins, bins = None, int(spec.bins)
    else:
        action_bins, bins = grid_bins(spec.action_table)
    return ModelShapes(
        action_bins=action_bins, bins=bins,
        obs_mode=spec.obs_mode,
        stacked_shape=tuple(spec.stacked_shape),
        frame_channels=3 if spec.obs_mode == "pixels" else int(spec.frame_shape[0]),
        action_table=None if spec.action_table is None else
        torch.tensor(spec.action_table, dtype=torch.float32),
        action_low=torch.tensor(spec.action_low, dtype=torch.float32),
        action_high=torch.tensor(spec.action_high, dtype=torch.float32),
    )


def build_model(spec, cfg: ModelConfig, value_scale: float = 1.0) -> LucidModel:
    return LucidModel(shapes_from_spec(spec), cfg, value_scale)

"""One typed configuration for every LucidZero process.

A run is described by a `RunConfig` made of small frozen sections. Presets give the paper's values
(Sec. IV: Adam lr 1e-4, batch 32, discount 0.999, replay 100k, 20 simulations, temperature 0.9,
3000 bootstrap samples, 600k training steps); a TOML file and `--set section.field=value` pairs
override them. Facts about the environment (observation shape, actuator count, action count) are
never written here: they are read from the environment (see `shared.envs.EnvSpec`).

The resolved config is written as JSON beside every run's results together with its hash; the
hash is what processes compare in the wire handshake.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import typing
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from shared.files import atomic_write_text


class ConfigError(ValueError):
    """A configuration value is missing, unknown or out of range. The message names the field."""


@dataclass(frozen=True)
class EnvConfig:
    env_id: str = "InvertedPendulum-v5"
    """Any gymnasium MuJoCo id (`InvertedPendulum-v5`, `Hopper-v5`, `HalfCheetah-v5`, `Humanoid-v5`)."""
    obs_mode: Literal["pixels", "state"] = "pixels"
    """`pixels`: rendered RGB frames (the paper); `state`: the simulator's observation vector."""
    image_size: int = 64
    """Side of the square rendered frame, in pixels."""
    frame_stack: int = 3
    """Frames stacked into one observation (pixels only; state observations use 1)."""
    action_mode: Literal["grid", "codebook", "sampled"] = "grid"
    """`grid`: `bins` values per actuator, joint enumeration (paper Sec. IV); `codebook`: K-means
    centres read from `codebook_path` (paper Sec. V); `sampled`: the same grid never enumerated:
    the search samples `search.sampled_actions` joint actions per node from the factorized policy
    (Sampled MuZero), so there is no joint-action cap and any MuJoCo id runs."""
    bins: int = 4
    """Values per actuator in `grid` mode, evenly spaced over the actuator's control range."""
    max_joint_actions: int = 4096
    """Refuse a `grid` whose joint action count passes this cap (Humanoid with 4 bins is 4^17;
    `sampled` has no cap)."""
    codebook_path: str = ""
    """File of codebook centres (`.npy`, float32 [K, act_dim]) for `codebook` mode; empty: the
    codebook is built when the env spec is made, as K-means over uniformly random actions (what
    random bootstrap play does), seeded, so every process of a run builds the same one."""
    codebook_size: int = 64
    """K of the codebook built when `codebook_path` is empty."""
    max_episode_steps: int = 1000
    """Time limit of one episode in simulator steps (gymnasium's MuJoCo default is 1000), at
    any `action_repeat`: returns stay on the task's usual scale."""
    action_repeat: int = 1
    """Simulator steps per agent decision (rewards summed; the observation is the last step's).
    Env steps (`max_env_steps`, the curves' x axis) count simulator steps, decisions x repeat;
    replay rows, `train.bootstrap_samples` and the replay ratio count decisions."""
    camera_distance: float = 0.0
    """Pixels only: metres from the render camera to its look-at point; 0 keeps the task's own
    camera (shared/envs.py, `_CAMERA_VIEWS`: Hopper's sits 2.6 m away)."""
    camera_lookat_z: float = 0.0
    """Pixels only: > 0 holds the camera's look-at point at this height (metres) while it
    follows the tracked body along x alone, so the body's rise, fall and tilt move it in the
    frame; 0 keeps the task's own camera, which for a tracked body (Hopper, HalfCheetah,
    Humanoid) follows its centre of mass in all three axes. For a fixed camera: its look-at
    height."""
    floor_contrast: float = 1.0
    """Pixels only: the floor texture's contrast about its mean grey, as drawn (physics is not
    touched): 1 keeps the task's checkerboard (black and 0.8 grey on the locomotion tasks), 0
    draws a plain grey floor. A low contrast leaves the squares' motion visible (the body's
    speed) while the reconstruction term no longer spends the latent on the floor."""


@dataclass(frozen=True)
class ModelConfig:
    kind: Literal["lucid", "muzero"] = "lucid"
    """`lucid`: VAE + MDN-RNN (paper Sec. III-C); `muzero`: deterministic residual dynamics, no
    decoder (the paper's baseline, Fig. 5)."""
    latent_dim: int = 32
    """Size of the latent z."""
    channels: tuple[int, ...] = (16, 32, 64, 128)
    """Conv encoder channels per stride-2 layer (the decoder mirrors them). World Models uses
    (32, 64, 128, 256); the light CPU default halves them (docs/DESIGN.md Sec. 5)."""
    state_hidden: int = 128
    """Width of the MLP encoder/decoder for `state` observations."""
    rnn_hidden: int = 128
    """LSTM hidden size of the MDN-RNN (World Models: 256)."""
    mixtures: int = 5
    """Gaussian components of the MDN over the next latent."""
    head_hidden: int = 128
    """Width of the residual MLP policy/value heads."""
    res_blocks: int = 1
    """Residual blocks in each head (and in the `muzero` dynamics)."""
    action_embed: int = 16
    """Size of the learned action embedding fed to the dynamics."""
    dynamics_hidden: int = 0
    """Width of an MLP (`dynamics_layers` Linear + LayerNorm + ELU layers) between the
    dynamics' input [z, action embedding] and its LSTM cell (`lucid` model). 0: the input goes
    to the cell directly (the paper's MDN-RNN). From a search root the cell starts at h = c = 0,
    so its first step is one gated layer of `rnn_hidden` units: on HalfCheetah transitions
    that layer fit the action effect (the spread of next states over 64 actions at one
    state) with an R^2 of ~0.74, two 256-wide layers before it ~0.8 (README, "Does it
    learn?")."""
    dynamics_layers: int = 2
    """Layers of that MLP (with dynamics_hidden > 0)."""
    min_log_std: float = -4.0
    """Floor of the MDN's per-dimension log standard deviation."""
    decode_stack: bool = True
    """Pixels: the VAE decoder reconstructs every frame of the stack it encodes, not only the
    newest. With the newest frame alone the latent need only hold the pose: the motion that the
    older frames show (velocities, which balance and gait depend on) then gets into the latent
    only through the value and dynamics gradients, and on InvertedPendulum it did not (a linear
    probe read the pole's angle from the latent with R^2 0.999, its angular velocity with 0.34)."""
    policy_head: Literal["joint", "factorized"] = "joint"
    """`joint`: one logit per joint action (the paper); `factorized`: one softmax per actuator
    over its bins, the joint prior being their product (grid action sets only). 4^6 joint logits
    cost a 4096-wide output layer per search leaf; 6 x 4 factorized logits cost almost nothing
    and share what is learned about one actuator across all joint actions that use its value."""
    value_head: Literal["scalar", "twohot"] = "scalar"
    """How the value and reward heads predict: `scalar`, one output fitted by a Huber loss in units
    of `train.value_scale`; `twohot`, `support_bins` logits over a symlog-spaced support fitted by
    cross-entropy to the target's two-hot (MuZero App. F, DreamerV3), which needs no scale chosen
    per task: locomotion returns run from single digits to thousands (shared/support.py)."""
    normalize_state: bool = False
    """State observations: the encoder reads, and the decoder rebuilds, each component
    standardised by a mean and std measured on the first pretraining batch (random play,
    frozen after; part of the weights, so actors and checkpoints carry them). MuJoCo state
    vectors mix angles of ~0.1 with velocities of ~10: in raw units the reconstruction loss
    is all velocities. Ignored for pixels."""
    state_symlog: bool = False
    """State observations: the encoder reads, and the decoder rebuilds, each component through
    symlog(x) = sign(x) ln(1 + |x|) (DreamerV3's squashing of vector inputs; before the
    standardisation where `normalize_state` is on too). It needs no statistics, so it suits
    states whose components differ by orders of magnitude where random play leaves some
    constant: Humanoid-v5's 348 components reach +-4300 (the contact forces, cfrc_ext) beside
    angles of ~0.1, and in raw units its reconstruction loss is those forces. Ignored for
    pixels."""
    q_head: bool = False
    """A Q head Q(s, a) beside the value head: a residual MLP on the prediction features and
    the action (actuator values in [-1, 1]), in the value head's units, fitted to the same
    n-step return as the value of the step it starts (train.q_loss_weight). It rates an action
    without a dynamics step and the value of the state it leads to, which is what
    `train.cmpo_source=q` ranks actions with."""
    q_twin: bool = False
    """model.q_head: two critics, each fitted to the same targets, and the smaller of their
    two Qs where a Q is read for a TD target or the search (TD3's clipped double Q, Fujimoto
    et al. 2018: one critic climbed by its own actor overestimates); train.actor_weight climbs
    the first, as TD3's actor does."""
    support_bins: int = 101
    """Bins of the `twohot` support (an odd count puts a bin centre on 0)."""
    support_mean: Literal["symlog", "real"] = "symlog"
    """Where a `twohot` target is split and the prediction's mean is taken. `symlog`: the
    target's two-hot has mean symlog(x) and the prediction is symexp of the mean symlog bin
    centre (MuZero App. F's form, with symlog for its h): a head fitted to targets that are
    spread (n-step returns of noisy play, states the latent does not tell apart) predicts
    symexp(E[symlog z]), well below E[z] (targets -5 and 100 in equal parts: 3.1, not 47.5).
    `real`: the same two bins split in real units and the prediction the mean of symexp(centre)
    (DreamerV3's decoding), so the prediction is the targets' mean."""
    support_limit: float = 10.0
    """The `twohot` support spans [-limit, limit] in symlog space: |x| up to e^limit - 1 (~22000
    for 10); larger targets are clipped to the end bins."""


@dataclass(frozen=True)
class SearchConfig:
    simulations: int = 20
    """MCTS simulations per move (paper Sec. IV)."""
    max_depth: int = 50
    """Maximum rollout length inside the tree (paper Sec. IV)."""
    pb_c_init: float = 1.25
    """pUCT c1 (MuZero Appendix B)."""
    pb_c_base: float = 19652.0
    """pUCT c2 (MuZero Appendix B)."""
    dirichlet_alpha: float = 0.25
    """Root Dirichlet noise concentration (MuZero Atari)."""
    exploration_fraction: float = 0.25
    """Weight of the root noise in the root prior."""
    temperature: float = 0.9
    """Visit-count temperature when acting (paper Sec. IV); evaluation uses 0 (argmax). pUCT root
    only: a `gumbel` root plays its own action (see `root`) and ignores it."""
    actuator_epsilon: float = 0.0
    """Training play only: after the search chose the move, each actuator's bin is replaced by
    a uniformly random bin with this probability (a codebook action: the whole action), what
    TD3's Gaussian action noise does for a continuous policy. Once the prior is peaked, 20
    simulations send every visit to its mode, the visit distribution is one-hot and the
    temperature samples nothing else: play repeats one gait and the model never sees the
    outcome of another action. The row keeps the search's policy target and root value.
    0: off."""
    colored_noise_scale: float = 0.0
    """Training play only: sigma of temporally correlated Gaussian noise added to the move's
    actuator values (each actuator's range mapped to [-1, 1]); each actuator then plays the bin
    nearest to its perturbed value (grid action sets, enumerated or sampled). One noise sequence
    per actuator and episode, with power spectrum ~ 1/f^beta (`colored_noise_beta`), so a
    deviation lasts a stretch of moves where `actuator_epsilon`'s lasts one (pink noise:
    Eberhard et al., ICLR 2023; actor/noise.py). With 4 bins (spacing 2/3) a sigma of 0.2 moves
    an inner bin at ~10% of the moves. The row keeps the search's policy target, as with
    actuator_epsilon (whose redraws come after it). 0: off."""
    colored_noise_beta: float = 1.0
    """`colored_noise_scale`: the noise's spectral exponent (0 white, 1 pink, 2 red)."""
    root: Literal["puct", "gumbel"] = "puct"
    """Root action selection. `puct`: MuZero's pUCT with Dirichlet noise on the root prior; the
    move is sampled from visits^(1/temperature) and the policy target is the visit distribution.
    `gumbel`: Gumbel MuZero (Danihelka et al., ICLR 2022; mctx `gumbel_muzero_policy`): no
    Dirichlet noise; in training m = `gumbel_considered` actions are drawn without replacement by
    Gumbel-top-k over the root logits (evaluation: g = 0, the top-m logits), Sequential Halving
    spreads the simulations over them, the move played is the best survivor by g + logits +
    sigma(q) (no temperature) and the policy target is the improved policy
    softmax(logits + sigma(completed Q)) over all actions. Below the root, pUCT either way."""
    gumbel_considered: int = 16
    """Gumbel root: m, the actions considered at the root (mctx `max_num_considered_actions`;
    min(m, actions) are used)."""
    gumbel_c_visit: float = 50.0
    """Gumbel root: c_visit of sigma(q) = (c_visit + max_b N(b)) c_scale q (mctx `maxvisit_init`)."""
    gumbel_c_scale: float = 0.1
    """Gumbel root: c_scale of sigma(q), applied to min-max normalised Q (mctx `value_scale`)."""
    gumbel_q_range: Literal["root", "tree"] = "root"
    """Gumbel root: the range q_hat is min-max normalised over. `root`: the completed Q of the
    root's own actions (mctx `qtransform_completed_by_mix_value` with `rescale_values`), so
    sigma spreads the root's choices over its full scale; `tree`: every Q in the tree, the
    range pUCT uses below the root, which at depth spans far more than the root's choices
    differ by: sigma then hardly moves the improved policy off the prior (run hc-gs, tree:
    the policy's entropy stayed at 7.4 of 8.3 nats for 40k env steps)."""
    gumbel_noise: bool = True
    """Gumbel root: draw g ~ Gumbel(0) in training play (Gumbel MuZero). False: g = 0 in
    training too, the root plays the searched best action and exploration comes from the
    candidates themselves (a sampled grid's draws, `widened_actions`): EfficientZero V2's
    released setting for continuous control (`use_gumble_noise` off)."""
    gumbel_target: Literal["improved", "best"] = "improved"
    """Gumbel root: the policy target. `improved`: pi' = softmax(logits + sigma(completed Q))
    (Gumbel MuZero). `best`: all of the target on the action the root plays (a sampled grid:
    each actuator's bin of it), EfficientZero V2's loss -log pi(a_best) for action dimensions
    above 1: over a sampled root's m candidates the improved policy's per-actuator marginals
    stay near the proposal's, and the policy hardly sharpens (run hc-gs: 7.4 of 8.3 nats)."""
    widened_actions: int = 0
    """Gumbel root over a sampled grid: how many of its m candidates are drawn from the
    policy tempered by `widen_temperature` (each actuator's softmax(log pi / tau)) instead of
    the policy itself, so the root keeps trying actions the policy has left (EfficientZero V2
    draws 12 of its 16 root samples with the Gaussian's sigma x 3). 0: off."""
    widen_temperature: float = 3.0
    """`widened_actions`: tau of the tempered draws (1: the policy itself)."""
    latent: Literal["sample", "mean"] = "sample"
    """Which next latent the search's dynamics steps give (the `lucid` model). `sample`: a
    draw from the MDN, fresh at every simulation along the node's action sequence (the paper's
    open-loop search: a node's Q then averages the dynamics' outcomes, one draw per visit);
    `mean`: the mixture's mean, the same latent at every visit, so Q differs between actions by
    what the model expects of them and not by which draws their few visits got (20 simulations
    give most candidates one or two). The training unroll samples either way."""
    root_lookahead: int = 0
    """One-step lookahead at the root (enumerated action sets: `grid`, `codebook`): before the
    simulations, K actions (all of them where K >= the action count, else K distinct ones drawn
    uniformly) are evaluated in one batched model call, Q1(a) = r(a) + gamma v(s'_a) with the
    dynamics' mean latent, and the root prior becomes (1 - w) prior + w softmax(scale q1_hat)
    over them (q1_hat: Q1 min-max normalised over the K), w = `lookahead_weight`, scale =
    `lookahead_scale`. With a peaked prior pUCT's 20 simulations visit the prior's mode and
    little else (HalfCheetah: 1.3 distinct root actions per search, while the model ranked
    thousands of the 4096 above the move it played), so the visit target cannot move the
    policy; the lookahead puts the actions the model rates best among the candidates. 0: off."""
    lookahead_source: Literal["model", "q"] = "model"
    """`root_lookahead`: what scores the K candidates: `model`, Q1 = r + gamma v(s') through
    one dynamics step; `q`, the Q head's Q(s, a) (model.q_head), fitted to the stored returns
    and so not bound by how well the dynamics tell actions apart."""
    lookahead_weight: float = 0.5
    """`root_lookahead`: w, the lookahead distribution's share of the root prior."""
    lookahead_scale: float = 50.0
    """`root_lookahead`: the inverse temperature of softmax(scale q1_hat), q1_hat in [0, 1].
    Over hundreds of candidates many lie near the top: at 10 the share w spread over dozens
    of them, each below the prior's own top actions, and the search visited the prior's
    choices as before (a HalfCheetah checkpoint); at 50 it goes to the best few."""
    sampled_actions: int = 16
    """`env.action_mode = sampled` only: K, the joint actions drawn per expanded node from the
    factorized policy (Sampled MuZero, Hubert et al. 2021); duplicates merge, and a candidate's
    prior is its share of the K draws (beta-hat / beta * pi with beta = pi)."""
    sampled_rule: Literal["sample", "top"] = "sample"
    """`sampled` only: how a node's K candidates are chosen. `sample`: drawn from the factorized
    policy (Sampled MuZero); `top`: the K most probable joint actions, found by a beam over the
    actuators without enumerating them: the candidates and priors of the enumerated grid's
    pUCT search (its top `simulations + 1` by prior) at any action count."""
    sampled_mode_first: bool = False
    """`sampled` only: the first of the K draws of every node is the policy's mode (each
    actuator's most likely bin), so the greedy action is always among the candidates."""


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 1e-4
    """Adam learning rate (paper Sec. IV)."""
    batch_size: int = 32
    """Unrolls per update (paper Sec. IV)."""
    discount: float = 0.999
    """gamma of the n-step value targets and of the search backups (paper Sec. IV)."""
    terminal_reward: float = 0.0
    """Added to the training targets' reward of every transition into a termination (a fall):
    the reward head's target and the n-step value sums, never the stored rewards, the logged
    returns or the evaluations, which stay the environment's. 0 (default) is off; negative is
    a penalty for ending the episode, shaping the targets toward staying alive."""
    unroll_steps: int = 5
    """K: dynamics steps unrolled per sample, trained by backpropagation through time."""
    td_steps: int = 10
    """n of the bootstrapped n-step value target z_t (paper Sec. III-C)."""
    replay_capacity: int = 100_000
    """Replay size in transitions, FIFO eviction (paper Sec. IV)."""
    bootstrap_samples: int = 3000
    """Random-action transitions collected before search begins (paper Sec. IV)."""
    pretrain_steps: int = 500
    """Updates of VAE and dynamics (l_h + l_g) on the bootstrap samples before search."""
    training_steps: int = 600_000
    """Learner updates in a full run (paper Sec. IV)."""
    updates_per_env_step: float = 0.25
    """Replay ratio: learner updates per environment transition, held by the replay's
    samples-per-insert limiter (train.batch_size x this many unrolls per transition), inline and
    distributed alike."""
    publish_every: int = 50
    """Learner updates between two weights versions handed to the actors (inline and
    distributed: inline the actors' model copy is refreshed, distributed the weights server and
    the shared-memory slot)."""
    weight_decay: float = 0.0
    """L2 weight decay of Adam."""
    grad_clip: float = 5.0
    """Global gradient-norm clip."""
    value_loss_weight: float = 1.0
    """Weight of l_v."""
    policy_loss_weight: float = 1.0
    """Weight of l_p."""
    policy_entropy_weight: float = 0.0
    """Weight of an entropy bonus on the policy head: the loss gets -weight x H(prior), in nats,
    averaged over the unroll steps that have a policy target (LightZero's Sampled EfficientZero
    uses one for MuJoCo). With 20 simulations over a peaked prior nearly every visit goes to
    the prior's mode, the visit target is the mode again, and a played move explores nothing.
    0: the paper's loss."""
    cmpo_weight: float = 0.0
    """Weight of a model-based policy-improvement term beside the visit target (Muesli's CMPO,
    Hessel et al. 2021, in a per-actuator form; factorized and sampled-grid heads only). For
    each batch row, one joint action is drawn from the prior; every actuator's every bin is
    then tried in it with the other actuators held (act_dim x bins candidates), each scored by
    the model's one-step Q = r + gamma v(s') at the mixture-mean next latent. The target of
    actuator i is pi_i(b) exp(clip(A_i(b) / sigma, -c, c)), normalised, with A the advantage
    over pi_i's mean Q and sigma the batch's std of A; the loss is its cross-entropy to
    pi_i. It moves probability toward bins the model rates higher even where the search spent
    no visits (a peaked prior gets ~1 distinct root action per move from 20 simulations), by
    at most exp(2c) per target. 0: off."""
    cmpo_source: Literal["model", "q"] = "model"
    """Where cmpo_weight's Q comes from: `model`, r + gamma v(s') through one dynamics step;
    `q`, the Q head (model.q_head), trained on the stored transitions' returns (a critic, as
    in TD3 or MR.Q) and so not bound by how well the dynamics tell actions apart."""
    q_target: Literal["return", "td_value", "td_q"] = "return"
    """What the Q head (model.q_head) is fitted to at unroll step k. `return`: z_k, the
    n-step return of the row's play, bootstrapped from the root value stored with the row:
    four of its five rewards come from the behaviour's later moves and its tail from a stale
    search, so it says little about a_k itself. `td_value`: the one-step TD target
    r_k + gamma v_target(o_{k+1}), v_target the target network's value head at the next
    observation (0 after a termination). `td_q`: r_k + gamma Q_target(o_{k+1}, a'), a' the
    target network's policy mode there: the greedy policy's Q, learned off-policy from every
    move stored (TD3's target policy, without its smoothing). The target network is refreshed
    every `target_update_every` updates."""
    q_td_steps: int = 1
    """n of the Q head's TD target (train.q_target td_value / td_q): unroll step k's target
    sums the stored rewards of steps k .. k+n-1 (as far as the unroll and the episode go) and
    bootstraps from the target network there. A one-step target carries a return back at
    most one step per target refresh (train.target_update_every): at 200 updates a refresh
    and gamma 0.99, at most ~10% of the return after 2000 updates; n steps carry it up to n
    times as fast, at the cost of the behaviour's own moves in the sum (near-greedy under
    quiet play). At most train.unroll_steps."""
    q_loss_weight: float = 1.0
    """Weight of the Q head's loss (model.q_head): the cross-entropy (two-hot) or Huber
    (scalar) of Q(s_k, a_k) against the n-step return z_k, over the unroll's steps with a
    stored action."""
    actor_weight: float = 0.0
    """Weight of a deterministic policy gradient through the Q head (DDPG and TD3's actor
    objective; model.q_head, a factorized or sampled-grid head): each actuator's expected
    action under its softmax, a_i = sum_b pi_i(b) v_b (v_b the bin's value in [-1, 1]), is fed
    to Q(s_0, a) with the Q head's weights held, and the loss is -Q / mean|Q| over the batch
    (TD3+BC's normalisation: the same step size at any return scale). Its gradient moves each
    actuator's probability toward the bins on the side where the critic rises, at every
    state of every batch, where the visit target moves the prior only where the search's few
    simulations found a better action. With train.q_target=td_q the critic is the greedy
    policy's Q, learned off-policy from every stored move, as TD3's is. 0: off."""
    q_states: Literal["unroll", "encoded"] = "unroll"
    """What the Q head (model.q_head) is fitted on and train.actor_weight's actor reads.
    `unroll`: the unroll's own states, step 0 from `train.root_latent` and steps 1..K-1 the
    dynamics' imagined ones. `encoded`: every step's real observation encoded, at the
    encoder's mean (the latent the search's root takes; no gradient into the encoder past
    step 0): a critic on the states the agent meets, as TD3's is on the observations, not on
    noisy draws (on HalfCheetah a draw's noise outweighs the encoding's spread in 21-26 of
    the 32 latent dimensions: `lucidzero explain latent`) or imagined steps."""
    cmpo_clip: float = 1.0
    """c of cmpo_weight: the normalised advantage's clip (Muesli's 1)."""
    cmpo_base: Literal["prior", "uniform"] = "prior"
    """What cmpo_weight's target reweights: the `prior` (Muesli's CMPO; updated against its
    own target again and again it can only sharpen) or `uniform` (a Boltzmann target over
    the clipped advantages, whose entropy stays bounded below)."""
    dynamics_loss_weight: float = 1.0
    """Weight of l_g (latent NLL + reward NLL)."""
    recon_loss_weight: float = 1.0
    """Weight of the reconstruction part of l_h."""
    recon_pixel_scale: float = 0.1
    """Scale of the pixel reconstruction's Huber loss: errors are divided by it first, so the loss
    is quadratic below this error and linear above. On frames that are mostly background, a
    scale of 1 lets the VAE ignore the few pixels of the robot (measured: the pole vanished)."""
    kl_weight: float = 1.0
    """Weight of the KL part of l_h."""
    reward_loss_weight: float = 1.0
    """Weight of the reward part of l_g inside l_g."""
    root_latent: Literal["sample", "mean"] = "sample"
    """Which latent of o_t the unroll (heads and dynamics) starts from in training: a
    reparametrised `sample` of q(z|o) (the VAE's own, also what l_h decodes), or its `mean`,
    the latent the search starts from when acting. The reconstruction always decodes a sample."""
    unroll_latent: Literal["sample", "mean"] = "sample"
    """Which next latent the training unroll carries on from at steps 1..K (the `lucid`
    model; the MDN's likelihood of the encoder's next latent is its loss either way): a `sample`
    of the mixture, or its `mean`, what the search's `search.latent=mean` steps through. The
    heads at steps >= 1 are trained on these latents: on samples, a value head learns a
    function blurred by the MDN's spread, which on HalfCheetah is as wide as one step's change
    of the latent, so it cannot tell the next states of two nearby actions apart (`lucidzero
    explain ranking`)."""
    reanalyse_fraction: float = 0.0
    """Share of each batch whose value targets are reanalysed (MuZero Reanalyse, EfficientZero):
    z = the stored rewards' n-step sum + gamma^n v(s_{t+n}) with v from the target network
    instead of the root value stored when the row was played (stale, and missing for random
    bootstrap rows). 0: the paper's targets only. Costs one encoder + value-head pass over the
    bootstrap observations per reanalysed sample."""
    value_backup: Literal["value", "max"] = "value"
    """What a reanalysed value target bootstraps from at s_{t+n}: the target network's value
    v(s_{t+n}) (`value`: the value of the policy that played, MuZero Reanalyse's), or the best
    one-step lookahead there, max_a r(s, a) + gamma v(s'_a), with the target network's
    mixture-mean dynamics (`max`: a value-iteration backup, off-policy like Q-learning's, so that
    an action the behaviour seldom took but the model says keeps the agent alive raises the
    value). Over every joint action where there are at most `train.backup_actions`, else over
    the target prior's most likely ones. Needs train.reanalyse_fraction > 0."""
    backup_actions: int = 64
    """`value_backup=max`: how many actions the max runs over at each bootstrap state (all of
    them where the task has this many or fewer). Costs one dynamics and prediction call on
    this many rows per bootstrap state."""
    reanalyse_policy_fraction: float = 0.0
    """Share of each batch whose policy targets are reanalysed (MuZero Reanalyse's policy part,
    EfficientZero): the stored observation of every unroll step is searched again with the
    target network (`search` as in play, no root noise), and that search's visit distribution
    (a factorized head: its per-actuator marginals) replaces the one stored when the row was
    played, which came from the network of then; rows of random bootstrap play get a policy
    target too. Inline runs only (the learner imports no other role, so the inline launcher
    hands it the actors' search); the distributed runtime's `lucidzero reanalyse` processes do
    this on their own cores, and the distributed learner refuses the field. Costs one search over (K+1) x the reanalysed samples per update. 0: the
    stored targets only."""
    value_cut: bool = False
    """Value targets stop at the first move the training play's noise made (a move the stored
    policy gives probability 0: search.actuator_epsilon, or root noise drawing an unvisited
    action) and bootstrap from the value of the state it was made in, so the rewards summed
    are the search's own moves' and z estimates the value of the agent that is evaluated, not
    of its noisy behaviour (Watkins's Q(lambda) cut). Measured: `lucidzero play --mode train`
    on HalfCheetah checkpoints returned a third to half of the greedy episodes with
    actuator_epsilon 0.05, and the value head sat at 0.07-0.35 of the greedy return. On the
    HalfCheetah preset it lifted seed 1 (791.6 at 100k, against 265.5) and not seeds 2 and 3
    (-302.8 at 50k, -60.3 at 34k, below the preset there; docs/results/halfcheetah.md), so it is
    off. With train.reanalyse_fraction=1 as well the greedy values came to 0.40-0.68 of the
    return (0.07-0.35 without), and seeds 1 and 3 ended above the preset (485.6, 619.9) while
    seeds 0 and 2 held a posture from the start (73.3 at 43k, -437.6 at 50k; runs hc-cutrea-s*).
    False: the paper's n-step targets."""
    head_reset_every: int = 0
    """Learner updates between resets of the prediction heads (policy and value, and the Q
    head where there is one) to freshly initialised weights, their Adam moments cleared; the
    representation and the dynamics keep theirs, the replay keeps its rows. Periodic resets
    against the primacy bias (Nikishin et al., ICML 2022; SR-SPR, BBF): at a high replay ratio
    the heads fit the first gait or posture play found and hold it. 0: never."""
    head_resets: int = 2
    """`head_reset_every`: resets at most (at head_reset_every, 2x, ... updates), so that the
    last one falls well before a run's end."""
    target_update_every: int = 200
    """Learner updates between refreshes of the target network that reanalysed values come
    from (EfficientZero V2 refreshes its reanalysis model every 200 steps)."""
    latent_consistency_weight: float = 0.0
    """Optional MSE between imagined latents and encoder means (0 = the paper's loss only)."""
    consistency_on: Literal["state", "mean"] = "state"
    """What that MSE pulls onto the encoder's mean at each unroll step: the imagined state's
    latent (`state`: the draw the unroll went on with, or the mean with train.unroll_latent=mean)
    or the MDN's mixture mean (`mean`, `lucid` only), the next latent the search steps to with
    search.latent=mean. The mixture NLL alone leaves that mean loose: fitted to HalfCheetah's
    transitions by the NLL the dynamics explain 0.61 of the action effect, with the mean's MSE
    beside it 0.69 at weight 10 and 0.75 at 100 (`lucidzero bench dynamics-fit --mean-weight`;
    there the MSE is over standardised states, here over the encoder's latents)."""
    augment_shift: int = 0
    """Pixels: every sample of a batch is shifted by a random whole number of pixels in
    [-s, s] along each axis, edge pixels repeated (DrQ's random shift, which EfficientZero
    uses too), the same shift for all K+1 frame stacks of its unroll, so the dynamics still
    predicts the next frame of one picture. An encoder fitted to ~100k frames learns their
    exact pixels otherwise. 0: off; ignored for state observations."""
    value_scale: float = 1.0
    """Values and rewards are divided by this before the Huber loss, to keep it in its quadratic part
    (model.value_head=scalar; the twohot head ignores it)."""
    seed: int = 0
    """Seed of torch and numpy in the learner."""
    init_seed: int = -1
    """The network's initial weights drawn as with train.seed = init_seed; everything else
    (replay draws, the loss's noise, play and its environments) follows train.seed as before.
    -1 (default): train.seed's own. A diagnostic: which part of a seed decides a run's course."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """Precision of the learner's convolutions (VAE encoder and decoder; the rest of the update
    stays fp32): `bf16` autocast, `fp32`, or `auto`: bf16 on CUDA and on CPUs with native bf16
    (AVX512-BF16 / AMX), fp32 elsewhere. The loss terms match the fp32 path to about 1e-2
    relative (tests/test_fast_update.py); `lucidzero bench learner` measures the gain."""
    channels_last: bool = True
    """Pixels: the learner's convolutions use the NHWC memory layout (oneDNN's fast path on CPU,
    tensor cores on CUDA). Exact: the same numbers in another layout."""


@dataclass(frozen=True)
class ActorConfig:
    num_envs: int = 8
    """Environments stepped together by one actor process; their trees are searched together."""
    segment_length: int = 200
    """Transitions per trajectory segment sent to the replay (an episode is up to 1000 steps)."""
    window_segments: int = 0
    """Segments sent but not yet acked by the replay, at most (then the actor stops stepping:
    the backpressure); 0: 2 per environment, at least 4. Kept small: segments the replay's rate
    limiter holds are stale by the time they are stored (docs/DESIGN.md Sec. 2)."""
    window_mb: float = 64.0
    """Unacked segment bytes at most, in MiB (a single larger segment still goes alone)."""
    ack_timeout_s: float = 10.0
    """Resend a segment not acked after this long (doubling with each resend, up to 8x)."""


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 4
    """Test episodes per evaluation (played greedily: no noise, temperature 0)."""
    every_updates: int = 1000
    """Evaluate after this many learner updates."""
    prior_episodes: int = 0
    """Episodes of each evaluation also played with no search: every move the policy head's
    most probable action (actor.self_play mode `prior`). Their mean is eval.csv's
    `prior_return_mean` beside the search's `return_mean`, so the curves show what the search
    adds over the policy it starts from. Costs their env steps and one network call per move.
    0: not played (the column is empty)."""
    every_seconds: float = 0.0
    """Also evaluate when this much wall time passed since the last evaluation (0 = off)."""
    video_steps: int = 0
    """0 = off. N > 0: after each evaluation, one more greedy episode of at most N steps is
    drawn as `lucidzero play` draws it and added to TensorBoard as `eval/video` (an animated
    GIF, what SummaryWriter.add_video writes), by inline training and by the evaluator role.
    Off by default: it costs its episode's search plus ~the drawing (README, Watching it play)."""


@dataclass(frozen=True)
class ReplayConfig:
    """The replay's rate limiter and sampling, and how far ahead the distributed learner asks
    (replay/limiter.py, docs/DESIGN.md Sec. 4). -1 means "derived from train.*", as said."""

    samples_per_insert: float = -1.0
    """Unrolls sampled per transition inserted (Reverb's SampleToInsertRatio): the replay ratio
    the limiter holds. -1: train.batch_size x train.updates_per_env_step; 0: no ratio (only
    `min_size` applies: benches and tests)."""
    min_size: int = -1
    """Transitions held before sampling starts (at most the capacity); -1:
    train.bootstrap_samples."""
    error_buffer: float = -1.0
    """Slack of the limiter's window in samples; -1: one actor segment at the ratio plus two
    batches (the window must hold one insert and one batch, or both sides wait)."""
    prioritized: bool = False
    """Prioritized replay (Schaul et al. 2016; MuZero App. G): rows sampled with probability
    p_i^alpha / sum_k p_k^alpha, p_i the |value error| the learner last sent for the row (new
    rows: the largest priority seen), each unroll's loss weighted by (N P(i))^-beta / max over the
    batch. Distributed runs only: `train --inline` refuses it. False: uniform sampling."""
    priority_alpha: float = 1.0
    """alpha, the priority exponent (MuZero: 1; 0 is uniform)."""
    priority_beta: float = 1.0
    """beta, the importance-sampling exponent (MuZero: 1, the full correction; not annealed)."""
    prefetch: int = 4
    """Batches the distributed learner keeps requested ahead (its prefetch thread): more hides
    the round trip, and adds to the policy lag."""


@dataclass(frozen=True)
class RunConfig:
    preset: str = "inverted-pendulum"
    """Name of the preset this config started from."""
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    max_env_steps: int = 0
    """Stop training after this many environment transitions (0 = no limit)."""
    max_wall_seconds: float = 0.0
    """Stop training after this much wall time of the learner (0 = no limit)."""
    checkpoint_every_updates: int = 2000
    """Write a checkpoint after this many learner updates."""
    keep_checkpoints: int = 3
    """Checkpoints kept in the run directory (oldest deleted)."""
    torch_threads: int = 1
    """torch intra-op threads per process (several processes share 2 cores)."""
    device: str = "auto"
    """Where the learner trains and actors and the evaluator run their networks: `auto` (CUDA if
    torch sees a device, else the CPU), `cpu`, `cuda` or `cuda:N` (refused where there is no CUDA
    device). Checkpoints and published weights are device-free: they load anywhere."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, indent=2)

    def config_hash(self) -> str:
        """sha256 (first 16 hex digits) of the canonical JSON of the whole config."""
        canon = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()[:16]

    def write(self, run_dir: str | Path) -> Path:
        """Write `config.json` (resolved config plus its hash) into run_dir; return its path."""
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        path = run_dir / "config.json"
        body = {"config_hash": self.config_hash(), "config": self.to_dict()}
        # not durable: written once before the run starts; every process rereads it
        atomic_write_text(path, json.dumps(body, sort_keys=True, indent=2) + "\n",
                          durable=False)
        return path


# ----------------------------------------------------------------------------------------------
# Presets
# ----------------------------------------------------------------------------------------------

_PAPER_TRAIN = TrainConfig()  # the defaults above are the paper's values


def _preset_hopper_paper() -> RunConfig:
    # The paper's own setting (Sec. IV), kept to reproduce its flat curve: 4 bins per actuator
    # (4^3 = 64 joint actions), Adam 1e-4, discount 0.999, the scalar value head.
    return RunConfig(
        preset="hopper-paper",
        env=EnvConfig(env_id="Hopper-v5", obs_mode="pixels", bins=4),
        train=_PAPER_TRAIN,
    )


def _pixel_locomotion(name: str, state: RunConfig) -> RunConfig:
    # The paper's pixel task with what the state runs and the InvertedPendulum pixel runs showed:
    # the state preset's learning settings, 64x64 frames two per stack with the decoder
    # rebuilding both (the latent must hold velocities), 2000 pretraining updates of the VAE and
    # dynamics on the bootstrap data. l_h (reconstruction and KL) weighted 0.01: summed over
    # 24576 pixel values the reconstruction is ~700 against ~2 for the value and policy terms,
    # so at weight 1 the encoder serves the picture only. At weight 0.01, with the unroll from
    # a latent sample as on state, three Hopper runs got out of falling over at once (the
    # preset: 128.6 at 100k env steps) where the three weight-1 runs did not (3.1-3.9;
    # docs/results/pixels.md). The replay ratio stays 0.25 updates per transition: Hopper's state ratio
    # of 1 was no better on pixels (run pxd-hopper-r1, distributed: 48 at 25k env steps where
    # the preset had 98), and at the 14-16 updates/s the learner then made (a pixel update is
    # ~45 ms on a free core, `lucidzero bench learner`) 100k env steps do not fit in 2 hours.
    # The search keeps the paper's sampled latents: the state preset's mixture mean
    # (halfcheetah-state) has not been measured from pixels.
    return replace(
        state, preset=name,
        env=replace(state.env, obs_mode="pixels", image_size=64, frame_stack=2),
        search=replace(state.search, latent="sample"),
        model=replace(state.model, decode_stack=True, normalize_state=False, state_symlog=False),
        train=replace(state.train, pretrain_steps=2000, root_latent="sample",
                      recon_loss_weight=0.01, kl_weight=state.train.kl_weight * 0.01,
                      updates_per_env_step=0.25),
        # no no-search episodes: from pixels their rendering would double each evaluation's cost
        eval=replace(state.eval, every_updates=1000, prior_episodes=0))


def _preset_hopper() -> RunConfig:
    # The state preset's discount of 0.997 from pixels fell at once at every evaluation to
    # 18.8k (4.4; run px-hop-g997-s0) where 0.99 had 49 at 15k and 103 at 19k: the pixel
    # preset keeps 0.99.
    state = _stored_targets(_preset_hopper_state())
    return _pixel_locomotion("hopper", replace(state, train=replace(state.train, discount=0.99)))


def _preset_halfcheetah() -> RunConfig:
    # From the state preset's model and search, not its batch 256 and quiet play: a pixel
    # update at batch 256 (~8x the ~45 ms of one at 32) does not fit 100k env steps in 2 hours,
    # and quiet play has not been measured from pixels.
    return _pixel_locomotion("halfcheetah", _halfcheetah_state_base())


def _preset_humanoid() -> RunConfig:
    # From the state preset's model and search, not its action repeat and 5 bins: neither has
    # been measured from pixels.
    return _pixel_locomotion("humanoid", _stored_targets(_humanoid_state_base()))


def _stored_targets(cfg: RunConfig) -> RunConfig:
    # A pixel preset does not take its state preset's reanalysis (TrainConfig's defaults kept):
    # unmeasured from pixels, where every reanalysed sample costs an encoder pass over a frame
    # stack.
    return replace(cfg, train=replace(cfg.train,
                                      reanalyse_fraction=TrainConfig.reanalyse_fraction,
                                      target_update_every=TrainConfig.target_update_every))


_HOPPER = EnvConfig(env_id="Hopper-v5", bins=4)  # 4^3 = 64 joint actions
_HALFCHEETAH = EnvConfig(env_id="HalfCheetah-v5", bins=4)  # 4^6 = 4096, factorized policy head
# 17 actuators: no grid can be enumerated (3^17 joint actions), so Humanoid searches a sampled
# grid of bins per actuator (Sampled MuZero; the int64 action index takes up to 13 bins;
# humanoid-state takes 5).
# Run hum-sampled reached 367 at 43k env steps where the 64-action K-means codebook (paper
# Sec. V; env.action_mode=codebook, model.policy_head=joint) stayed at 205, what standing still
# scores (docs/results/humanoid.md); the preset's Gumbel root over sampled actions, 440.5.
_HUMANOID = EnvConfig(env_id="Humanoid-v5", action_mode="sampled", bins=3)


def _state_locomotion(name: str, env: EnvConfig) -> RunConfig:
    # State observations on a 2-core CPU, 100k env steps in under 2 hours. What the runs in
    # docs/results/hopper.md showed: a two-hot value/reward head in symlog space (run hs-b
    # reached 977 on Hopper at 12k env steps where the same config with a scalar value head,
    # run hs-a, stayed at ~188), discount 0.99 (the healthy reward then is worth ~100), 5-step
    # value targets, lr 1e-3, the light model, and a factorized per-actuator policy head.
    return RunConfig(
        preset=name,
        env=replace(env, obs_mode="state"),
        model=ModelConfig(latent_dim=32, rnn_hidden=128, head_hidden=128, mixtures=3,
                          state_hidden=128, action_embed=16, policy_head="factorized",
                          value_head="twohot"),
        search=SearchConfig(simulations=20),
        train=TrainConfig(lr=1e-3, discount=0.99, td_steps=5, kl_weight=0.1,
                          pretrain_steps=300, updates_per_env_step=0.25),
        # the evaluation's 4 episodes also played with no search (eval.prior_episodes): a
        # forward pass per move, so the curves show what the search adds at ~the env steps' cost
        eval=EvalConfig(episodes=4, every_updates=1000, prior_episodes=4),
        max_env_steps=100_000,
        max_wall_seconds=7200.0,
    )


def _preset_hopper_state() -> RunConfig:
    # One update per transition instead of 0.25 (batch 32: 32 samples per transition, what
    # Sampled EfficientZero's batch 256 at 0.125 gives), evaluations every 4000 updates (every
    # 4000 env steps, as before). Seeds 0, 1, 2: 0.25 learned to balance with seed 0 only
    # (1025.6, 38, 148); 1.0 with seeds 0 and 1 (docs/results/hopper.md); seed 2 stays at
    # ~195 either way.
    # Discount 0.997 instead of 0.99: at 0.99 a dive forward at ~2 reward a step that falls
    # after ~85 steps is worth 114 from the start, balancing for the 1000 steps at 1 a step
    # 100, so the discounted objective prefers the fall; at 0.997, 150 against 316. On the
    # third host (AMD EPYC with AVX512-BF16), where seed 0 fell at 0.99 (190.3 at 20k), it
    # balanced from the first evaluation at 0.997 (1018 at 7k, 1016-1026 to 27k; run
    # hop-g997-s0), as with an action repeat of 2 as well (hop-ar2g997-s0); seeds 1 and 2
    # still fall (~168 and ~50; docs/results/hopper.md).
    # Every value target reanalysed from a target network refreshed every 50 updates
    # (train.reanalyse_fraction=1, train.target_update_every=50; the default refresh is 200):
    # without it a target bootstraps from the root value stored when its row was played, and
    # the value head sat at 0.19 of the real discounted return on the preset's seed 0 at 100k.
    # Seeds 0 / 1 / 2 on the third host (runs hopR-s*): 1000.7 / 1012.8 / 295.1 at 100k (seeds
    # 0 and 1 balance, seed 2 hops forward and falls after ~180 steps), where the preset without
    # it had 45.8 at 100k / 151.0 at 71k / 61.2 at 71k. On the last checkpoints the value came
    # to 0.80 (seed 0) and 0.63-0.74 (seed 2) of the real discounted return. Seed 3 falls at
    # once with it as without it (docs/results/hopper.md). Those figures were measured by the
    # faulty inline evaluation (README, "A fault in the inline evaluations"); the same training
    # evaluated with the fix (runs hopF-s*): 1003.3 / 1011.4 / 351.7 for seeds 0 / 1 / 2.
    # The pUCT root stays: with the fix, the Gumbel root (search.root=gumbel; runs hopG-s*)
    # balanced seed 3 (860.6 at 100k, where this preset falls after ~87 steps: 170.1) but
    # not seeds 2 and 4, and lost seeds 0 and 1 (270.2 and 186.1 at 35k against 1007.1).
    cfg = _state_locomotion("hopper-state", _HOPPER)
    return replace(cfg, train=replace(cfg.train, updates_per_env_step=1.0, discount=0.997,
                                      reanalyse_fraction=1.0, target_update_every=50),
                   eval=replace(cfg.eval, every_updates=4000))


def _preset_halfcheetah_state() -> RunConfig:
    # Action repeat 2 (each decision held for two simulator steps; 0.5 updates per decision and
    # 1500 bootstrap decisions keep the updates and the random steps per env step as before)
    # on batch 256 with quiet training play (no root noise, the move drawn from visits^(1/0.25),
    # each actuator's bin redrawn with probability 0.05). Seeds 0-4 (runs hc-ar2q-s*, third
    # host: AMD EPYC with AVX512-BF16) gave 2077.8, 265.5, 461.9, 481.3 and 381.3 at 100k
    # (mean 733.6), 36-43 min each with one other run on the cores; without the repeat the same
    # seeds gave 1054.8, 1449.7, -508.2 (16k), 412.8 (40k) and -434.5 (40k), seeds 2 and 4
    # pinned in one crouched posture, 67-69 min to 100k (runs hc-bsq-s*, second host: AMD EPYC
    # with AVX2 only). Neither batch 256 nor quiet play alone did as well as the two together
    # (docs/results/halfcheetah.md). Those figures were measured by the faulty inline
    # evaluation (README, "A fault in the inline evaluations"); with the fix seeds 0-4:
    # 2094.2, 646.6, 760.9, 287.8, 933.3 (hcF-s*; seed 3 resumed from 33.6k).
    cfg = _halfcheetah_state_base()
    return replace(cfg, env=replace(cfg.env, action_repeat=2),
                   train=replace(cfg.train, batch_size=256, updates_per_env_step=0.5,
                                 bootstrap_samples=1500),
                   search=replace(cfg.search, exploration_fraction=0.0, temperature=0.25,
                                  actuator_epsilon=0.05))


def _halfcheetah_state_base() -> RunConfig:
    # State components standardised (model.normalize_state): run hc-norm doubled what the
    # preset reached in raw units (537.6 at 100k; docs/results/halfcheetah.md). A replay ratio
    # of 1 changed nothing in raw units (540 at 35k) and costs twice the wall time.
    # The search's dynamics at their mixture mean (search.latent=mean): seeds 0, 1, 2 gave
    # 409, 622 and -392 at 40k env steps where the sampled latents gave 177 and -161 (seeds 0
    # and 1, runs hc-mean-s* against hc-base*; docs/results/halfcheetah.md).
    cfg = _state_locomotion("halfcheetah-state", _HALFCHEETAH)
    return replace(cfg, model=replace(cfg.model, normalize_state=True),
                   search=replace(cfg.search, latent="mean"))


def _preset_humanoid_state() -> RunConfig:
    # Its December 23 form: each decision held for three simulator steps (env.action_repeat=3,
    # 0.75 updates per decision and 1000 bootstrap decisions: 25k updates and 3000 random steps
    # per 100k env steps as before), training play with no Gumbel noise at the root (it plays
    # the searched best candidate, as evaluations do) and an improved-policy target three times
    # as sharp (search.gumbel_c_scale=0.3). Seeds 6-23 on the second host's kind (runs
    # hum-nogcs3-s*): mean 392.0 against 370.0 for the form below on the same seeds (+22.0,
    # paired SE ~17; runs hum-ar2b5-s*, hum-new-s10, hum-pre-s16..s23; docs/results/humanoid.md);
    # on seeds 16-23, run after the choice, 381.8 against 369.9 (+12.0, SE ~26): level on the
    # return. The policy's mode alone (no search) rose on 7 of those 8 seeds, 353.8 against
    # 264.5, and a run takes ~10% less wall time (13-18 min against 13-20, two at once).
    # Since December 24, l_h (reconstruction and KL) weighted 0.1 of the base's: the latent of
    # 32 numbers is shaped less by rebuilding the 348 symlog'd inputs and more by the dynamics,
    # reward, value and policy terms (as the pixel presets weight it at 0.01). Seeds 16-23
    # (runs hum-lh01-s*, by a rule written as they started): 437.3 against 381.8 for the form
    # without it on the same seeds (+55.4, paired SE ~26.5; seven of eight up); seeds 26-31
    # 431.2 against 357.9; over the fourteen 434.7 against 371.6 (+63.1, SE ~20.7), ten seeds
    # at 400 or more (docs/results/humanoid.md).
    cfg = _preset_humanoid_state_ar2()
    return replace(cfg, env=replace(cfg.env, action_repeat=3),
                   search=replace(cfg.search, gumbel_noise=False, gumbel_c_scale=0.3),
                   train=replace(cfg.train, updates_per_env_step=0.75, bootstrap_samples=1000,
                                 recon_loss_weight=0.1, kl_weight=0.01))


def _preset_humanoid_state_ar2() -> RunConfig:
    # Each decision held for two simulator steps (env.action_repeat=2; 0.5 updates per decision
    # and 1500 bootstrap decisions keep the updates and the random steps per env step) over 5
    # bins per actuator (-0.4 / -0.2 / 0 / 0.2 / 0.4; 5^17 joint actions), where the base has
    # 3 bins and no repeat. Seeds 4-9 on the second host (AMD EPYC with AVX2 only; runs
    # hum-ar2b5-s*): 390.6 / 367.6 / 443.5 / 375.5 / 334.7 / 291.1 at 100k (mean 367.2), where the
    # base had 210.8 / 272.3 / 286.8 / 283.5 / 351.5 / 324.5 (288.2; runs hum-pre2-s*), 5 bins alone
    # 309.9 and the repeat alone 314.0 (docs/results/humanoid.md): four seeds up by 92-180, two
    # down by 17 and 33. 15-16 min each, two at once.
    cfg = _humanoid_state_base()
    return replace(cfg, env=replace(cfg.env, action_repeat=2, bins=5),
                   train=replace(cfg.train, updates_per_env_step=0.5, bootstrap_samples=1500))


def _humanoid_state_base() -> RunConfig:
    # A Gumbel root over 16 distinct sampled actions, one of them the policy's mode (run hum-gs:
    # 440.5 at 99k env steps; pUCT over 16 sampled per node, run hum-sampled: 317.2). Measured
    # with q_hat normalised over the whole tree's range, which the preset keeps until a run
    # with the root's range (mctx, the default) has measured it.
    # Symlog'd state inputs (model.state_symlog): Humanoid's contact forces reach +-4300 in
    # raw units, and the reconstruction loss was theirs. Seeds 0, 1, 2 on one host gave
    # 198.8 (at 55k), 179.1 and 298.1 where raw units gave 301.1, 80.5 and 76.2 (runs
    # hum-sl-s* against hum-preset-s*; docs/results/humanoid.md): a lower best seed, but no
    # seed falling within ~16 steps as two of three did in raw units.
    # Every value target reanalysed from a target network refreshed every 50 updates, as in
    # hopper-state (train.reanalyse_fraction=1, train.target_update_every=50). Seeds 0-4 on the
    # third host (AMD EPYC with AVX512-BF16; runs hum-rea50-s*): 437.4 / 310.1 / 433.4 / 322.3 /
    # 238.6 at 100k (mean 348.4), 28-39 min each with 2-3 runs on the cores, where without it
    # seeds 0 / 1 / 2 had 209.9 / 193.6 / 305.3 there (runs hum-pre-s*; 198.8 / 179.1 / 298.1 on
    # the second host): seeds 0 and 1 stood still.
    # On seed 0's last checkpoint the value came to 0.85-0.87 of the real discounted return
    # (docs/results/humanoid.md).
    cfg = _state_locomotion("humanoid-state", _HUMANOID)
    cfg = replace(cfg, model=replace(cfg.model, state_symlog=True),
                  train=replace(cfg.train, reanalyse_fraction=1.0, target_update_every=50))
    return replace(cfg, search=replace(cfg.search, root="gumbel", sampled_actions=16,
                                       gumbel_considered=16, sampled_mode_first=True,
                                       gumbel_q_range="tree"))


def _preset_inverted_pendulum() -> RunConfig:
    # The learning check: a random policy scores 5.5, the maximum is 1000. State observations;
    # `inverted-pendulum-pixels` is the pixel check.
    return RunConfig(
        preset="inverted-pendulum",
        env=EnvConfig(env_id="InvertedPendulum-v5", obs_mode="state", bins=5, frame_stack=2),
        model=ModelConfig(latent_dim=16, rnn_hidden=64, head_hidden=64, mixtures=3,
                          channels=(16, 32, 32, 64), state_hidden=64, action_embed=8),
        search=SearchConfig(simulations=20, temperature=0.9),
        train=TrainConfig(lr=1e-3, discount=0.97, td_steps=10, replay_capacity=100_000,
                          bootstrap_samples=3000, pretrain_steps=300, updates_per_env_step=0.25,
                          value_scale=10.0, kl_weight=0.1),
        actor=ActorConfig(num_envs=8, segment_length=200),
        eval=EvalConfig(episodes=4, every_updates=500),
        max_wall_seconds=3600.0,
        checkpoint_every_updates=1000,
    )


def _preset_inverted_pendulum_pixels() -> RunConfig:
    # The pixel learning check: the same task and model from 64x64 frames, two per stack (the
    # pole's angular velocity is the difference of their poses), the decoder rebuilding both
    # frames so the latent holds both poses. On random play the latent's velocity content (R^2 of
    # a linear probe) grows from 0.45 to 0.86 between 2000 and 3000 pretraining updates, hence
    # the longer bootstrap. The unroll starts from the encoder mean, as the search does: the
    # measured run (docs/results/inverted-pendulum.md) used it; its share of the result was not isolated
    # from the camera's (envs.py, InvertedPendulum), which was the change that made it learn.
    # The reconstruction term weighs 0.01 (as in the Hopper pixel preset), so the latent is
    # shaped more by the dynamics, reward and value losses than by the frames' pixels: with the
    # ruler (envs.py), seeds 0 / 1 had 195.7 / 239.5 at the 60-minute limit (runs
    # ipx-rw001f-s*, two at once on the second host's kind), where weight 1 had 85.8 on seed 0
    # (ipx-ruler-s0) and weight 0.1 69.4 at 30 minutes (ipx-rw01-s0). Seeds 2 / 3 at this
    # preset: 205.1 / 195.8 (ipxp-s*); the four seeds' mean 209.0. Its episodes still end with
    # the cart at the rail's stops, later than before. Those figures were measured by the faulty
    # inline evaluation (README, "A fault in the inline evaluations"); with the fix seed 0 reached
    # 1000 at 45.6k env steps and 664.8 on the mean of the last three at the 60-minute limit
    # (run ipxF-s0).
    cfg = _preset_inverted_pendulum()
    return dataclasses.replace(
        cfg, preset="inverted-pendulum-pixels",
        env=dataclasses.replace(cfg.env, obs_mode="pixels", frame_stack=2),
        model=dataclasses.replace(cfg.model, decode_stack=True),
        train=dataclasses.replace(cfg.train, pretrain_steps=2000, root_latent="mean",
                                  recon_loss_weight=0.01))


def _preset_smoke() -> RunConfig:
    # Tiny everything, for tests: a few hundred steps in seconds on one core.
    return RunConfig(
        preset="smoke",
        env=EnvConfig(env_id="InvertedPendulum-v5", obs_mode="pixels", image_size=32,
                      frame_stack=2, bins=3, max_episode_steps=50),
        model=ModelConfig(latent_dim=8, channels=(8, 8, 16, 16), state_hidden=32, rnn_hidden=32,
                          mixtures=2, head_hidden=32, action_embed=4),
        search=SearchConfig(simulations=4, max_depth=5),
        train=TrainConfig(lr=1e-3, batch_size=8, discount=0.97, unroll_steps=3, td_steps=3,
                          replay_capacity=2000, bootstrap_samples=64, pretrain_steps=5,
                          training_steps=200, updates_per_env_step=0.5),
        actor=ActorConfig(num_envs=2, segment_length=20),
        eval=EvalConfig(episodes=1, every_updates=100),
        checkpoint_every_updates=100,
    )


PRESETS: dict[str, typing.Callable[[], RunConfig]] = {
    "hopper": _preset_hopper,
    "halfcheetah": _preset_halfcheetah,
    "humanoid": _preset_humanoid,
    "hopper-paper": _preset_hopper_paper,
    "hopper-state": _preset_hopper_state,
    "halfcheetah-state": _preset_halfcheetah_state,
    "humanoid-state": _preset_humanoid_state,
    "inverted-pendulum": _preset_inverted_pendulum,
    "inverted-pendulum-pixels": _preset_inverted_pendulum_pixels,
    "smoke": _preset_smoke,
}


def preset(name: str) -> RunConfig:
    """The preset `name`; ConfigError listing the known presets otherwise."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; known presets: {', '.join(sorted(PRESETS))}")
    return validate(PRESETS[name]())


# ----------------------------------------------------------------------------------------------
# Overrides
# ----------------------------------------------------------------------------------------------

_SECTIONS = {"env", "model", "search", "train", "actor", "eval", "replay"}


def _coerce(path: str, hint: Any, value: Any) -> Any:
    """Convert `value` (from TOML or a command-line string) to the field's declared type."""
    origin = typing.get_origin(hint)
    if origin is Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise ConfigError(f"{path}: {value!r} is not one of {', '.join(map(repr, allowed))}")
        return value
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
        try:
            return tuple(int(v) for v in value)
        except (TypeError, ValueError):
            raise ConfigError(f"{path}: expected a list of integers, got {value!r}") from None
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{path}: expected true or false, got {value!r}")
    if hint in (int, float, str):
        if hint is str:
            return str(value)
        try:
            if hint is int:
                if isinstance(value, float) and not value.is_integer():
                    raise ValueError
                return int(float(value)) if isinstance(value, str) else int(value)
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{path}: expected {hint.__name__}, got {value!r}") from None
    raise ConfigError(f"{path}: unsupported field type {hint!r}")


def apply_overrides(cfg: RunConfig, overrides: dict[str, Any]) -> RunConfig:
    """Return a copy of cfg with dotted `section.field` (or top-level `field`) keys replaced."""
    top_hints = typing.get_type_hints(RunConfig)
    top_changes: dict[str, Any] = {}
    section_changes: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        parts = key.split(".")
        if len(parts) == 1:
            name = parts[0]
            if name in _SECTIONS or name not in top_hints:
                raise ConfigError(f"unknown config field {key!r}; top-level fields: "
                                  f"{', '.join(sorted(set(top_hints) - _SECTIONS))}")
            top_changes[name] = _coerce(key, top_hints[name], value)
        elif len(parts) == 2 and parts[0] in _SECTIONS:
            section_changes.setdefault(parts[0], {})[parts[1]] = value
        else:
            raise ConfigError(f"unknown config field {key!r}; sections: {', '.join(sorted(_SECTIONS))}")
    for section, changes in section_changes.items():
        current = getattr(cfg, section)
        hints = typing.get_type_hints(type(current))
        coerced = {}
        for name, value in changes.items():
            if name not in hints:
                raise ConfigError(f"unknown config field '{section}.{name}'; fields of {section}: "
                                  f"{', '.join(sorted(hints))}")
            coerced[name] = _coerce(f"{section}.{name}", hints[name], value)
        top_changes[section] = replace(current, **coerced)
    return validate(replace(cfg, **top_changes))


def flatten_toml(data: dict[str, Any]) -> dict[str, Any]:
    """TOML tables `[train] lr = 3e-4` become dotted keys `train.lr`."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                if isinstance(v, dict):
                    raise ConfigError(f"config file: table [{key}.{sub}] is nested too deep")
                out[f"{key}.{sub}"] = v
        else:
            out[key] = value
    return out


def parse_set_args(pairs: list[str]) -> dict[str, str]:
    """`["train.lr=3e-4", ...]` -> {"train.lr": "3e-4"}; ConfigError for a pair without '='."""
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise ConfigError(f"--set {pair!r}: expected section.field=value")
        key, value = pair.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def load_config(preset_name: str, config_file: str | None = None,
                sets: list[str] | None = None) -> RunConfig:
    """Preset, then the TOML file's values, then `--set` pairs; validated."""
    cfg = preset(preset_name)
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"config file {config_file!r} does not exist")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {config_file!r} is not valid TOML: {e}") from None
        data.pop("preset", None)
        cfg = apply_overrides(cfg, flatten_toml(data))
    if sets:
        cfg = apply_overrides(cfg, parse_set_args(sets))
    return cfg


def config_from_dict(data: dict[str, Any]) -> RunConfig:
    """Rebuild a RunConfig from `to_dict()` output (as stored in config.json / checkpoints)."""
    kwargs: dict[str, Any] = {}
    hints = typing.get_type_hints(RunConfig)
    for name, value in data.items():
        if name in _SECTIONS:
            cls = hints[name]
            sub_hints = typing.get_type_hints(cls)
            unknown = set(value) - set(sub_hints)
            if unknown:
                raise ConfigError(f"stored config has unknown fields in {name}: {sorted(unknown)}")
            kwargs[name] = cls(**{k: _coerce(f"{name}.{k}", sub_hints[k], v) for k, v in value.items()})
        elif name in hints:
            kwargs[name] = _coerce(name, hints[name], value)
        else:
            raise ConfigError(f"stored config has unknown field {name!r}")
    return validate(RunConfig(**kwargs))


def validate(cfg: RunConfig) -> RunConfig:
    """Range checks that need no environment. Env-dependent checks live in shared.envs."""
    def need(cond: bool, msg: str) -> None:
        if not cond:
            raise ConfigError(msg)

    e, m, s, t, a = cfg.env, cfg.model, cfg.search, cfg.train, cfg.actor
    need(e.image_size in (32, 64, 96, 128), f"env.image_size: {e.image_size} is not one of 32, 64, 96, 128")
    need(1 <= e.frame_stack <= 8, f"env.frame_stack: {e.frame_stack} must be in 1..8")
    need(e.bins >= 2, f"env.bins: {e.bins} must be at least 2")
    need(e.max_joint_actions >= 2, "env.max_joint_actions must be at least 2")
    need(e.max_episode_steps >= 1, "env.max_episode_steps must be positive")
    need(e.action_repeat >= 1, "env.action_repeat must be positive")
    need(e.codebook_size >= 2, f"env.codebook_size: {e.codebook_size} must be at least 2")
    need(len(m.channels) == 4 and all(c > 0 for c in m.channels),
         f"model.channels: {m.channels} must be 4 positive integers")
    need(m.latent_dim >= 1 and m.mixtures >= 1 and m.rnn_hidden >= 1, "model sizes must be positive")
    need(m.dynamics_hidden >= 0 and m.dynamics_layers >= 1,
         f"model.dynamics_hidden must be >= 0 and model.dynamics_layers >= 1 (got "
         f"{m.dynamics_hidden}, {m.dynamics_layers})")
    need(m.support_bins >= 3, f"model.support_bins: {m.support_bins} must be at least 3")
    need(m.support_limit > 0, f"model.support_limit: {m.support_limit} must be positive")
    need(s.simulations >= 1, f"search.simulations: {s.simulations} must be at least 1")
    need(s.max_depth >= 1, "search.max_depth must be at least 1")
    need(s.temperature >= 0, "search.temperature must be >= 0")
    need(0 <= s.exploration_fraction <= 1, "search.exploration_fraction must be in [0, 1]")
    need(0 <= s.actuator_epsilon <= 1,
         f"search.actuator_epsilon: {s.actuator_epsilon} must be in [0, 1]")
    need(s.colored_noise_scale >= 0,
         f"search.colored_noise_scale: {s.colored_noise_scale} must be >= 0")
    need(0 <= s.colored_noise_beta <= 3,
         f"search.colored_noise_beta: {s.colored_noise_beta} must be in [0, 3]")
    need(s.colored_noise_scale == 0 or e.action_mode != "codebook",
         "search.colored_noise_scale needs a grid action set (env.action_mode grid or sampled): "
         "a codebook action has no per-actuator bins to move")
    need(s.root in ("puct", "gumbel"), f"search.root: {s.root!r} is not 'puct' or 'gumbel'")
    need(s.gumbel_considered >= 1,
         f"search.gumbel_considered: {s.gumbel_considered} must be at least 1")
    need(s.gumbel_c_visit >= 0, f"search.gumbel_c_visit: {s.gumbel_c_visit} must be >= 0")
    need(s.gumbel_q_range in ("root", "tree"),
         f"search.gumbel_q_range: {s.gumbel_q_range!r} is not 'root' or 'tree'")
    need(s.gumbel_c_scale >= 0, f"search.gumbel_c_scale: {s.gumbel_c_scale} must be >= 0")
    need(s.gumbel_target in ("improved", "best"),
         f"search.gumbel_target: {s.gumbel_target!r} is not 'improved' or 'best'")
    need(0 <= s.widened_actions <= min(s.gumbel_considered, s.sampled_actions),
         f"search.widened_actions: {s.widened_actions} must be in [0, min(gumbel_considered, "
         f"sampled_actions)]: they are part of a sampled Gumbel root's candidates")
    need(s.widen_temperature > 0,
         f"search.widen_temperature: {s.widen_temperature} must be > 0")
    need(s.widened_actions == 0 or (s.root == "gumbel" and e.action_mode == "sampled"),
         "search.widened_actions needs a Gumbel root over a sampled grid (search.root=gumbel, "
         "env.action_mode=sampled): other roots do not draw their candidates")
    need(t.unroll_latent in ("sample", "mean"),
         f"train.unroll_latent: {t.unroll_latent!r} is not 'sample' or 'mean'")
    need(s.latent in ("sample", "mean"), f"search.latent: {s.latent!r} is not 'sample' or 'mean'")
    need(s.root_lookahead >= 0, f"search.root_lookahead: {s.root_lookahead} must be >= 0")
    need(0 <= s.lookahead_weight <= 1,
         f"search.lookahead_weight: {s.lookahead_weight} must be in [0, 1]")
    need(s.lookahead_scale >= 0, f"search.lookahead_scale: {s.lookahead_scale} must be >= 0")
    need(s.lookahead_source in ("model", "q"),
         f"search.lookahead_source: {s.lookahead_source!r} is not 'model' or 'q'")
    need(s.lookahead_source != "q" or m.q_head,
         "search.lookahead_source=q needs model.q_head=true: it scores actions with the Q head")
    need(s.root_lookahead == 0 or e.action_mode != "sampled",
         "search.root_lookahead needs an enumerated action set (env.action_mode grid or "
         "codebook): a sampled grid has no per-action root prior to mix into")
    need(s.sampled_actions >= 1,
         f"search.sampled_actions: {s.sampled_actions} must be at least 1")
    need(s.sampled_rule in ("sample", "top"),
         f"search.sampled_rule: {s.sampled_rule!r} is not 'sample' or 'top'")
    if e.action_mode == "sampled":
        need(m.policy_head == "factorized",
             f"env.action_mode=sampled samples joint actions from one softmax per actuator: it "
             f"needs model.policy_head=factorized (got {m.policy_head!r})")
    need(t.consistency_on in ("state", "mean"),
         f"train.consistency_on: {t.consistency_on!r} is not 'state' or 'mean'")
    need(t.consistency_on == "state" or m.kind == "lucid",
         "train.consistency_on=mean needs model.kind=lucid (the muzero dynamics has no mixture)")
    need(t.latent_consistency_weight >= 0,
         f"train.latent_consistency_weight: {t.latent_consistency_weight} must be >= 0")
    need(t.init_seed >= -1, f"train.init_seed: {t.init_seed} must be -1 (train.seed's) or >= 0")
    need(t.lr > 0, "train.lr must be positive")
    need(t.batch_size >= 1, "train.batch_size must be at least 1")
    need(t.publish_every >= 1, f"train.publish_every: {t.publish_every} must be at least 1")
    need(0 <= t.reanalyse_policy_fraction <= 1,
         f"train.reanalyse_policy_fraction: {t.reanalyse_policy_fraction} must be in [0, 1]")
    need(0 <= t.reanalyse_fraction <= 1,
         f"train.reanalyse_fraction: {t.reanalyse_fraction} must be in [0, 1]")
    need(t.value_backup in ("value", "max"),
         f"train.value_backup: {t.value_backup!r} is not 'value' or 'max'")
    need(t.value_backup == "value" or t.reanalyse_fraction > 0,
         "train.value_backup=max changes reanalysed targets only: it needs "
         "train.reanalyse_fraction > 0")
    need(t.backup_actions >= 1, f"train.backup_actions: {t.backup_actions} must be at least 1")
    need(t.target_update_every >= 1, "train.target_update_every must be at least 1")
    need(t.head_reset_every >= 0, "train.head_reset_every must be 0 (off) or positive")
    need(t.head_resets >= 0, "train.head_resets must be at least 0")
    need(t.cmpo_weight >= 0, f"train.cmpo_weight: {t.cmpo_weight} must be >= 0")
    need(t.cmpo_source in ("model", "q"),
         f"train.cmpo_source: {t.cmpo_source!r} is not 'model' or 'q'")
    need(m.support_mean in ("symlog", "real"),
         f"model.support_mean: {m.support_mean!r} is not 'symlog' or 'real'")
    need(not m.q_twin or m.q_head, "model.q_twin needs model.q_head=true: it is a second Q head")
    need(1 <= t.q_td_steps <= max(1, t.unroll_steps),
         f"train.q_td_steps: {t.q_td_steps} must be in 1..train.unroll_steps "
         f"({t.unroll_steps}): the sum runs over the unroll's stored rewards")
    need(t.q_states in ("unroll", "encoded"),
         f"train.q_states: {t.q_states!r} is not 'unroll' or 'encoded'")
    need(t.actor_weight >= 0, f"train.actor_weight: {t.actor_weight} must be >= 0")
    need(t.actor_weight == 0 or m.q_head,
         "train.actor_weight needs model.q_head=true: it climbs the Q head's gradient")
    need(t.actor_weight == 0 or m.policy_head == "factorized",
         "train.actor_weight needs model.policy_head=factorized: its actions are per-actuator "
         "expectations over bins")
    need(t.cmpo_source != "q" or m.q_head,
         "train.cmpo_source=q needs model.q_head=true: it ranks actions with the Q head")
    need(t.q_target in ("return", "td_value", "td_q"),
         f"train.q_target: {t.q_target!r} is not 'return', 'td_value' or 'td_q'")
    need(t.q_target == "return" or m.q_head,
         f"train.q_target={t.q_target} needs model.q_head=true: it is the Q head's target")
    need(t.q_loss_weight >= 0, f"train.q_loss_weight: {t.q_loss_weight} must be >= 0")
    need(t.cmpo_clip > 0, f"train.cmpo_clip: {t.cmpo_clip} must be > 0")
    need(t.cmpo_base in ("prior", "uniform"),
         f"train.cmpo_base: {t.cmpo_base!r} is not 'prior' or 'uniform'")
    need(t.cmpo_weight == 0 or m.policy_head == "factorized",
         "train.cmpo_weight needs model.policy_head=factorized: its targets are per actuator")
    need(0 < t.discount <= 1, f"train.discount: {t.discount} must be in (0, 1]")
    need(t.unroll_steps >= 1, "train.unroll_steps must be at least 1")
    need(t.td_steps >= 1, "train.td_steps must be at least 1")
    need(cfg.eval.prior_episodes >= 0,
         f"eval.prior_episodes: {cfg.eval.prior_episodes} must be at least 0")
    need(t.replay_capacity >= 100, "train.replay_capacity must be at least 100")
    need(t.bootstrap_samples >= 0, "train.bootstrap_samples must be >= 0")
    need(t.value_scale > 0, "train.value_scale must be positive")
    need(t.recon_pixel_scale > 0, "train.recon_pixel_scale must be positive")
    need(0 <= t.augment_shift <= e.image_size // 4,
         f"train.augment_shift: {t.augment_shift} must be in [0, env.image_size / 4 = "
         f"{e.image_size // 4}]")
    need(cfg.eval.video_steps >= 0, f"eval.video_steps: {cfg.eval.video_steps} must be >= 0")
    need(a.num_envs >= 1, "actor.num_envs must be at least 1")
    need(a.segment_length >= 1, "actor.segment_length must be at least 1")
    need(cfg.torch_threads >= 1, "torch_threads must be at least 1")
    need(cfg.device in ("auto", "cpu", "cuda") or
         (cfg.device.startswith("cuda:") and cfg.device[5:].isdigit()),
         f"device: {cfg.device!r} is not one of 'auto', 'cpu', 'cuda', 'cuda:N'")
    _validate_runtime(cfg, need)
    return cfg


def _validate_runtime(cfg: RunConfig, need: Any) -> None:
    """The replay section and the actor's unacked window."""
    r, a = cfg.replay, cfg.actor
    need(r.samples_per_insert == -1 or r.samples_per_insert >= 0,
         f"replay.samples_per_insert: {r.samples_per_insert} must be >= 0 (or -1: derived)")
    need(r.min_size >= -1, f"replay.min_size: {r.min_size} must be >= 0 (or -1: derived)")
    need(r.error_buffer == -1 or r.error_buffer > 0,
         f"replay.error_buffer: {r.error_buffer} must be positive (or -1: derived)")
    need(r.priority_alpha >= 0, f"replay.priority_alpha: {r.priority_alpha} must be >= 0")
    need(0 <= r.priority_beta <= 1, f"replay.priority_beta: {r.priority_beta} must be in [0, 1]")
    need(r.prefetch >= 1, f"replay.prefetch: {r.prefetch} must be at least 1")
    need(a.window_segments >= 0, f"actor.window_segments: {a.window_segments} must be >= 0")
    need(a.window_mb > 0, f"actor.window_mb: {a.window_mb} must be positive")
    need(a.ack_timeout_s > 0, f"actor.ack_timeout_s: {a.ack_timeout_s} must be positive")

"""MuJoCo environments for LucidZero: the env facts (`EnvSpec`), discrete action sets, a fast
offscreen renderer with a per-task tracking camera, and frame stacking.

Facts about an environment (observation shape, actuator count and ranges, the discrete action
table) are read from the real gymnasium env by `make_spec`, never copied into the config by hand.

Discrete actions (MuZero searches over a finite set):
- `grid` (paper Sec. IV): `bins` evenly spaced values per actuator over its control range, every
  combination enumerated in `itertools.product` order, so the FIRST actuator varies SLOWEST:
  index = sum_i b_i * bins**(act_dim - 1 - i), where b_i is actuator i's bin.
- `codebook` (paper Sec. V): K-means centres of recorded actions, read from a `.npy` file
  (see `shared.codebook`).
- `sampled`: the `grid` and its index, never enumerated (no action table): the search draws joint
  actions from the factorized policy, and an index is decoded into actuator values on demand.

Rendering (docs/DESIGN.md Sec. 6): gymnasium's `render_mode="rgb_array"` path gives ~18 frames/s at
64x64 on llvmpipe; a `mujoco.Renderer` with an offscreen buffer of the frame's own size, no MSAA,
no shadows, reflections or skybox gives ~30x that. Process launchers should also set
`LP_NUM_THREADS=1` before MuJoCo is imported: llvmpipe otherwise starts one render thread per core
and several processes sharing 2 cores then fight over them (measured: 434 -> 549 frames/s).
"""

from __future__ import annotations

import functools
import os

# EGL is the headless GL backend; it must be chosen before mujoco (or gymnasium's MuJoCo envs)
# is imported. setdefault so that a caller's choice (e.g. osmesa) wins.
os.environ.setdefault("MUJOCO_GL", "egl")

import itertools  # noqa: E402
import logging  # noqa: E402
from collections import deque  # noqa: E402
from dataclasses import dataclass, replace  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from shared.codebook import kmeans  # noqa: E402
from shared.config import EnvConfig  # noqa: E402

_log = logging.getLogger("mujoco")


_warned: set[str] = set()


def _log_mujoco_warning(message: str) -> None:
    """MuJoCo's warnings go to Python logging instead of a MUJOCO_LOG.TXT in the working dir,
    each distinct one once per process at WARNING, repeats at DEBUG (HalfCheetah and Humanoid
    warn about `settotalmass` each time their XML is compiled: every env, every evaluation)."""
    text = message.strip()
    if text in _warned:
        _log.debug(text)
        return
    _warned.add(text)
    _log.warning(text)


# Only when nobody installed a handler already: a process may want its own.
if mujoco.get_mju_user_warning() is None:
    mujoco.set_mju_user_warning(_log_mujoco_warning)

__all__ = [
    "CameraView",
    "EnvError",
    "EnvSpec",
    "FrameStacker",
    "LucidEnv",
    "Ruler",
    "camera_view",
    "grid_action_table",
    "grid_index",
    "make_spec",
    "nearest_action_index",
    "registered_mujoco_ids",
]


class EnvError(ValueError):
    """An environment setting is wrong; the message names the setting and the allowed values."""


# ----------------------------------------------------------------------------------------------
# Env facts
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)  # eq=False: identity equality; fields hold numpy arrays
class EnvSpec:
    """What the rest of LucidZero needs to know about an environment, read from the env itself.

    A = number of discrete actions, D = state size, H = W = image size. The arrays are read-only.
    """

    env_id: str
    obs_mode: str  # "pixels" or "state"
    frame_shape: tuple[int, ...]  # one frame: (H, W, 3) for pixels, (D,) for state
    frame_dtype: type  # np.uint8 (pixels) or np.float32 (state)
    frame_stack: int  # frames per observation; always 1 for state
    act_dim: int  # actuators
    action_low: np.ndarray  # float32 [act_dim], the actuators' control range
    action_high: np.ndarray  # float32 [act_dim]
    action_table: np.ndarray | None  # float32 [A, act_dim]; row a is action a; None: `sampled`
    bins: int = 0  # values per actuator of a grid (`grid`, `sampled`); 0 for a codebook

    @property
    def num_actions(self) -> int:
        """A: the number of discrete actions (rows of the action table, bins**act_dim when the
        grid is not enumerated: a Python int, 4^17 for Humanoid)."""
        if self.action_table is None:
            return self.bins**self.act_dim
        return int(self.action_table.shape[0])

    @property
    def sampled(self) -> bool:
        """True when the action set is a grid that is never enumerated (`action_mode=sampled`)."""
        return self.action_table is None

    @property
    def policy_width(self) -> int:
        """Columns of a policy target the env alone decides: one per action, or for `sampled`
        one per (actuator, bin). A run's width also depends on its policy head:
        `policy_width_for`."""
        return self.act_dim * self.bins if self.sampled else self.num_actions

    def action_bins(self, index) -> np.ndarray:
        """int64 [..., act_dim]: the per-actuator bins of grid action index (first slowest)."""
        if not self.bins:
            raise EnvError("a codebook action has no per-actuator bins")
        return grid_bins(index, self.act_dim, self.bins)

    def action_values(self, index) -> np.ndarray:
        """float32 [..., act_dim]: the actuator values of discrete action index (int or array)."""
        if self.action_table is not None:
            return self.action_table[np.asarray(index, dtype=np.int64)]
        b = self.action_bins(index)
        lo, hi = self.action_low.astype(np.float64), self.action_high.astype(np.float64)
        # np.linspace's arithmetic (bin * step + low, the last bin exactly high), so an index
        # gives the values of the enumerated grid's row
        v = b * ((hi - lo) / (self.bins - 1)) + lo
        return np.where(b == self.bins - 1, hi, v).astype(np.float32)

    @property
    def stacked_shape(self) -> tuple[int, ...]:
        """Shape of one network input: channels-first (frame_stack*3, H, W) for pixels, (D,) for
        state (what `FrameStacker.stacked` returns)."""
        if self.obs_mode == "pixels":
            h, w, c = self.frame_shape
            return (self.frame_stack * c, h, w)
        return self.frame_shape


def marginal_targets(spec: EnvSpec, policy_head: str) -> bool:
    """True when a run's policy targets are per-actuator marginals, one column per (actuator,
    bin), each actuator's columns summing to 1 / act_dim: with a factorized policy head
    (model.policy_head), whose cross-entropy reads nothing else (learner.losses.policy_terms:
    sum_a pi(a) log p(a) = sum_i sum_b pi_i(b) log p_i(b)). A sampled grid needs that head; on
    an enumerated grid it makes HalfCheetah's target over 4096 joint actions 24 numbers on the
    wire, in the replay's log and ring, and in every batch."""
    return policy_head == "factorized" and spec.bins > 0


def policy_width_for(spec: EnvSpec, policy_head: str) -> int:
    """Columns of a run's policy targets (segments, the replay, batches): act_dim * bins with
    marginal targets (`marginal_targets`), else one per action."""
    return spec.act_dim * spec.bins if marginal_targets(spec, policy_head) else spec.num_actions


def registered_mujoco_ids() -> list[str]:
    """Sorted gymnasium ids whose entry point lives under `gymnasium.envs.mujoco`."""
    ids = []
    for env_id, spec in gymnasium.registry.items():
        entry = spec.entry_point
        # Entry points are "module:Class" strings or callables; both name their module.
        module = entry.split(":")[0] if isinstance(entry, str) else getattr(entry, "__module__", "")
        if module.startswith("gymnasium.envs.mujoco"):
            ids.append(env_id)
    return sorted(ids)


def _check_config(cfg: EnvConfig) -> None:
    """Range checks on the env section that need no simulator (an EnvConfig can be built
    without `shared.config.validate`, e.g. in tests)."""
    if cfg.obs_mode not in ("pixels", "state"):
        raise EnvError(f"env.obs_mode: {cfg.obs_mode!r} is not one of 'pixels', 'state'")
    if cfg.action_mode not in ("grid", "codebook", "sampled"):
        raise EnvError(f"env.action_mode: {cfg.action_mode!r} is not one of 'grid', 'codebook', "
                       f"'sampled'")
    if cfg.bins < 2:
        raise EnvError(f"env.bins: {cfg.bins} must be at least 2")
    if cfg.image_size < 8:
        raise EnvError(f"env.image_size: {cfg.image_size} must be at least 8")
    if cfg.frame_stack < 1:
        raise EnvError(f"env.frame_stack: {cfg.frame_stack} must be at least 1")
    if cfg.max_episode_steps < 1:
        raise EnvError(f"env.max_episode_steps: {cfg.max_episode_steps} must be positive")
    if cfg.action_repeat < 1:
        raise EnvError(f"env.action_repeat: {cfg.action_repeat} must be positive")
    if cfg.camera_distance < 0:
        raise EnvError(f"env.camera_distance: {cfg.camera_distance} must be 0 (the task's own "
                       f"camera) or a positive distance in metres")
    if cfg.camera_lookat_z < 0:
        raise EnvError(f"env.camera_lookat_z: {cfg.camera_lookat_z} must be 0 (the task's own "
                       f"camera) or a positive height in metres")
    camera_view(cfg.env_id, cfg.camera_distance, cfg.camera_lookat_z)  # a family to move
    if not 0.0 <= cfg.floor_contrast <= 1.0:
        raise EnvError(f"env.floor_contrast: {cfg.floor_contrast} must be in [0, 1] (1 keeps "
                       f"the task's floor, 0 draws it plain)")


def _check_env_id(env_id: str) -> None:
    """EnvError unless env_id is a registered gymnasium MuJoCo id (checked before any env is made)."""
    known = registered_mujoco_ids()
    if env_id in known:
        return
    if env_id in gymnasium.registry:
        raise EnvError(f"env.env_id: {env_id!r} is a gymnasium env but not a MuJoCo one; "
                       f"MuJoCo ids: {', '.join(known)}")
    raise EnvError(f"env.env_id: unknown gymnasium id {env_id!r}; registered MuJoCo ids: "
                   f"{', '.join(known)}")


MAX_SAMPLED_ACTIONS = 2**63
"""A sampled grid's bins^act_dim must stay below this: an action is one int64 index."""


def max_sampled_bins(act_dim: int) -> int:
    """The most bins per actuator whose sampled grid fits the int64 action index (bins^act_dim <
    MAX_SAMPLED_ACTIONS), counted with Python ints; 0 if not even 2 bins fit."""
    most = int(MAX_SAMPLED_ACTIONS ** (1 / act_dim)) + 1  # a float guess, made exact below
    while most > 1 and most**act_dim >= MAX_SAMPLED_ACTIONS:
        most -= 1
    while (most + 1) ** act_dim < MAX_SAMPLED_ACTIONS:
        most += 1
    return most if most >= 2 else 0


def grid_action_table(low: np.ndarray, high: np.ndarray, bins: int) -> np.ndarray:
    """float32 [bins**act_dim, act_dim]: `bins` evenly spaced values per actuator from low to
    high (both ends included), joint enumeration in itertools.product order (first actuator
    slowest; see the module docstring). The caller checks the size first."""
    low = np.asarray(low, np.float64)
    high = np.asarray(high, np.float64)
    per_actuator = [np.linspace(lo, hi, bins) for lo, hi in zip(low, high, strict=True)]
    return np.array(list(itertools.product(*per_actuator)), dtype=np.float32).reshape(-1, len(low))


def grid_bins(index, act_dim: int, bins: int) -> np.ndarray:
    """int64 [..., act_dim]: the per-actuator bins of grid action index (int or array; first
    actuator slowest), the inverse of `grid_index`."""
    idx = np.asarray(index, dtype=np.int64)
    radix = bins ** np.arange(act_dim - 1, -1, -1, dtype=np.int64)
    return (idx[..., None] // radix) % bins


def grid_index(bin_indices: np.ndarray, bins: int) -> int:
    """The joint action index of per-actuator bins b_0..b_{n-1} (first actuator slowest)."""
    index = 0
    for b in np.asarray(bin_indices, np.int64):
        if not 0 <= b < bins:
            raise EnvError(f"bin {int(b)} is outside 0..{bins - 1}")
        index = index * bins + int(b)
    return index


def nearest_action_index(action_table: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """int64 [N]: for each continuous action (float [N, act_dim] or [act_dim]) the index of the
    nearest row of action_table (Euclidean). Maps recorded continuous actions onto the discrete
    set, e.g. for a grid it recovers the index a table row came from."""
    actions = np.atleast_2d(np.asarray(actions, np.float32))
    d2 = ((actions[:, None, :] - action_table[None, :, :]) ** 2).sum(-1)
    return d2.argmin(axis=1)


def random_play_codebook(low: np.ndarray, high: np.ndarray, k: int, samples: int = 4096,
                         seed: int = 0) -> np.ndarray:
    """float32 [k, act_dim]: K-means centres of `samples` uniformly random actions in
    [low, high], the actions random bootstrap play takes (paper Sec. V's codebook, built from
    random instead of expert data), rounded to 1e-3 so that every host builds the same table.
    The first centre is the all-middle action (standing still is a policy too)."""
    rng = np.random.default_rng(seed)
    acts = rng.uniform(low, high, size=(samples, low.shape[0]))
    centres = kmeans(acts, k - 1, seed=seed, iters=50)
    table = np.concatenate([((low + high) / 2)[None], centres]).round(3)
    return np.clip(table, low, high).astype(np.float32)


def _load_codebook(cfg: EnvConfig, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Read and check the codebook file of `codebook` mode: float32 [K, act_dim] inside the range."""
    act_dim = low.shape[0]
    hint = "build one with `lucidzero codebook --trajectories F --k 64 --out codebook.npy`"
    if not cfg.codebook_path:
        return random_play_codebook(low, high, cfg.codebook_size)
    path = Path(cfg.codebook_path)
    if not path.is_file():
        raise EnvError(f"env.codebook_path: {str(path)!r} does not exist; {hint}")
    try:
        # allow_pickle=False: a codebook is numbers; never run a user file's pickle.
        table = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise EnvError(f"env.codebook_path: {str(path)!r} is not a plain numeric .npy array "
                       f"(object/pickled arrays are refused): {e}") from None
    except OSError as e:
        raise EnvError(f"env.codebook_path: {str(path)!r} cannot be read as .npy: {e}") from None
    if not isinstance(table, np.ndarray):
        raise EnvError(f"env.codebook_path: {str(path)!r} holds several arrays (.npz?); "
                       f"expected one .npy array float32 [K, {act_dim}]")
    if table.dtype.kind not in "fiu":
        raise EnvError(f"env.codebook_path: {str(path)!r} has dtype {table.dtype}; expected float32")
    if table.ndim != 2 or table.shape[1] != act_dim or table.shape[0] == 0:
        raise EnvError(f"env.codebook_path: {str(path)!r} has shape {table.shape}; expected "
                       f"[K, {act_dim}] with K >= 1 ({cfg.env_id} has {act_dim} actuators)")
    table = table.astype(np.float32)
    if not np.isfinite(table).all():
        raise EnvError(f"env.codebook_path: {str(path)!r} contains NaN or infinite values")
    # A small tolerance: centres computed in float64 and stored as float32 may round past a bound.
    tol = 1e-5 * np.maximum(1.0, np.abs(high - low))
    outside = (table < low - tol) | (table > high + tol)
    if outside.any():
        row, col = (int(v) for v in np.argwhere(outside)[0])
        raise EnvError(f"env.codebook_path: {str(path)!r} row {row} actuator {col} is "
                       f"{table[row, col]:.4g}, outside the control range "
                       f"[{low[col]:.4g}, {high[col]:.4g}] ({int(outside.any(1).sum())} rows outside)")
    return np.clip(table, low, high)


def make_spec(cfg: EnvConfig) -> EnvSpec:
    """Validate the env section and read the env's facts into an EnvSpec.

    Cheap checks (config ranges, the id) run before the env is made; the env is then made once,
    without rendering, for its shapes and control ranges, and closed. EnvError names the problem.
    """
    _check_config(cfg)
    _check_env_id(cfg.env_id)
    env = gymnasium.make(cfg.env_id)
    try:
        act_space = env.action_space
        obs_space = env.observation_space
        low = np.asarray(act_space.low, np.float32).copy()
        high = np.asarray(act_space.high, np.float32).copy()
        state_shape = tuple(int(n) for n in obs_space.shape)
        if cfg.obs_mode == "pixels" and cfg.floor_contrast != 1.0:
            floor_textures(env.unwrapped.model, cfg.env_id)  # refused before anything starts
    finally:
        env.close()
    act_dim = int(low.shape[0])

    if cfg.action_mode == "grid":
        # Count with Python ints first: 4**17 must not be built (or overflow) to be refused.
        joint = cfg.bins**act_dim
        if joint > cfg.max_joint_actions:
            raise EnvError(
                f"{cfg.bins}^{act_dim} = {joint} joint actions exceed "
                f"env.max_joint_actions={cfg.max_joint_actions}; use fewer env.bins or "
                f"env.action_mode=codebook (build one with `lucidzero codebook`)")
        table: np.ndarray | None = grid_action_table(low, high, cfg.bins)
    elif cfg.action_mode == "sampled":
        # Segments, the wire and the replay hold int64 action indices: count with Python ints
        # (never built, never overflowed) and refuse what an int64 cannot index.
        if cfg.bins**act_dim >= MAX_SAMPLED_ACTIONS:
            most = max_sampled_bins(act_dim)
            raise EnvError(f"{cfg.bins}^{act_dim} = {cfg.bins**act_dim} joint actions do not fit "
                           f"the 64-bit action index (bins^act_dim must be below 2^63 = "
                           f"{MAX_SAMPLED_ACTIONS}); env.bins at most {most} for {cfg.env_id} "
                           f"with env.action_mode=sampled")
        table = None
    else:
        table = _load_codebook(cfg, low, high)

    for array in (low, high, table):
        if array is not None:
            array.flags.writeable = False  # the spec is shared; nobody may edit the action set
    if cfg.obs_mode == "pixels":
        frame_shape: tuple[int, ...] = (cfg.image_size, cfg.image_size, 3)
        frame_dtype: type = np.uint8
        frame_stack = cfg.frame_stack
    else:
        frame_shape, frame_dtype, frame_stack = state_shape, np.float32, 1
    return EnvSpec(env_id=cfg.env_id, obs_mode=cfg.obs_mode, frame_shape=frame_shape,
                   frame_dtype=frame_dtype, frame_stack=frame_stack, act_dim=act_dim,
                   action_low=low, action_high=high, action_table=table,
                   bins=0 if cfg.action_mode == "codebook" else cfg.bins)


# ----------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Ruler:
    """Marks drawn into the scene at fixed points along x (not part of the MuJoCo model: the
    simulation is unchanged). Under a camera that follows a body along x, a plain background
    shows neither where the body is nor how fast it moves; the marks slide through the frame at
    the body's speed, and their colour (magenta at `x_from` to yellow at `x_to`) says where it is.
    """

    x_from: float
    x_to: float
    step: float  # metres between marks
    y: float  # depth: > 0 puts the marks behind the track as the camera sees it
    z: float  # height of the marks' centre
    half_size: tuple[float, float, float] = (0.02, 0.01, 0.04)  # box half-extents, metres

    @functools.cached_property
    def _marks(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(position, rgba) of each mark, made once."""
        xs = np.arange(self.x_from, self.x_to + 1e-9, self.step)
        t = (xs - self.x_from) / max(self.x_to - self.x_from, 1e-9)
        return [(np.array([x, self.y, self.z]), np.array([0.9, 0.1 + 0.8 * f, 0.9 - 0.8 * f, 1.0],
                                                        np.float32)) for x, f in zip(xs, t, strict=True)]

    def add_to(self, scene: Any) -> None:
        """Append the marks to `scene` (after mjv_updateScene, before rendering)."""
        size = np.asarray(self.half_size, np.float64)
        mat = np.eye(3).ravel()
        for pos, rgba in self._marks[: max(0, scene.maxgeom - scene.ngeom)]:
            geom = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_BOX, size, pos, mat, rgba)
            geom.emission = 0.6  # flat, bright colour whatever the light
            scene.ngeom += 1


@dataclass(frozen=True)
class CameraView:
    """Where the render camera sits for one task family.

    With `track_body` set, the camera is mjCAMERA_TRACKING: it follows that body's subtree
    centre of mass (without turning with it), so a running robot stays in frame. Without it, the
    camera is fixed, looking at `lookat`.
    """

    track_body: str | None  # body name to follow; None = fixed camera
    distance: float  # metres from the look-at point
    elevation: float  # degrees; negative looks down
    azimuth: float = 90.0  # degrees; 90 looks along +y, i.e. sees the x-z plane side-on
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.0)  # fixed cameras only
    follow_x: bool = False  # with track_body: a fixed-height camera, its look-at x that body's
    ruler: Ruler | None = None  # marks drawn along x, so a following camera shows motion


# Chosen by rendering each task at 64x64 and looking at the frames (the body must fill the
# frame and stay in view while it runs). Planar tasks move along x, hence azimuth 90.
_CAMERA_VIEWS: dict[str, CameraView] = {
    # The camera follows the cart along the rail at the pole's mid-height, close enough that the
    # 0.6 m pole spans 46 of 64 pixels: the angle is what ends an episode (at 0.2 rad) and, from
    # pixels, what the agent has to see early, when a push still saves the pole. A fixed camera
    # showing most of the rail (distance 2) drew the pole 25 px tall: a 0.01 rad tilt moved its
    # tip 0.2 px, and the learned search did nothing until the tilt was past 0.1 rad. The black
    # background shows no motion, so the cart's own speed is not visible; the rail's end comes
    # into view 0.4 m before the cart reaches it. So a ruler is drawn above the pole's tip:
    # marks every 0.1 m, coloured by x, that slide through the frame at the cart's speed. Without it
    # the pixel agent kept the pole up by drifting one way and ran into the rail's end after
    # ~60 steps (six episodes of six); with it, it still did, at both ends (docs/results/
    # inverted-pendulum.md): the ruler makes the state visible, it did not by itself teach it.
    "InvertedPendulum": CameraView("cart", distance=1.0, elevation=0.0, lookat=(0.0, 0.0, 0.28),
                                   follow_x=True,
                                   ruler=Ruler(x_from=-1.0, x_to=1.0, step=0.1, y=0.15, z=0.64)),
    "InvertedDoublePendulum": CameraView(None, distance=2.6, elevation=0.0, lookat=(0.0, 0.0, 0.55)),
    "Hopper": CameraView("torso", distance=2.6, elevation=-10.0),
    "Walker2d": CameraView("torso", distance=2.7, elevation=-10.0),
    "HalfCheetah": CameraView("torso", distance=2.7, elevation=-15.0),
    "Swimmer": CameraView("torso", distance=4.5, elevation=-90.0),
    "Ant": CameraView("torso", distance=4.0, elevation=-45.0),
    "Humanoid": CameraView("torso", distance=3.0, elevation=-10.0),
    "HumanoidStandup": CameraView("torso", distance=3.5, elevation=-20.0),
    # Reacher lives in a 0.4 m square arena seen from above.
    "Reacher": CameraView(None, distance=0.9, elevation=-90.0, lookat=(0.0, 0.0, 0.0)),
    "Pusher": CameraView(None, distance=2.2, elevation=-45.0, lookat=(0.3, -0.3, -0.1)),
}
# Other ids: a fixed camera framing the whole model (its centre and extent, see _make_camera).
_DEFAULT_VIEW = CameraView(None, distance=0.0, elevation=-20.0)


def camera_view(env_id: str, distance: float = 0.0, lookat_z: float = 0.0) -> CameraView:
    """The camera of env_id's task family (`Hopper-v5` -> `Hopper`), or a default view; a
    `distance` or `lookat_z` above 0 replaces the view's own (env.camera_distance,
    env.camera_lookat_z): a tracked body is then followed along x only, at that look-at
    height."""
    family = env_id.split("-v")[0]
    view = _CAMERA_VIEWS.get(family, _DEFAULT_VIEW)
    if distance <= 0 and lookat_z <= 0:
        return view
    if view is _DEFAULT_VIEW:
        raise EnvError(f"env.camera_distance / env.camera_lookat_z: {env_id} has no camera of its "
                       f"own to move (known families: {', '.join(sorted(_CAMERA_VIEWS))})")
    if distance > 0:
        view = replace(view, distance=float(distance))
    if lookat_z > 0:
        x, y, _ = view.lookat
        view = replace(view, lookat=(x, y, float(lookat_z)),
                       follow_x=view.follow_x or view.track_body is not None)
    return view


def _make_camera(model: Any, view: CameraView) -> mujoco.MjvCamera:
    """A MjvCamera for `view`; a track body missing from the model falls back to a fixed camera
    looking at the model's centre (a custom model with the same family name)."""
    cam = mujoco.MjvCamera()
    if view is _DEFAULT_VIEW:
        view = CameraView(None, distance=1.5 * float(model.stat.extent), elevation=view.elevation,
                          lookat=tuple(float(v) for v in model.stat.center))
    cam.distance = view.distance
    cam.elevation = view.elevation
    cam.azimuth = view.azimuth
    body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, view.track_body) if view.track_body else -1
    if body_id >= 0 and view.follow_x:  # a free camera that _FastRenderer moves along x
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = view.lookat
    elif body_id >= 0:
        cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        cam.trackbodyid = body_id
        cam.fixedcamid = -1
    else:
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = view.lookat if view.track_body is None else model.stat.center
    return cam


def floor_textures(model: Any, env_id: str) -> list[int]:
    """Ids of the textures on `model`'s planes (its floor); EnvError where there are none, so
    that env.floor_contrast below 1 is refused for a task without a textured floor."""
    planes = np.nonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE)[0]
    mats = {int(model.geom_matid[g]) for g in planes} - {-1}
    texs = {int(t) for m in mats for t in np.atleast_1d(model.mat_texid[m]) if t >= 0}
    if not texs:
        raise EnvError(f"env.floor_contrast: {env_id} has no textured floor to change; leave it at 1")
    return sorted(texs)


def set_floor_contrast(model: Any, contrast: float, env_id: str) -> None:
    """Scale the contrast of the textures on `model`'s planes (its floor) about their mean, in
    place, before any renderer uploads them: what is drawn changes, the simulation does not."""
    if contrast == 1.0:
        return
    for t in floor_textures(model, env_id):
        a = int(model.tex_adr[t])
        n = int(model.tex_width[t] * model.tex_height[t] * model.tex_nchannel[t])
        d = model.tex_data[a:a + n].astype(np.float64)
        model.tex_data[a:a + n] = np.clip(np.rint(d.mean() + contrast * (d - d.mean())), 0, 255)


class _FastRenderer:
    """mujoco.Renderer set up for speed (docs/DESIGN.md Sec. 6): offscreen buffer of the frame's own
    size, no MSAA, no shadows/reflections/skybox; renders from a per-task camera."""

    def __init__(self, model: Any, size: int, view: CameraView) -> None:
        # The offscreen buffer is sized from model.vis when the GL context is created, so set it
        # first; a buffer larger than the frame only costs fill rate.
        model.vis.global_.offwidth = size
        model.vis.global_.offheight = size
        model.vis.quality.offsamples = 0  # no MSAA: ~2x at 64x64
        self.renderer = mujoco.Renderer(model, size, size)
        flags = self.renderer.scene.flags
        # Shadows, reflections and the skybox cost ~10x at 64x64 and add nothing the agent needs.
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        self.camera = _make_camera(model, view)
        self.ruler = view.ruler
        self.follow_body = -1  # follow_x: the body whose x the look-at point takes each frame
        if view.follow_x and view.track_body and self.camera.type == mujoco.mjtCamera.mjCAMERA_FREE:
            self.follow_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, view.track_body)

    def render(self, data: Any) -> np.ndarray:
        """uint8 [size, size, 3] of the current state (a fresh array each call)."""
        if self.follow_body >= 0:
            self.camera.lookat[0] = data.xpos[self.follow_body][0]
        self.renderer.update_scene(data, camera=self.camera)
        if self.ruler is not None:
            self.ruler.add_to(self.renderer.scene)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()


# ----------------------------------------------------------------------------------------------
# The environment
# ----------------------------------------------------------------------------------------------


def decisions_per_episode(cfg: EnvConfig) -> int:
    """Agent decisions in an episode that runs to its time limit: `max_episode_steps` counts
    simulator steps, each decision takes `action_repeat` of them."""
    return -(-cfg.max_episode_steps // cfg.action_repeat)


class LucidEnv:
    """One gymnasium MuJoCo env with a discrete action set, action repeat, a time limit counted
    in agent steps and, in pixels mode, frames from the fast renderer.

    gymnasium's rewards and terminations are kept (the unwrapped env's own `step`); its wrappers
    (TimeLimit, OrderEnforcing, PassiveEnvChecker) are skipped: the time limit is ours, the others
    are per-step overhead. Two LucidEnv with the same spec and seed give identical trajectories.
    """

    def __init__(self, cfg: EnvConfig, spec: EnvSpec, seed: int) -> None:
        """Make the env (no gymnasium rendering; frames come from our own renderer)."""
        if cfg.env_id != spec.env_id or cfg.obs_mode != spec.obs_mode:
            raise EnvError(f"spec is for {spec.env_id} ({spec.obs_mode}) but env config is for "
                           f"{cfg.env_id} ({cfg.obs_mode}); build the spec with make_spec(cfg)")
        self.cfg = cfg
        self.spec = spec
        self.seed = int(seed)
        self._env = gymnasium.make(cfg.env_id).unwrapped
        self._model = self._env.model
        self._data = self._env.data
        self._view = camera_view(cfg.env_id, cfg.camera_distance, cfg.camera_lookat_z)
        if cfg.obs_mode == "pixels":
            set_floor_contrast(self._model, cfg.floor_contrast, cfg.env_id)
        self._renderers: dict[int, _FastRenderer] = {}
        self._seeded = False
        self._t = 0  # agent steps in the current episode
        self._done = True  # step() before reset() is an error

    # -- rendering --------------------------------------------------------------------------

    def render_rgb(self, size: int | None = None) -> np.ndarray:
        """uint8 [size, size, 3] of the current state from the task's camera (size defaults to
        env.image_size). One renderer (GL context) per size, made on first use."""
        size = self.cfg.image_size if size is None else int(size)
        renderer = self._renderers.get(size)
        if renderer is None:
            renderer = self._renderers[size] = _FastRenderer(self._model, size, self._view)
        return renderer.render(self._data)

    def _observe(self, state_obs: np.ndarray) -> np.ndarray:
        if self.spec.obs_mode == "pixels":
            return self.render_rgb()
        return np.asarray(state_obs, np.float32)

    # -- episode ----------------------------------------------------------------------------

    def reset(self) -> np.ndarray:
        """Start an episode; return its first frame (uint8 [H, W, 3] or float32 [D]).

        The first reset seeds gymnasium's generator with `seed`; later resets continue it, so
        the sequence of episodes is reproducible too.
        """
        if self._seeded:
            obs, _ = self._env.reset()
        else:
            obs, _ = self._env.reset(seed=self.seed)
            self._seeded = True
        self._t = 0
        self._done = False
        return self._observe(obs)

    def step(self, action_index: int) -> tuple[np.ndarray, float, bool, bool]:
        """Apply discrete action `action_index` for `action_repeat` simulator steps.

        Returns (obs, reward, terminated, truncated): reward is summed over the repeats, which
        stop early on termination; truncated is True once the episode's decisions cover
        `max_episode_steps` simulator steps (ceil(max_episode_steps / action_repeat) decisions:
        the same 1000-step episode, and the same return scale, at any repeat; as gymnasium's
        TimeLimit, it can be True together with terminated).
        """
        if self._done:
            raise EnvError("step() called before reset() or after the episode ended; call reset()")
        a = int(action_index)
        if not 0 <= a < self.spec.num_actions:
            raise EnvError(f"action index {a} is outside 0..{self.spec.num_actions - 1}")
        ctrl = self.spec.action_values(a)
        total = 0.0
        terminated = False
        obs = None
        for _ in range(self.cfg.action_repeat):
            obs, reward, terminated, _, _ = self._env.step(ctrl)
            total += float(reward)
            if terminated:
                break
        self._t += 1
        truncated = self._t >= decisions_per_episode(self.cfg)
        self._done = bool(terminated or truncated)
        return self._observe(obs), total, bool(terminated), bool(truncated)

    @property
    def episode_steps(self) -> int:
        """Agent decisions taken in the current episode (each `action_repeat` simulator
        steps)."""
        return self._t

    # -- simulator state (used to render imagined states) -----------------------------------

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of (qpos float64 [nq], qvel float64 [nv])."""
        return self._data.qpos.copy(), self._data.qvel.copy()

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put the simulator in (qpos, qvel) and recompute derived quantities (mj_forward), so a
        following render_rgb shows that state. Does not change the episode's step count."""
        qpos = np.asarray(qpos, np.float64)
        qvel = np.asarray(qvel, np.float64)
        if qpos.shape != (self._model.nq,) or qvel.shape != (self._model.nv,):
            raise EnvError(f"set_state: expected qpos [{self._model.nq}] and qvel "
                           f"[{self._model.nv}], got {qpos.shape} and {qvel.shape}")
        self._env.set_state(qpos, qvel)

    def restore(self, qpos: np.ndarray, qvel: np.ndarray, step: int) -> None:
        """Put the simulator back to (qpos, qvel) as at decision `step` of an episode, which then
        goes on from there (what-if rollouts from a recorded state: `explain ranking`); the time
        limit counts from `step`. Needs a reset() first."""
        if not self._seeded:
            raise EnvError("restore() before the first reset(); call reset()")
        self.set_state(qpos, qvel)
        self._t = int(step)
        self._done = False

    def close(self) -> None:
        """Free the GL contexts and the env."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        self._env.close()


# ----------------------------------------------------------------------------------------------
# Frame stacking
# ----------------------------------------------------------------------------------------------


class FrameStacker:
    """The last k frames of one env, stacked as the network's input.

    Pixels: frames uint8 [H, W, 3] -> stacked uint8 [k*3, H, W], channels-first, oldest frame
    first. State: frames float32 [D] -> stacked float32 [D] (k is 1 for state observations).
    """

    def __init__(self, k: int) -> None:
        """k: frames kept (spec.frame_stack)."""
        if k < 1:
            raise EnvError(f"frame stack {k} must be at least 1")
        self.k = int(k)
        self._frames: deque[np.ndarray] = deque(maxlen=self.k)

    def reset(self, frame: np.ndarray) -> np.ndarray:
        """Start an episode: fill all k slots with copies of its first frame; return stacked()."""
        self._frames.clear()
        for _ in range(self.k):
            self._frames.append(np.array(frame, copy=True))
        return self.stacked()

    def push(self, frame: np.ndarray) -> np.ndarray:
        """Add the newest frame (dropping the oldest); return stacked()."""
        if not self._frames:
            raise EnvError("FrameStacker.push() before reset()")
        self._frames.append(np.array(frame, copy=True))
        return self.stacked()

    def stacked(self) -> np.ndarray:
        """uint8 [k*3, H, W] for pixel frames, float32 [D] (the newest frame) for state."""
        if not self._frames:
            raise EnvError("FrameStacker.stacked() before reset()")
        newest = self._frames[-1]
        if newest.ndim == 1:
            return newest.astype(np.float32, copy=True)
        # [k, H, W, 3] -> [k, 3, H, W] -> [k*3, H, W]
        stack = np.stack(self._frames).transpose(0, 3, 1, 2)
        return np.ascontiguousarray(stack).reshape(-1, *stack.shape[2:])


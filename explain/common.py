"""What every explain picture needs: the checkpoint's model, recorded episodes, error numbers,
simulator renders of (imagined) states, figure saving (explain/pictures.py turns figures into
the learner's TensorBoard images).

Pictures are drawn with matplotlib's object API (`matplotlib.figure.Figure` on the Agg canvas, no
pyplot): no global figure state, so the learner can make them from any thread.
"""

from __future__ import annotations

import json
import os
import sys
import textwrap
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib  # noqa: E402

matplotlib.use("Agg")  # files only, never a window

import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from actor.mcts import BatchedMCTS, select_action  # noqa: E402
from actor.self_play import search_grid  # noqa: E402
from learner.checkpoint import load_checkpoint, load_latest  # noqa: E402
from shared.config import RunConfig, config_from_dict  # noqa: E402
from shared.envs import EnvSpec, FrameStacker, LucidEnv, make_spec  # noqa: E402
from shared.metrics import Progress  # noqa: E402
from shared.models import LucidModel, build_model  # noqa: E402


class ExplainError(RuntimeError):
    """The picture cannot be made (no checkpoint, no decoder, ...); the message says why.
    `launch.explain` prints it and exits with status 2."""


# ----------------------------------------------------------------------------------------------
# The checkpoint
# ----------------------------------------------------------------------------------------------


@dataclass
class Loaded:
    """A checkpoint made ready for pictures: its config, env facts and model (eval mode)."""

    run_dir: Path
    checkpoint: Path
    step: int  # learner updates when the checkpoint was written
    cfg: RunConfig
    spec: EnvSpec
    model: LucidModel

    @property
    def has_decoder(self) -> bool:
        return self.model.kind == "lucid"

    def describe(self) -> str:
        """One line for picture titles: env, observations, model kind, step."""
        return (f"{self.spec.env_id} ({self.spec.obs_mode}, {self.model.kind}), "
                f"checkpoint step {self.step}")


def load_run(run_dir: str | Path, checkpoint: str | Path | None = None) -> Loaded:
    """Load the latest checkpoint of run_dir (or the given file) with weights_only=True."""
    run_dir = Path(run_dir)
    if checkpoint is not None:
        path = Path(checkpoint)
        if not path.is_file():
            raise ExplainError(f"checkpoint {str(path)!r} does not exist")
        try:
            payload = load_checkpoint(path)
        except Exception as e:  # not a checkpoint, truncated, or holds objects weights_only refuses
            raise ExplainError(f"checkpoint {str(path)!r} is not a readable checkpoint: "
                               f"{type(e).__name__}: {str(e).splitlines()[0][:200]}") from None
    else:
        if not run_dir.is_dir():
            raise ExplainError(f"run directory {str(run_dir)!r} does not exist")
        found = load_latest(run_dir)
        if found is None:
            raise ExplainError(f"no readable checkpoint under {run_dir / 'checkpoints'}; "
                               f"train first or pass --checkpoint PATH")
        path, payload = found
    cfg = config_from_dict(json.loads(payload["config_json"]))
    spec = make_spec(cfg.env)
    model = build_model(spec, cfg.model, cfg.train.value_scale)
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as e:  # written by an older shared/models.py (other layer shapes)
        first = str(e).strip().splitlines()[1:2] or [str(e)]
        raise ExplainError(f"checkpoint {path} does not fit the current model code (it was "
                           f"written by another version of shared/models.py): "
                           f"{first[0].strip()[:300]}") from None
    model.eval()
    return Loaded(run_dir=run_dir, checkpoint=path, step=int(payload.get("step", 0)), cfg=cfg,
                  spec=spec, model=model)


def require_decoder(loaded: Loaded, what: str) -> None:
    """ExplainError for the muzero baseline: it has no decoder, so no latent can be drawn."""
    if not loaded.has_decoder:
        raise ExplainError(
            f"explain {what}: this checkpoint is the 'muzero' baseline (model.kind=muzero): its "
            f"representation has no decoder, so its latents cannot be turned into pictures. "
            f"`explain tree` and `explain curves` work for it.")


def explain_dir(run_dir: str | Path) -> Path:
    """<run_dir>/explain/, made if missing: where every picture of the run goes."""
    d = Path(run_dir) / "explain"
    d.mkdir(parents=True, exist_ok=True)
    return d


# ----------------------------------------------------------------------------------------------
# Episodes
# ----------------------------------------------------------------------------------------------


@dataclass
class Episode:
    """One recorded (piece of an) episode. T = transitions; row t is observation o_t."""

    frames: np.ndarray  # uint8 [T+1, H, W, 3] (pixels) or float32 [T+1, D] (state): o_0..o_T
    stacks: np.ndarray  # uint8 [T+1, C, H, W] or float32 [T+1, D]: the network input at step t
    actions: np.ndarray  # int64 [T]: action taken at o_t
    rewards: np.ndarray  # float32 [T]: reward after it
    qpos: np.ndarray  # float64 [T+1, nq]: simulator state at o_t
    qvel: np.ndarray  # float64 [T+1, nv]
    terminated: bool  # ended by termination
    ended: bool  # ended by termination or the time limit (False: cut at the step budget, so the
    # last row is still a decision point)

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def search_action(loaded: Loaded, stack: np.ndarray, simulations: int | None = None,
                  rng: np.random.Generator | None = None):
    """Greedy search at one observation (no root noise; the most visited action, as the
    evaluation episodes play). Returns (action, SearchResult)."""
    cfg = loaded.cfg
    scfg = cfg.search if simulations is None else replace(cfg.search, simulations=int(simulations))
    mcts = BatchedMCTS(scfg, loaded.spec.num_actions, cfg.train.discount,
                       grid=search_grid(loaded.spec))
    state, logits, value = loaded.model.initial_inference(torch.as_tensor(stack[None]))
    rng = rng if rng is not None else np.random.default_rng(0)
    res = mcts.run(loaded.model, state, logits.numpy(), value.numpy(), [rng], add_noise=False)
    return int(res.root_actions[0, select_action(res.root_visits[0], 0.0, rng)]), res


def play_episodes(loaded: Loaded, steps: int, policy: str = "search", seed: int = 0,
                  label: str = "explain: playing") -> list[Episode]:
    """Play until `steps` transitions were recorded (the last episode is cut at the budget).

    policy: `search` (greedy open-loop MCTS with the checkpoint, like the test episodes) or
    `random` (uniform actions). Progress is shown with shared.metrics.Progress.
    """
    if policy not in ("search", "random"):
        raise ExplainError(f"--policy {policy!r}: expected 'search' or 'random'")
    spec = loaded.spec
    env = LucidEnv(loaded.cfg.env, spec, seed=seed)
    rng = np.random.default_rng(seed)
    episodes: list[Episode] = []
    prog = Progress(steps, label)
    done = 0
    try:
        while done < steps or not episodes:  # steps=0: one episode of just its first observation
            stacker = FrameStacker(spec.frame_stack)
            frame = env.reset()
            rec: dict[str, list] = {"frames": [frame], "stacks": [stacker.reset(frame)],
                                    "actions": [], "rewards": [], "qpos": [], "qvel": []}
            qp, qv = env.get_state()
            rec["qpos"].append(qp)
            rec["qvel"].append(qv)
            terminated = ended = False
            while done < steps:
                if policy == "search":
                    a, _ = search_action(loaded, rec["stacks"][-1], rng=rng)
                else:
                    a = int(rng.integers(spec.num_actions))
                frame, reward, terminated, truncated = env.step(a)
                qp, qv = env.get_state()
                for key, v in (("frames", frame), ("stacks", stacker.push(frame)), ("actions", a),
                               ("rewards", reward), ("qpos", qp), ("qvel", qv)):
                    rec[key].append(v)
                done += 1
                prog.update(done, f"{len(episodes) + 1} episode(s)")
                if terminated or truncated:
                    ended = True
                    break
            episodes.append(Episode(
                frames=np.stack(rec["frames"]), stacks=np.stack(rec["stacks"]),
                actions=np.asarray(rec["actions"], np.int64),
                rewards=np.asarray(rec["rewards"], np.float32),
                qpos=np.stack(rec["qpos"]), qvel=np.stack(rec["qvel"]), terminated=terminated,
                ended=ended))
    finally:
        prog.close()
        env.close()
    return episodes


# ----------------------------------------------------------------------------------------------
# Numbers
# ----------------------------------------------------------------------------------------------


def to_unit(x: np.ndarray) -> np.ndarray:
    """uint8 images -> float64 in [0, 1]; float arrays unchanged (as float64)."""
    x = np.asarray(x)
    return x.astype(np.float64) / 255.0 if x.dtype == np.uint8 else x.astype(np.float64)


def mse(a: np.ndarray, b: np.ndarray) -> float:
    """Mean squared error after `to_unit` (images in [0, 1]; state vectors as they are)."""
    return float(np.mean((to_unit(a) - to_unit(b)) ** 2))


def psnr(mse_value: float, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB: 10 log10(peak^2 / MSE); peak 1 for images in [0, 1].
    The MSE is floored at 1e-10 so a perfect match reads 100 dB (for peak 1), not infinity."""
    return float(10.0 * np.log10(peak**2 / max(mse_value, 1e-10)))


def state_peak(real: np.ndarray) -> float:
    """PSNR peak of state vectors: the range of the real values shown (state has no fixed peak)."""
    r = float(np.max(real) - np.min(real))
    return r if r > 0 else 1.0


@torch.no_grad()
def decode(model: LucidModel, z: torch.Tensor) -> np.ndarray:
    """Decoder output for latents z [N, L]: float32 [N, H, W, 3] in [0, 1] (pixels, the newest
    frame of a stack) or float32 [N, D] (state)."""
    x = model.representation.decode(z).float().numpy()
    return x.transpose(0, 2, 3, 1).copy() if x.ndim == 4 else x


def newest_frames(stacks: np.ndarray) -> np.ndarray:
    """The newest frame of each network input: uint8 [N, C, H, W] -> [N, H, W, 3]; [N, D] as is."""
    if stacks.ndim == 4:
        return stacks[:, -3:].transpose(0, 2, 3, 1).copy()
    return stacks.copy()


def action_text(spec_or_table: Any, a: int, digits: int = 2, max_values: int = 6) -> str:
    """Actuator values of discrete action a, e.g. `[+0.33 -1.00 +1.00]` (long ones shortened)."""
    if hasattr(spec_or_table, "action_values"):  # an EnvSpec (also a sampled grid's)
        vals = np.asarray(spec_or_table.action_values(int(a)), np.float64)
    else:
        vals = np.asarray(spec_or_table[int(a)], np.float64)
    parts = [f"{v:+.{digits}f}" for v in vals[:max_values]]
    if len(vals) > max_values:
        parts.append(f"...({len(vals)})")
    return "[" + " ".join(parts) + "]"


# ----------------------------------------------------------------------------------------------
# Rendering states in the simulator (state observations)
# ----------------------------------------------------------------------------------------------

# Observation layout of gymnasium's MuJoCo tasks whose observation is [qpos[k:], qvel]: k leading
# positions (the root's x, and y for Swimmer) are left out of the observation. Others (sin/cos
# angles, contact forces) cannot be put back into the simulator: they get bar charts only.
_EXCLUDED_POSITIONS = {"InvertedPendulum": 0, "Hopper": 1, "Walker2d": 1, "HalfCheetah": 1,
                       "Swimmer": 2}


class HasEnv(Protocol):
    """What a simulator renderer needs: the run's config and env facts (a `Loaded` has them)."""

    cfg: RunConfig
    spec: EnvSpec


class StateRenderer:
    """Puts state observations (real or decoded) into the simulator and renders them.

    A decoded observation has no value for the positions the observation leaves out (Hopper's x):
    those are taken from a real simulator state passed alongside, so imagined and real frames are
    seen from the same place. Velocities do not change a picture; they are copied when mapped.
    """

    def __init__(self, loaded: HasEnv, size: int = 128) -> None:
        self.size = int(size)
        self.env = LucidEnv(loaded.cfg.env, loaded.spec, seed=0)
        self.env.reset()
        qpos, qvel = self.env.get_state()
        self.nq, self.nv = qpos.shape[0], qvel.shape[0]
        family = loaded.spec.env_id.split("-v")[0]
        k = _EXCLUDED_POSITIONS.get(family)
        dim = int(loaded.spec.frame_shape[0])
        self.excluded = k if k is not None and dim == self.nq - k + self.nv else None
        self.why_not = ("" if self.excluded is not None else
                        f"{loaded.spec.env_id}'s {dim}-dim observation is not [qpos, qvel]; "
                        f"shown as bar charts only")

    @property
    def mappable(self) -> bool:
        return self.excluded is not None

    def to_qpos(self, obs: np.ndarray, real_qpos: np.ndarray) -> np.ndarray:
        k = self.excluded
        assert k is not None
        qpos = np.array(real_qpos, np.float64, copy=True)
        qpos[k:] = np.asarray(obs, np.float64)[: self.nq - k]
        return qpos

    def render_sim(self, qpos: np.ndarray, qvel: np.ndarray | None = None) -> np.ndarray:
        """uint8 [size, size, 3] of a simulator state."""
        self.env.set_state(qpos, np.zeros(self.nv) if qvel is None else qvel)
        return self.env.render_rgb(self.size)

    def render_obs(self, obs: np.ndarray, real_qpos: np.ndarray) -> np.ndarray | None:
        """The frame of a (decoded) observation, or None when the env cannot be mapped."""
        if not self.mappable:
            return None
        return self.render_sim(self.to_qpos(obs, real_qpos))

    def close(self) -> None:
        self.env.close()


# ----------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------


def new_figure(width_in: float, height_in: float, dpi: int = 100) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, base: Path, svg: bool = True) -> list[Path]:
    """Write base.png (and base.svg); return the paths."""
    paths = [base.with_suffix(".png")]
    if svg:
        paths.append(base.with_suffix(".svg"))
    for p in paths:
        fig.savefig(p, dpi=fig.dpi, facecolor="white")
    return paths


def wrap(text: str, width_in: float, fontsize: float = 7.0) -> str:
    """Break a caption into lines that fit a figure `width_in` inches wide."""
    chars = max(40, int(width_in * 72 / (fontsize * 0.52)))
    return "\n".join(textwrap.fill(par, chars) for par in text.split("\n"))


def figure_to_array(fig: Figure) -> np.ndarray:
    """uint8 [H, W, 3] of a figure (what SummaryWriter.add_image takes with dataformats='HWC')."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def write_json(path: Path, data: Any) -> Path:
    path.write_text(json.dumps(data, indent=1, default=_json_default) + "\n")
    return path


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def note(msg: str) -> None:
    print(f"[explain] {msg}", file=sys.stderr, flush=True)


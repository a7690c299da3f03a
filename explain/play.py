"""`lucidzero play`: greedy episodes with a checkpoint, as a video of what the agent sees,
believes and weighs at every step.

Episodes are the evaluation's own: `actor.self_play.SelfPlay` in mode `eval` (no root noise,
temperature 0), one env. Each video frame is one decision, FRAME_W x FRAME_H pixels, panels left
to right:

1. world: the simulator at the decision, rendered from the task's camera (PANEL px square);
2. model: the VAE reconstruction of the latent the search starts from (the decoder of the
   encoder mean). Pixels: the decoded newest frame, scaled up (nearest neighbour) from the
   observation size. State: the decoded state vector put back into the simulator and rendered
   (the positions the observation leaves out, e.g. Hopper's x, are the real ones); an env whose
   observation is not [qpos, qvel] says so instead. The muzero baseline has no decoder: it says so;
3. action: the played action's value per actuator, a bar from 0 in the actuator's range;
4. value and reward: the search's root value (orange) and the network's value (blue) against the
   real discounted return from that step (black, known once the episode is over), and the reward
   the dynamics predicts for the played action (orange) against the real reward (black), so far;
5. search: the root's top candidates by visits (`SearchResult.root_actions` / `root_visits`),
   each with its actuator values and its share of the root's visits; the played one in orange.

Frames are drawn with OpenCV (a few ms each) after an episode is played, because the real
return from a step needs the rest of the episode; the simulator states are kept, not the frames.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from actor.self_play import SelfPlay
from explain.common import ExplainError, Loaded, StateRenderer, explain_dir, write_json
from explain.video import Mp4Writer
from shared.config import RunConfig
from shared.envs import EnvSpec
from shared.metrics import Progress

PANEL = 192  # side of the world and model panels, px
HEADER = 24  # the title line
CAPTION = 18  # a panel's label above it
FRAME_H = HEADER + CAPTION + PANEL + 6  # 240
_COLS = (("world", PANEL), ("model", PANEL), ("action", 160), ("plots", 280), ("search", 272))
_GAP = 8
FRAME_W = sum(w for _, w in _COLS) + _GAP * len(_COLS)  # 1136
TOP_CANDIDATES = 5

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_BLACK, _GREY, _LIGHT = (30, 30, 30), (130, 130, 130), (225, 225, 225)
_ORANGE, _BLUE, _GREEN = (230, 120, 20), (31, 119, 180), (44, 160, 44)


@dataclass
class PlayStep:
    """One decision of a played episode (what its video frame is drawn from)."""

    qpos: np.ndarray  # float64 [nq]: the simulator at the decision
    qvel: np.ndarray  # float64 [nv]
    recon: np.ndarray | None  # uint8 [h, w, 3] decoded frame (pixels), float32 [D] (state), None
    action: int
    actuators: np.ndarray  # float32 [act_dim]: spec.action_values(action)
    reward: float  # real reward after the action
    pred_reward: float  # g's reward for (root latent, action), real units
    root_value: float  # the search's root value
    net_value: float  # f's value at the root latent
    q_value: float | None  # the Q head's Q(root latent, action played) (model.q_head), or None
    policy_mode: bool  # the move played is the policy head's most probable action
    candidates: np.ndarray  # int64 [k] root candidates, most visited first
    shares: np.ndarray  # float64 [k] their share of the root's visits
    num_candidates: int  # root slots in use
    obs: np.ndarray | None = None  # the stacked observation the move was chosen at


@dataclass
class PlayedEpisode:
    steps: list[PlayStep] = field(default_factory=list)
    terminated: bool = False
    ended: bool = False  # terminated or hit the time limit (False: cut by max_steps)
    real_values: np.ndarray | None = None  # float64 [T] discounted return from each step

    @property
    def length(self) -> int:
        return len(self.steps)

    @property
    def total_return(self) -> float:
        return float(sum(s.reward for s in self.steps))


@dataclass
class Player:
    """What playing needs: config, env facts and model (a checkpoint's, or the learner's)."""

    cfg: RunConfig
    spec: EnvSpec
    model: Any
    title: str


class _RecordingEnv:
    """Wraps SelfPlay's env: keeps the simulator state before each step and what the step
    gave, so the episode SelfPlay plays is the one drawn (everything else is the env's)."""

    def __init__(self, env: Any) -> None:
        self._env = env
        self.last: dict[str, Any] | None = None

    def step(self, action_index: int):
        qpos, qvel = self._env.get_state()
        out = self._env.step(action_index)
        self.last = {"action": int(action_index), "qpos": qpos, "qvel": qvel,
                     "reward": float(out[1]), "terminated": bool(out[2]),
                     "truncated": bool(out[3])}
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)


def record_play(p: Player, episodes: int = 1, seed: int = 0, max_steps: int = 0,
                label: str = "play: playing", mode: str = "eval") -> list[PlayedEpisode]:
    """Play `episodes` episodes, at most `max_steps` decisions in all (0: no limit; the last
    episode is then cut). Mode `eval`: greedy, the evaluation's SelfPlay; `train`: the training
    play's noise as the run's config sets it (root noise, temperature, actuator epsilon), so
    the return of the policy the replay is filled with can be set beside the greedy one;
    `prior`: no search, each move the policy head's most probable action (the search panel
    then shows that one action, and the root value is the network's)."""
    if mode not in ("eval", "train", "prior"):
        raise ValueError(f"mode {mode!r}: must be 'eval', 'train' or 'prior'")
    model, spec = p.model, p.spec
    sp = SelfPlay(p.cfg, spec, model, num_envs=1, seed=seed, mode=mode)
    rec = _RecordingEnv(sp.envs[0])
    sp.envs[0] = rec
    lucid = getattr(model, "kind", "lucid") == "lucid"
    total = max_steps if max_steps else episodes * p.cfg.env.max_episode_steps
    prog = Progress(total, label)
    out: list[PlayedEpisode] = [PlayedEpisode()]
    done = 0
    try:
        while True:
            obs = torch.as_tensor(sp.stackers[0].stacked()[None])
            with torch.inference_mode():
                state, logits, value = model.initial_inference(obs)
                mode_move = int(model.mode_action(logits)[0])
                recon = None
                if lucid:
                    x = model.representation.decode(model.latent_of(state)).float().numpy()[0]
                    recon = (np.clip(x.transpose(1, 2, 0), 0, 1) * 255).round().astype(np.uint8) \
                        if x.ndim == 3 else x.astype(np.float32)
            stats, _ = sp.play_move()
            r, res = rec.last, stats.search
            assert r is not None and (res is not None or mode == "prior")
            a = r["action"]
            with torch.inference_mode():
                noise = torch.zeros(1, model.noise_dim)
                _, pred_r = model.dynamics_inference(state, torch.tensor([a]), noise)
                q_value = None if model.q_net is None else \
                    float(model.q_inference(state, torch.tensor([a]))[0])
            if res is None:  # mode prior: the one action, no search
                cands, shares, used_n = np.array([a], np.int64), np.ones(1), 1
                root_value = float(value[0])
            else:
                slots = res.root_actions[0]
                visits = np.where(slots >= 0, res.root_visits[0], 0.0)
                used = np.nonzero(slots >= 0)[0]
                # most visited first, ties to the lower action index (the order argmax plays)
                order = used[np.lexsort((slots[used], -visits[used]))][:TOP_CANDIDATES]
                cands, used_n = slots[order].astype(np.int64), int(used.size)
                shares = visits[order] / max(float(visits.sum()), 1e-12)
                root_value = float(res.root_value[0])
            out[-1].steps.append(PlayStep(
                qpos=r["qpos"], qvel=r["qvel"], recon=recon, action=a,
                actuators=np.asarray(spec.action_values(a), np.float32), reward=r["reward"],
                pred_reward=float(pred_r[0]), root_value=root_value,
                net_value=float(value[0]), q_value=q_value, policy_mode=a == mode_move,
                candidates=cands, shares=shares, num_candidates=used_n,
                obs=obs[0].numpy().copy()))
            done += 1
            prog.update(done, f"episode {len(out)}/{episodes}")
            ep = out[-1]
            if r["terminated"] or r["truncated"]:
                ep.terminated, ep.ended = r["terminated"], True
                if len(out) >= episodes:
                    break
                if not (max_steps and done >= max_steps):
                    out.append(PlayedEpisode())
            if max_steps and done >= max_steps:
                break
    finally:
        prog.close()
        sp.close()
    gamma = p.cfg.train.discount
    for ep in out:
        g, vals = 0.0, np.zeros(ep.length)
        for t in range(ep.length - 1, -1, -1):
            g = ep.steps[t].reward + gamma * g
            vals[t] = g
        ep.real_values = vals
    return out


# ----------------------------------------------------------------------------------------------
# Drawing
# ----------------------------------------------------------------------------------------------


def _text(img: np.ndarray, s: str, x: int, y: int, color=_BLACK, scale: float = 0.4,
          thick: int = 1) -> None:
    cv2.putText(img, s, (int(x), int(y)), _FONT, scale, color, thick, cv2.LINE_AA)


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def _plot(img: np.ndarray, x0: int, y0: int, w: int, h: int, series: list[tuple[np.ndarray, tuple]],
          n: int, t: int, lo: float, hi: float, title: str) -> None:
    """Line plot of each series' first t+1 values over an x axis of n steps, y in [lo, hi]; the
    title on the line above the box."""
    _text(img, title, x0, y0 + 10, _BLACK, 0.35)
    y0, h = y0 + 13, h - 13
    cv2.rectangle(img, (x0, y0), (x0 + w - 1, y0 + h - 1), _LIGHT, 1)
    _text(img, _fmt(hi), x0 + w - 38, y0 + 11, _GREY, 0.32)
    _text(img, _fmt(lo), x0 + w - 38, y0 + h - 4, _GREY, 0.32)
    span = hi - lo if hi > lo else 1.0
    xs = x0 + 1 + (w - 3) * np.arange(t + 1) / max(n - 1, 1)
    if lo < 0 < hi:
        yz = int(y0 + h - 2 - (h - 4) * (0 - lo) / span)
        cv2.line(img, (x0, yz), (x0 + w - 1, yz), _LIGHT, 1)
    for values, color in series:
        v = np.asarray(values[: t + 1], np.float64)
        ys = y0 + h - 2 - (h - 4) * (np.clip(v, lo, hi) - lo) / span
        pts = np.stack([xs, ys], 1).round().astype(np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, color, 1, cv2.LINE_AA)
        cv2.circle(img, tuple(int(c) for c in pts[-1]), 2, color, -1, cv2.LINE_AA)


def _limits(*arrays: np.ndarray) -> tuple[float, float]:
    v = np.concatenate([np.asarray(a, np.float64).ravel() for a in arrays])
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    pad = 0.05 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.1
    return lo - pad, hi + pad


class FrameDrawer:
    """Draws the FRAME_H x FRAME_W RGB frames of played episodes (see the module docstring)."""

    def __init__(self, p: Player) -> None:
        self.p, self.spec = p, p.spec
        self.renderer = StateRenderer(p, PANEL)
        self.x = {}
        x = _GAP // 2
        for name, w in _COLS:
            self.x[name] = (x, w)
            x += w + _GAP
        lo = np.asarray(self.spec.action_low, np.float64)
        hi = np.asarray(self.spec.action_high, np.float64)
        self.act_scale = np.maximum(np.maximum(np.abs(lo), np.abs(hi)), 1e-6)

    def _panel(self, img: np.ndarray, name: str, label: str) -> tuple[int, int, int]:
        x, w = self.x[name]
        _text(img, label, x, HEADER + CAPTION - 5, _BLACK, 0.42)
        return x, HEADER + CAPTION, w

    def _model_view(self, step: PlayStep) -> np.ndarray | str:
        if step.recon is None:
            return "no decoder (muzero)"
        if step.recon.ndim == 3:
            return cv2.resize(step.recon, (PANEL, PANEL), interpolation=cv2.INTER_NEAREST)
        frame = self.renderer.render_obs(step.recon, step.qpos)
        return frame if frame is not None else "state not [qpos, qvel]"

    def draw(self, ep: PlayedEpisode, t: int, episode: int, episodes: int) -> np.ndarray:
        img = np.full((FRAME_H, FRAME_W, 3), 255, np.uint8)
        s = ep.steps[t]
        so_far = sum(x.reward for x in ep.steps[: t + 1])
        _text(img, f"{self.p.title}   episode {episode + 1}/{episodes}   step {t + 1}/{ep.length}"
                   f"   return so far {so_far:.1f}", 6, 16, _BLACK, 0.45)
        # 1. world, 2. model
        x, y, _ = self._panel(img, "world", "world (simulator)")
        img[y:y + PANEL, x:x + PANEL] = self.renderer.render_sim(s.qpos, s.qvel)
        pixels = s.recon is not None and s.recon.ndim == 3
        x, y, _ = self._panel(img, "model", "model: VAE decode" if pixels else
                              "model: decoded state, rendered")
        view = self._model_view(s)
        if isinstance(view, str):
            cv2.rectangle(img, (x, y), (x + PANEL - 1, y + PANEL - 1), _LIGHT, 1)
            _text(img, view, x + 8, y + PANEL // 2, _GREY, 0.4)
        else:
            img[y:y + PANEL, x:x + PANEL] = view
        # 3. actuators
        x, y, w = self._panel(img, "action", f"action a{s.action}")
        self._actuators(img, s.actuators, x, y, w)
        # 4. value and reward
        x, y, w = self._panel(img, "plots", "value / reward")
        n, h = ep.length, (PANEL - 6) // 2
        assert ep.real_values is not None
        vals = [np.array([q.root_value for q in ep.steps]), np.array([q.net_value for q in ep.steps]),
                ep.real_values]
        _plot(img, x, y, w, h, [(vals[2], _BLACK), (vals[1], _BLUE), (vals[0], _ORANGE)], n, t,
              *_limits(*vals), f"value: search {_fmt(s.root_value)} net {_fmt(s.net_value)} "
                               f"real {_fmt(ep.real_values[t])}")
        rew = [np.array([q.pred_reward for q in ep.steps]), np.array([q.reward for q in ep.steps])]
        _plot(img, x, y + h + 6, w, h, [(rew[1], _BLACK), (rew[0], _ORANGE)], n, t,
              *_limits(*rew), f"reward: predicted {_fmt(s.pred_reward)} real {_fmt(s.reward)}")
        # 5. search candidates
        x, y, w = self._panel(img, "search", f"search: top of {s.num_candidates} root candidates")
        self._candidates(img, s, x, y, w)
        return img

    def _actuators(self, img: np.ndarray, values: np.ndarray, x: int, y: int, w: int) -> None:
        k = len(values)
        row = max(6, min(24, PANEL // max(k, 1)))
        label_w = 22
        mid = x + label_w + (w - label_w) // 2
        half = (w - label_w) // 2 - 4
        cv2.line(img, (mid, y), (mid, y + min(PANEL, row * k)), _GREY, 1)
        if k == 1 or np.all(self.act_scale == self.act_scale[0]):
            _text(img, f"full bar: +-{self.act_scale[0]:.3g}", x, y + PANEL - 4, _GREY, 0.33)
        for i, v in enumerate(values[: PANEL // row]):
            yy = y + i * row
            if row >= 10:
                _text(img, str(i), x, yy + row - 3, _GREY, 0.35)
            end = int(mid + half * float(v) / self.act_scale[i])
            cv2.rectangle(img, (min(mid, end), yy + 1), (max(mid, end), yy + row - 2), _BLUE, -1)
            if row >= 14:
                _text(img, f"{float(v):+.2f}", x + w - 40, yy + row - 4, _BLACK, 0.32)

    def _candidates(self, img: np.ndarray, s: PlayStep, x: int, y: int, w: int) -> None:
        row = PANEL // TOP_CANDIDATES
        for i, (a, share) in enumerate(zip(s.candidates, s.shares, strict=True)):
            yy = y + i * row
            color = _ORANGE if int(a) == s.action else _BLACK
            vals = np.asarray(self.spec.action_values(int(a)), np.float64)
            text = " ".join(f"{v:+.2f}" for v in vals[:5]) + (" ..." if len(vals) > 5 else "")
            _text(img, f"a{int(a)} [{text}]", x, yy + 12, color, 0.36)
            bw = w - 48
            cv2.rectangle(img, (x, yy + 17), (x + bw, yy + row - 6), _LIGHT, -1)
            cv2.rectangle(img, (x, yy + 17), (x + int(bw * float(share)), yy + row - 6),
                          _ORANGE if int(a) == s.action else _GREEN, -1)
            _text(img, f"{100 * float(share):.0f}%", x + bw + 4, yy + row - 8, color, 0.36)

    def frames(self, episodes: list[PlayedEpisode]):
        """Every frame in order (a generator: the video is written as it is drawn)."""
        for e, ep in enumerate(episodes):
            for t in range(ep.length):
                yield self.draw(ep, t, e, len(episodes))

    def close(self) -> None:
        self.renderer.close()


def clip_frames(p: Player, episodes: list[PlayedEpisode]) -> np.ndarray:
    """All frames of played episodes, uint8 [T, FRAME_H, FRAME_W, 3] (TensorBoard's clip)."""
    drawer = FrameDrawer(p)
    try:
        return np.stack(list(drawer.frames(episodes)))
    finally:
        drawer.close()


def value_summary(ep: PlayedEpisode) -> dict[str, float]:
    """How the values the agent acts on compare with what it then collected, over one episode:
    the means of the network's value f(h(o_t)), of the search's root value (and, for a model
    with a Q head, of its Q(h(o_t), a_t) of the move played) and of the real
    discounted return from each step (for an episode cut by max_steps, the return up to the
    cut: a lower bound), and the two ratios to the real mean (1 = calibrated; below 1 the
    values underestimate, and a search adding r + gamma v weighs the next reward more than
    what follows it)."""
    if not ep.length:
        return {}
    net = float(np.mean([s.net_value for s in ep.steps]))
    root = float(np.mean([s.root_value for s in ep.steps]))
    real = _real_mean(ep)
    out = {"net_value_mean": net, "root_value_mean": root, "real_value_mean": real,
           "net_to_real": _to_real(net, real), "root_to_real": _to_real(root, real),
           # how often the move played was the policy's own choice: 1 for mode prior; near 1
           # in mode eval, the search changed little of what the policy head would have done
           "policy_mode_frac": float(np.mean([s.policy_mode for s in ep.steps]))}
    if ep.steps[0].q_value is not None:  # a Q head: its Q of each move played, likewise
        q = float(np.mean([s.q_value for s in ep.steps]))
        out.update(q_value_mean=q, q_to_real=_to_real(q, real))
    return out


def _real_mean(ep: PlayedEpisode) -> float:
    """The mean over an episode's steps of the real discounted return from each (NaN: none)."""
    return float(np.mean(ep.real_values)) if ep.real_values is not None else math.nan


def _to_real(value: float, real: float) -> float:
    """value / real, NaN where the real mean is missing or 0."""
    return value / real if math.isfinite(real) and abs(real) > 1e-9 else math.nan


def values_of(episodes: list[PlayedEpisode], player: Loaded, other: Loaded
              ) -> list[dict[str, float]]:
    """What another run's value head says along the episodes `player` played: for each
    episode the mean of other's f(h(o_t)) over its steps and its ratio to the real discounted
    return (as value_summary's network / real). Whether a run that falls rates a balance
    another run plays as the balancing run does tells whether the two differ in what their
    values know or in what their searches do with it. The observations must be the same kind:
    the same env id, observation mode and frame stack, else ExplainError names the mismatch
    (check_readable)."""
    check_readable(player, other)
    out = []
    for ep in episodes:
        if not ep.length:
            out.append({"value_mean": math.nan, "to_real": math.nan})
            continue
        obs = np.stack([s.obs for s in ep.steps])
        vals = []
        with torch.inference_mode():
            for i in range(0, len(obs), 256):
                _, _, v = other.model.initial_inference(torch.as_tensor(obs[i:i + 256]))
                vals.append(v.float().numpy())
        mean = float(np.mean(np.concatenate(vals)))
        out.append({"value_mean": mean, "to_real": _to_real(mean, _real_mean(ep))})
    return out


def check_readable(player: Loaded, other: Loaded) -> None:
    """ExplainError unless other's value head reads the observations player's episodes hold:
    the same env id, observation mode, frame stack and frame shape."""
    a, b = player.spec, other.spec
    for what, x, y in (("env id", a.env_id, b.env_id), ("observation mode", a.obs_mode,
                       b.obs_mode), ("frame stack", a.frame_stack, b.frame_stack),
                       ("observation shape", tuple(a.frame_shape), tuple(b.frame_shape))):
        if x != y:
            raise ExplainError(f"--values-of {other.run_dir}: its {what} is {y!r}, the played "
                               f"run's {x!r}: its value head cannot read these observations")


def summary_of(episodes: list[PlayedEpisode]) -> dict[str, Any]:
    """Returns, lengths and value calibration of played episodes (what `play` prints and writes
    as JSON)."""
    rets = [ep.total_return for ep in episodes]
    return {"episodes": [{"return": ep.total_return, "length": ep.length,
                          "terminated": ep.terminated, "ended": ep.ended, **value_summary(ep)}
                         for ep in episodes],
            "return_mean": float(np.mean(rets)) if rets else math.nan,
            "length_mean": float(np.mean([ep.length for ep in episodes])) if episodes else math.nan,
            "steps": int(sum(ep.length for ep in episodes))}


def player_of(loaded: Loaded) -> Player:
    return Player(cfg=loaded.cfg, spec=loaded.spec, model=loaded.model, title=loaded.describe())


def run_play(loaded: Loaded, episodes: int = 1, seed: int = 0, video: str | Path | None = None,
             max_steps: int = 0, fps: float = 30.0, mode: str = "eval",
             search_overrides: dict[str, str] | None = None,
             readers: list[Loaded] | None = None) -> tuple[Path, Path, dict[str, Any]]:
    """Play, write the MP4 (default <run_dir>/explain/play.mp4) and the JSON beside it (same
    name, .json); (video path, JSON path, summary). search_overrides: the `--set` pairs
    already applied to loaded.cfg, recorded in the JSON. readers: other runs whose value heads
    read the episodes (values_of), each episode's `values_of` in the JSON, keyed by run dir."""
    p = player_of(loaded)
    path = Path(video) if video is not None else explain_dir(loaded.run_dir) / "play.mp4"
    played = record_play(p, episodes, seed, max_steps, mode=mode)
    summary = summary_of(played)
    for other in readers or []:
        for ep, v in zip(summary["episodes"], values_of(played, loaded, other), strict=True):
            ep.setdefault("values_of", {})[str(other.run_dir)] = v
    n = summary["steps"]
    drawer = FrameDrawer(p)
    prog = Progress(n, "play: writing video")
    t0 = time.perf_counter()
    try:
        with Mp4Writer(path, FRAME_W, FRAME_H, fps) as w:
            for i, frame in enumerate(drawer.frames(played)):
                w.write(frame)
                prog.update(i + 1, f"{i + 1}/{n} frames", force=i + 1 == n)
            codec = w.codec
    finally:
        prog.close()
        drawer.close()
    write_s = time.perf_counter() - t0
    summary.update({
        "checkpoint": str(loaded.checkpoint), "checkpoint_step": loaded.step,
        "env_id": loaded.spec.env_id, "obs_mode": loaded.spec.obs_mode,
        "model_kind": loaded.model.kind, "seed": seed, "mode": mode, "video": path.name,
        "search_overrides": dict(search_overrides or {}),
        "codec": codec,
        "fps": fps, "frame_width": FRAME_W, "frame_height": FRAME_H, "frames": n,
        "video_bytes": path.stat().st_size, "write_s_per_frame": write_s / max(n, 1)})
    js = write_json(path.with_suffix(".json"), summary)
    return path, js, summary


def eval_clip(cfg: RunConfig, spec: EnvSpec, model: Any, max_steps: int, seed: int,
              title: str) -> tuple[np.ndarray, dict[str, Any]]:
    """One greedy episode of at most max_steps decisions with a live model (the learner's or
    the evaluator's copy), drawn as `play` draws it: (frames uint8 [T, FRAME_H, FRAME_W, 3],
    summary). For `eval.video_steps`: the clip TensorBoard shows at each evaluation."""
    p = Player(cfg=cfg, spec=spec, model=model, title=title)
    played = record_play(p, 1, seed, max_steps, label="eval video")
    return clip_frames(p, played), summary_of(played)


def write_eval_video(tb: Any, cfg: RunConfig, spec: EnvSpec, model: Any, step: int,
                     seed: int, log: Any) -> float:
    """`eval.video_steps`: one more greedy episode (at most that many steps), drawn as
    `lucidzero play` draws it, into TensorBoard as `eval/video`, with its cost `eval/video_s`
    (seconds). Inline training and the evaluator role both call it. Returns the seconds."""
    t0 = time.monotonic()
    frames, summary = eval_clip(cfg, spec, model, cfg.eval.video_steps, seed,
                                title=f"{spec.env_id} ({spec.obs_mode}), learner step {step}")
    size = tb.add_video("eval/video", frames, step)
    seconds = time.monotonic() - t0
    tb.write({"learner/step": step, "eval/video_s": seconds,
              "eval/video_return": summary["return_mean"]})
    log(f"[eval] video: {len(frames)} frames, return {summary['return_mean']:.1f}, "
        f"{size / 1e6:.2f} MB GIF in {seconds:.1f} s")
    return seconds

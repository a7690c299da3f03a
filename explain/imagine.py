"""`explain imagine` (paper Fig. 2): what the dynamics model predicts.

The first frame stack of a real segment is encoded (encoder mean), then the MDN-RNN is rolled
forward under the actions that were really taken, and every imagined latent is decoded. The
mixture-mean rollout (noise=None) is the "imagined" row; extra rows are samples of the
stochastic dynamics (different noise, same actions), so the model's uncertainty is visible; the
real frames are the bottom row. Under each column: MSE and PSNR of the mixture-mean picture
against the real one, and the spread (pixel standard deviation across the samples).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from actor.mcts import draw_noise
from explain.common import (
    Episode,
    ExplainError,
    Loaded,
    StateRenderer,
    action_text,
    decode,
    explain_dir,
    mse,
    new_figure,
    newest_frames,
    note,
    play_episodes,
    psnr,
    require_decoder,
    save_figure,
    state_peak,
    wrap,
    write_json,
)
from explain.latent import component_names
from shared.models import LucidModel


@dataclass
class Rollout:
    """Decoded imagination of H steps. Step 0 is the reconstruction of the encoded stack."""

    mean: np.ndarray  # float32 [H+1, H, W, 3] or [H+1, D]: mixture-mean rollout, decoded
    samples: np.ndarray  # float32 [S, H+1, ...]: sampled rollouts (different noise), decoded
    reward_mean: np.ndarray  # float32 [H]: predicted reward (real units) of the mean rollout
    reward_samples: np.ndarray  # float32 [S, H]


@torch.no_grad()
def imagine_rollout(model: LucidModel, first_stack: np.ndarray, actions: np.ndarray,
                    samples: int, rng: np.random.Generator) -> Rollout:
    """Encode first_stack, roll the dynamics under actions [H] (mixture mean, and `samples`
    stochastic rollouts with noise from actor.mcts.draw_noise, as the search draws it)."""
    mu, _ = model.representation.encode(torch.as_tensor(first_stack[None]))
    root = model.root_from_latent(mu)
    acts = torch.as_tensor(np.asarray(actions, np.int64))
    H, S = int(acts.shape[0]), int(samples)

    def roll(state: torch.Tensor, noises: list[torch.Tensor] | None):
        lat, rew = [model.latent_of(state)], []
        for k in range(H):
            a = acts[k].expand(state.shape[0])
            state, r, _ = model.transition(state, a, None if noises is None else noises[k])
            lat.append(model.latent_of(state))
            rew.append(model.real_units(r))
        z = torch.stack(lat, 1)  # [B, H+1, L]
        dec = decode(model, z.reshape(-1, z.shape[-1]))
        r = torch.stack(rew, 1).numpy() if rew else np.zeros((state.shape[0], 0))
        return dec.reshape(state.shape[0], H + 1, *dec.shape[1:]), r.astype(np.float32)

    mean, r_mean = roll(root, None)
    if S > 0:
        noise = np.stack([draw_noise(rng, H, model.noise_dim) for _ in range(S)], 1)  # [H, S, n]
        samp, r_samp = roll(root.expand(S, -1).contiguous(),
                            [torch.as_tensor(noise[k]) for k in range(H)])
    else:
        samp = np.zeros((0, *mean.shape[1:]), np.float32)
        r_samp = np.zeros((0, H), np.float32)
    return Rollout(mean=mean[0], samples=samp, reward_mean=r_mean[0], reward_samples=r_samp)


def step_numbers(real: np.ndarray, roll: Rollout, peak: float | None) -> dict[str, list[float]]:
    """Per step: MSE and PSNR of the mixture-mean rollout against real, the spread (mean std
    across samples; 0 with fewer than 2), and each sample's MSE."""
    pk = 1.0 if peak is None else peak
    m = [mse(r, x) for r, x in zip(real, roll.mean, strict=True)]
    spread = ([float(np.mean(np.std(roll.samples[:, k].astype(np.float64), axis=0)))
               for k in range(real.shape[0])] if len(roll.samples) >= 2 else [0.0] * len(real))
    return {"mse": m, "psnr": [psnr(v, pk) for v in m], "spread": spread,
            "sample_mse": [[mse(r, x) for r, x in zip(real, s, strict=True)]
                           for s in roll.samples]}


def _show(ax, img: np.ndarray) -> None:
    ax.imshow(img if img.dtype == np.uint8 else np.clip(img, 0, 1), interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])


def imagine_figure(real: np.ndarray, roll: Rollout, actions_text: list[str], title: str,
                   peak: float | None = None, renders: dict | None = None,
                   component_names: list[str] | None = None, t0: int = 0,
                   footnote: str = "") -> Figure:
    """Imagined rows (mixture mean, then samples) above the real row; numbers under each column.

    Pixels: real uint8 [H+1, h, w, 3]. State: real float [H+1, D], drawn as component traces
    (real, mean, samples), with simulator renders above when `renders` holds uint8 images under
    "mean" [H+1], "samples" [S][H+1] and "real" [H+1].
    """
    pixels = real.ndim == 4
    n = real.shape[0]
    S = len(roll.samples)
    nums = step_numbers(real, roll, peak)
    show_images = pixels or renders is not None
    img_rows = (2 + S) if show_images else 0
    trace = not pixels
    dim = real.shape[1] if trace else 0
    trace_cols = min(dim, 6) if trace else 0
    trace_rows = int(np.ceil(dim / trace_cols)) if trace else 0
    col_w = 1.35
    width = max(7.0, col_w * n + 1.6)
    height = 1.3 * img_rows + 1.9 * trace_rows + 2.1 + (0.5 if trace and show_images else 0)
    fig = new_figure(width, height)
    fig.suptitle(title, fontsize=11)
    top = 1 - 0.75 / height
    bottom = 0.85 / height
    spacer = 0.35 if trace and show_images else 0.0  # room for the numbers under the last row
    ratios = [1.0] * img_rows + ([spacer] if spacer else []) + ([1.45 * trace_rows] if trace else [])
    outer = fig.add_gridspec(len(ratios), 1, height_ratios=ratios, hspace=0.55 if trace else 0.25,
                             left=1.25 / width, right=0.99, top=top, bottom=bottom)
    if show_images:
        src = (roll.mean, list(roll.samples), real) if pixels else (
            renders["mean"], renders["samples"], renders["real"])
        row_imgs = [src[0]] + list(src[1]) + [src[2]]
        row_names = (["imagined\n(mixture mean)"] + [f"imagined\nsample {k + 1}" for k in range(S)]
                     + ["real"])
        for r, (imgs, name) in enumerate(zip(row_imgs, row_names, strict=True)):
            sub = outer[r].subgridspec(1, n, wspace=0.08)
            for k in range(n):
                ax = fig.add_subplot(sub[0, k])
                _show(ax, imgs[k])
                if r < len(row_imgs) - 1:  # imagined pictures framed in blue, real in black
                    for sp in ax.spines.values():
                        sp.set_edgecolor("tab:blue")
                        sp.set_linewidth(1.5)
                if k == 0:
                    ax.set_ylabel(name, fontsize=8, rotation=0, ha="right", va="center",
                                  color="k" if r == len(row_imgs) - 1 else "tab:blue")
                if r == 0:
                    head = (f"t={t0} (encoded)" if k == 0 else
                            f"t={t0 + k}\nafter {actions_text[k - 1]}")
                    ax.set_title(head, fontsize=6.5)
                if r == len(row_imgs) - 1:
                    ax.set_xlabel(f"MSE {nums['mse'][k]:.4f}\nPSNR {nums['psnr'][k]:.1f} dB\n"
                                  f"spread {nums['spread'][k]:.2g}", fontsize=7)
    if trace:
        sub = outer[-1].subgridspec(trace_rows, trace_cols, hspace=0.6, wspace=0.35)
        names = component_names or [f"s{j}" for j in range(dim)]
        steps = np.arange(t0, t0 + n)
        for j in range(dim):
            ax = fig.add_subplot(sub[j // trace_cols, j % trace_cols])
            for s in range(S):
                ax.plot(steps, roll.samples[s, :, j], color="tab:orange", alpha=0.5, lw=0.8,
                        label="imagined samples" if s == 0 else None)
            ax.plot(steps, roll.mean[:, j], "--", color="tab:blue", lw=1.2,
                    label="imagined (mixture mean)")
            ax.plot(steps, real[:, j], color="k", lw=1.2, label="real")
            ax.set_title(names[j], fontsize=7)
            ax.tick_params(labelsize=6)
            if j // trace_cols == trace_rows - 1:
                ax.set_xlabel("env step", fontsize=7)
            if j == 0:
                ax.legend(fontsize=6, loc="best")
        if not show_images:
            fig.text(0.5, bottom * 0.3, "per-step MSE: " + " ".join(
                f"{v:.3g}" for v in nums["mse"]), ha="center", fontsize=7)
    if footnote:
        fig.text(0.01, 0.005, wrap(footnote, width), fontsize=7, color="0.3", ha="left",
                 va="bottom")
    return fig


def choose_segment(episodes: list[Episode], horizon: int, start: int) -> tuple[int, int, int]:
    """(episode, t0, horizon): the longest episode, from `start` (clamped), horizon cut to fit."""
    e = int(np.argmax([ep.length for ep in episodes]))
    length = episodes[e].length
    t0 = max(0, min(start, length - 1))
    h = min(horizon, length - t0)
    if h < horizon:
        note(f"imagine: the longest episode played has {length} steps; horizon {horizon} "
             f"shortened to {h} (play more --steps, or --policy random)")
    return e, t0, h


def run_imagine(loaded: Loaded, horizon: int = 10, dyn_samples: int = 3, steps: int = 200,
                start: int = 0, policy: str = "search", seed: int = 0,
                render_size: int = 96) -> list[Path]:
    """Play, pick a segment, imagine it; write imagine.png, .json and .npz; return the paths."""
    require_decoder(loaded, "imagine")
    episodes = play_episodes(loaded, steps, policy, seed, label="explain imagine: playing")
    e, t0, h = choose_segment(episodes, horizon, start)
    ep = episodes[e]
    if h < 1:
        raise ExplainError("explain imagine: the episode played has no transition to imagine")
    actions = ep.actions[t0:t0 + h]
    roll = imagine_rollout(loaded.model, ep.stacks[t0], actions, dyn_samples,
                           np.random.default_rng(seed))
    real = newest_frames(ep.stacks[t0:t0 + h + 1])
    pixels = loaded.spec.obs_mode == "pixels"
    peak = None if pixels else state_peak(real)
    texts = [action_text(loaded.spec, a) for a in actions]
    renders = None
    names = None
    footnote = (f"Episode {e}, steps {t0}..{t0 + h}: the stack at t={t0} is encoded; the dynamics "
                f"run under the actions really taken (column titles: actuator values). Spread = "
                f"mean {'pixel' if pixels else 'component'} std across the {dyn_samples} samples.")
    if not pixels:
        renderer = StateRenderer(loaded, render_size)
        names = component_names(renderer, real.shape[1])
        if renderer.mappable:
            qp = ep.qpos[t0:t0 + h + 1]
            renders = {"mean": [renderer.render_obs(x, q) for x, q in zip(roll.mean, qp, strict=True)],
                       "samples": [[renderer.render_obs(x, q) for x, q in zip(s, qp, strict=True)]
                                   for s in roll.samples],
                       "real": [renderer.render_sim(q, v) for q, v in
                                zip(qp, ep.qvel[t0:t0 + h + 1], strict=True)]}
            footnote += " Imagined states are put into the simulator and rendered."
        else:
            footnote += " " + renderer.why_not + "."
        renderer.close()
        footnote += " MSE on raw state values; PSNR peak = range of the real values."
    title = (f"Imagined trajectory (paper Fig. 2): dynamics rolled from one encoding -- "
             f"{loaded.describe()}")
    fig = imagine_figure(real, roll, texts, title, peak, renders, names, t0, footnote)
    out = explain_dir(loaded.run_dir)
    paths = save_figure(fig, out / "imagine", svg=False)
    nums = step_numbers(real, roll, peak)
    np.savez_compressed(out / "imagine.npz", real=real, imagined=roll.mean.astype(np.float32),
                        samples=roll.samples.astype(np.float32), actions=actions,
                        real_rewards=ep.rewards[t0:t0 + h], imagined_rewards=roll.reward_mean)
    paths.append(out / "imagine.npz")
    paths.append(write_json(out / "imagine.json", {
        "figure": "imagine", "checkpoint": str(loaded.checkpoint), "learner_step": loaded.step,
        "env_id": loaded.spec.env_id, "obs_mode": loaded.spec.obs_mode, "policy": policy,
        "episode": e, "t0": t0, "horizon": h, "dyn_samples": dyn_samples,
        "actions": [int(a) for a in actions],
        "actuator_values": [loaded.spec.action_values(int(a)).tolist() for a in actions],
        "psnr_peak": 1.0 if pixels else peak,
        "steps": [{"t": t0 + k, "mse": nums["mse"][k], "psnr": nums["psnr"][k],
                   "spread": nums["spread"][k],
                   "sample_mse": [s[k] for s in nums["sample_mse"]]} for k in range(h + 1)],
        "real_rewards": ep.rewards[t0:t0 + h].tolist(),
        "imagined_rewards": roll.reward_mean.tolist(),
        "rendered_in_simulator": renders is not None}))
    return paths

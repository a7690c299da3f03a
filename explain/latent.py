"""`explain latent` (paper Fig. 1): what the representation keeps of an observation.

States of an episode played with the checkpoint are encoded by the VAE, and the mean of the
encoding is decoded again: real frames are shown beside their reconstructions, with the
reconstruction error under each pair. For state observations the real state and the
reconstructed state are both put into the simulator and rendered (where the observation maps to
qpos), with a bar chart of the components underneath.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from explain.common import (
    Loaded,
    StateRenderer,
    decode,
    explain_dir,
    mse,
    new_figure,
    newest_frames,
    play_episodes,
    psnr,
    require_decoder,
    save_figure,
    state_peak,
    wrap,
    write_json,
)
from shared.models import LucidModel


@torch.no_grad()
def reconstruct(model: LucidModel, stacks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(real newest frames, reconstructions) of network inputs stacks [N, ...]: real is uint8
    [N, H, W, 3] or float32 [N, D]; the reconstruction decodes the encoder mean (float32)."""
    mu, _ = model.representation.encode(torch.as_tensor(stacks))
    return newest_frames(stacks), decode(model, mu)


# Burda, Grosse & Salakhutdinov (2016): a latent unit is active where the variance of its
# posterior mean across observations exceeds 0.01; the others carry (almost) nothing
ACTIVE_THRESHOLD = 0.01


@torch.no_grad()
def latent_usage(model: LucidModel, stacks: np.ndarray, seed: int = 0
                 ) -> tuple[dict, dict[str, np.ndarray]]:
    """How much of the latent the encoder uses on these network inputs [N, ...], and what the
    heads' training inputs lose by being samples: per latent dimension the mean KL to the
    N(0, 1) prior (nats), the variance across inputs of the posterior mean (Burda's activity),
    the mean posterior standard deviation; the reconstruction MSE of decoding the mean and of
    decoding one sample (seeded). Returns (numbers for the JSON, arrays mu/logvar [N, L])."""
    mu, logvar = model.representation.encode(torch.as_tensor(stacks))
    mu, logvar = mu.double(), logvar.double()
    kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)  # [N, L], closed form per dimension
    activity = mu.var(0, unbiased=False)
    sd = (0.5 * logvar).exp()
    gen = torch.Generator().manual_seed(seed)
    z = mu + sd * torch.randn(mu.shape, generator=gen, dtype=mu.dtype)
    real = newest_frames(stacks)
    mean_mse = [mse(r, x) for r, x in zip(real, decode(model, mu.float()), strict=True)]
    sample_mse = [mse(r, x) for r, x in zip(real, decode(model, z.float()), strict=True)]
    active = activity > ACTIVE_THRESHOLD
    return {
        "states": int(mu.shape[0]), "latent_dim": int(mu.shape[1]),
        "active_dims": int(active.sum()), "active_threshold": ACTIVE_THRESHOLD,
        "kl_nats": float(kl.sum(1).mean()),
        "kl_nats_per_dim": kl.mean(0).tolist(),
        "mean_variance_per_dim": activity.tolist(),
        "posterior_sd_per_dim": sd.mean(0).tolist(),
        "mean_mse": float(np.mean(mean_mse)), "sample_mse": float(np.mean(sample_mse)),
        "sample_seed": int(seed),
    }, {"mu": mu.float().numpy(), "logvar": logvar.float().numpy()}


def usage_text(u: dict) -> str:
    """One line for the figure: the numbers of latent_usage()."""
    return (f"Latent usage over the episode's {u['states']} inputs: {u['active_dims']} of "
            f"{u['latent_dim']} dimensions active (variance of the encoder mean across inputs > "
            f"{u['active_threshold']}), KL to the prior {u['kl_nats']:.1f} nats; decoding a "
            f"sample of the encoding (what train.root_latent=sample trains the heads on) gives "
            f"MSE {u['sample_mse']:.4g} against {u['mean_mse']:.4g} for the mean.")


def errors(real: np.ndarray, recon: np.ndarray, peak: float | None) -> tuple[list[float], list[float]]:
    """Per-sample MSE and PSNR (images in [0, 1], peak 1; state vectors with the given peak)."""
    m = [mse(r, x) for r, x in zip(real, recon, strict=True)]
    return m, [psnr(v, 1.0 if peak is None else peak) for v in m]


def _show(ax, img: np.ndarray) -> None:
    ax.imshow(np.clip(img, 0, 1) if img.dtype != np.uint8 else img, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])


def latent_figure(real: np.ndarray, recon: np.ndarray, labels: list[str], title: str,
                  peak: float | None = None, real_img: list | None = None,
                  recon_img: list | None = None, component_names: list[str] | None = None,
                  footnote: str = "") -> Figure:
    """Real (top) vs reconstruction (below) per column, MSE and PSNR under each pair.

    Pixels: real uint8 [N, H, W, 3], recon float [N, H, W, 3]. State: real/recon [N, D] drawn as
    bars (real vs reconstructed per component), with simulator renders real_img / recon_img above
    when given.
    """
    n = len(real)
    pixels = real.ndim == 4
    m, p = errors(real, recon, peak)
    rendered = not pixels and real_img is not None and recon_img is not None
    rows = 3 if pixels else (3 if rendered else 1)
    col_w = 1.7 if pixels or rendered else max(1.7, 0.28 * real.shape[1] + 0.6)
    heights = [1.0, 1.0, 1.0] if pixels else ([1.0, 1.0, 1.1] if rendered else [1.3])
    width = max(6.0, col_w * n + 1.2)
    height = 1.55 * sum(heights) + (1.5 if pixels else 2.0)
    fig = new_figure(width, height)
    gs = fig.add_gridspec(rows, n, height_ratios=heights, hspace=0.5, wspace=0.12,
                          left=1.0 / width, right=0.99, top=1 - 0.8 / height,
                          bottom=(0.55 if pixels else 1.1) / height)
    fig.suptitle(title, fontsize=11)
    unit = "" if pixels else f" (PSNR peak {peak:.3g})"
    fig.text(0.5, 1 - 0.5 / height, f"mean MSE {np.mean(m):.4g}   mean PSNR {np.mean(p):.1f} dB{unit}",
             ha="center", fontsize=9)
    for i in range(n):
        err = f"MSE {m[i]:.4f}\nPSNR {p[i]:.1f} dB"
        if pixels or rendered:
            top = fig.add_subplot(gs[0, i])
            bot = fig.add_subplot(gs[1, i])
            _show(top, real[i] if pixels else real_img[i])
            _show(bot, recon[i] if pixels else recon_img[i])
            top.set_title(labels[i], fontsize=8)
            if pixels:
                diff = fig.add_subplot(gs[2, i])
                err_img = np.abs(real[i].astype(np.float64) / 255.0 - recon[i]).mean(-1)
                diff.imshow(err_img, cmap="magma", vmin=0.0, vmax=0.5, interpolation="nearest")
                diff.set_xticks([])
                diff.set_yticks([])
                diff.set_xlabel(err, fontsize=8)
                if i == 0:
                    diff.set_ylabel("|real - recon|\n(0 black, 0.5+ white)", fontsize=8)
            else:
                bot.set_xlabel(err, fontsize=8)
            if i == 0:
                top.set_ylabel("real" + ("" if pixels else "\n(simulator)"), fontsize=9)
                bot.set_ylabel("reconstruction" + ("" if pixels else "\n(in simulator)"),
                               fontsize=9)
        if not pixels:
            ax = fig.add_subplot(gs[rows - 1, i])
            d = real.shape[1]
            x = np.arange(d)
            ax.bar(x - 0.2, real[i], 0.4, label="real", color="tab:blue")
            ax.bar(x + 0.2, recon[i], 0.4, label="reconstructed", color="tab:orange")
            names = component_names or [f"s{j}" for j in range(d)]
            ax.set_xticks(x)
            ax.set_xticklabels(names, rotation=90, fontsize=6)
            ax.tick_params(axis="y", labelsize=6)
            ax.axhline(0, color="k", lw=0.5)
            if rendered:
                ax.set_title("state components", fontsize=7)
            else:
                ax.set_title(labels[i], fontsize=8)
                ax.set_xlabel(err, fontsize=8)
            if i == 0:
                ax.set_ylabel("value", fontsize=8)
                fig.legend(*ax.get_legend_handles_labels(), loc="upper right", fontsize=8,
                           ncol=2, title="state components (bars)", title_fontsize=8)
    if footnote:
        fig.text(0.01, 0.01, wrap(footnote, width), fontsize=7, color="0.3", ha="left",
                 va="bottom")
    return fig


def component_names(renderer: StateRenderer | None, dim: int) -> list[str]:
    """qpos[i] / qvel[j] names when the observation is [qpos[k:], qvel], else obs[i]."""
    if renderer is None or not renderer.mappable:
        return [f"obs[{j}]" for j in range(dim)]
    k = renderer.excluded or 0
    npos = renderer.nq - k
    return [f"qpos[{k + j}]" for j in range(npos)] + [f"qvel[{j}]" for j in range(dim - npos)]


def run_latent(loaded: Loaded, samples: int = 8, steps: int = 200, policy: str = "search",
               seed: int = 0, render_size: int = 128) -> list[Path]:
    """Play `steps` steps, pick `samples` states evenly, draw them; return the files written."""
    require_decoder(loaded, "latent")
    episodes = play_episodes(loaded, steps, policy, seed, label="explain latent: playing")
    rows = [(e, t) for e, ep in enumerate(episodes) for t in range(ep.length + 1)]
    pick = np.unique(np.linspace(0, len(rows) - 1, min(samples, len(rows))).round().astype(int))
    chosen = [rows[i] for i in pick]
    stacks = np.stack([episodes[e].stacks[t] for e, t in chosen])
    real, recon = reconstruct(loaded.model, stacks)
    pixels = loaded.spec.obs_mode == "pixels"
    peak = None if pixels else state_peak(real)
    labels = [f"episode {e}, t={t}" for e, t in chosen]
    extra: dict = {}
    footnote = ("Reconstruction = decoder(encoder mean) of the frame stack; it shows the newest "
                "frame. MSE on pixel values in [0, 1]; PSNR = 10 log10(1/MSE).")
    renderer = None
    if not pixels:
        renderer = StateRenderer(loaded, render_size)
        footnote = ("Reconstruction = decoder(encoder mean) of the state vector. MSE on the raw "
                    "state values; PSNR peak = range of the real values shown.")
        if renderer.mappable:
            real_img, recon_img = [], []
            for (e, t), r in zip(chosen, recon, strict=True):
                qpos, qvel = episodes[e].qpos[t], episodes[e].qvel[t]
                real_img.append(renderer.render_sim(qpos, qvel))
                recon_img.append(renderer.render_obs(r, qpos))
            extra = {"real_img": real_img, "recon_img": recon_img}
            footnote += (" Both states are put into the simulator (set_state) and rendered; "
                         "positions the observation leaves out come from the real state.")
        else:
            footnote += " " + renderer.why_not + "."
    all_stacks = np.concatenate([ep.stacks for ep in episodes])
    usage, usage_arrays = latent_usage(loaded.model, all_stacks, seed)
    footnote += " " + usage_text(usage)
    title = f"Latent view (paper Fig. 1): real vs VAE reconstruction -- {loaded.describe()}"
    names = component_names(renderer, real.shape[1]) if not pixels else None
    fig = latent_figure(real, recon, labels, title, peak, component_names=names,
                        footnote=footnote, **extra)
    if renderer is not None:
        renderer.close()
    out = explain_dir(loaded.run_dir)
    paths = save_figure(fig, out / "latent", svg=False)
    m, p = errors(real, recon, peak)
    arrays = {"real": real, "recon": recon.astype(np.float32), "stacks": all_stacks,
              **usage_arrays}
    if extra:
        arrays.update(real_render=np.stack(extra["real_img"]),
                      recon_render=np.stack(extra["recon_img"]))
    np.savez_compressed(out / "latent.npz", **arrays)
    paths.append(out / "latent.npz")
    paths.append(write_json(out / "latent.json", {
        "figure": "latent", "checkpoint": str(loaded.checkpoint), "learner_step": loaded.step,
        "env_id": loaded.spec.env_id, "obs_mode": loaded.spec.obs_mode, "policy": policy,
        "error_space": "pixels in [0, 1]" if pixels else "raw state values",
        "psnr_peak": 1.0 if pixels else peak,
        "samples": [{"episode": e, "t": t, "mse": mi, "psnr": pi}
                    for (e, t), mi, pi in zip(chosen, m, p, strict=True)],
        "mean_mse": float(np.mean(m)), "mean_psnr": float(np.mean(p)),
        "rendered_in_simulator": bool(extra), "usage": usage}))
    return paths

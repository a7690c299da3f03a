"""`explain curves` (paper Fig. 5): test reward against training progress, one run or several.

Greedy test episodes are read from `eval.csv` (shared.metrics.EvalRecord rows, written by inline
training and by the distributed runtime's evaluator alike). The maximum test reward (the paper's
measure) is the solid line, the mean dashed, the band spans min..max; where the run also played
episodes with no search (eval.prior_episodes: the policy head's most probable actions) their mean
is dotted, so the gap between dashed and dotted is what the search adds. x is the learner step
(left) and environment steps (right). Runs written before eval.csv had an env_steps column take
their env steps from metrics.csv's (learner/step, actor/env_steps) pairs, interpolated.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from explain.common import ExplainError, explain_dir, new_figure, save_figure, wrap, write_json


@dataclass
class Curve:
    """Test returns of one run, one entry per evaluation, sorted by learner step."""

    label: str
    run_dir: str
    source: str  # "eval.csv"
    learner_step: np.ndarray  # float64 [E]
    env_steps: np.ndarray | None  # float64 [E], or None when unknown
    mean: np.ndarray  # float64 [E]
    max: np.ndarray
    min: np.ndarray
    prior_mean: np.ndarray | None = None  # float64 [E]: the no-search episodes' mean; None: none


def _float(v: str | None) -> float:
    try:
        x = float(v) if v not in (None, "") else math.nan
    except ValueError:
        return math.nan
    return x


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def run_label(run_dir: Path) -> str:
    """`preset / model kind (obs mode)` from config.json, e.g. `hopper / muzero (pixels)`."""
    try:
        cfg = json.loads((run_dir / "config.json").read_text())["config"]
        return f"{cfg['preset']} / {cfg['model']['kind']} ({cfg['env']['obs_mode']})"
    except (OSError, KeyError, ValueError):
        return run_dir.name


def read_curve(run_dir: str | Path, label: str | None = None) -> Curve | None:
    """The run's evaluations from eval.csv, or None if it has none."""
    run_dir = Path(run_dir)
    ev = [r for r in _rows(run_dir / "eval.csv") if math.isfinite(_float(r.get("return_max")))]
    if not ev:
        return None
    step = np.array([_float(r.get("learner_step")) for r in ev])
    mean = np.array([_float(r.get("return_mean")) for r in ev])
    mx = np.array([_float(r.get("return_max")) for r in ev])
    mn = np.array([_float(r.get("return_min")) for r in ev])
    prior = np.array([_float(r.get("prior_return_mean")) for r in ev])
    env: np.ndarray | None = np.array([_float(r.get("env_steps")) for r in ev])
    if not np.isfinite(env).all():  # an older run: interpolate from metrics.csv
        pairs = sorted({(_float(r.get("learner/step")), _float(r.get("actor/env_steps")))
                        for r in _rows(run_dir / "metrics.csv")}, key=lambda p: p[0])
        pairs = [(s, e) for s, e in pairs if math.isfinite(s) and math.isfinite(e)]
        env = None
        if len(pairs) >= 2 and max(e for _, e in pairs) > 0:
            xs, es = np.array(pairs).T
            env = np.interp(step, xs, es)
    order = np.argsort(step, kind="stable")
    return Curve(label=label or run_label(run_dir), run_dir=str(run_dir), source="eval.csv",
                 learner_step=step[order], env_steps=None if env is None else env[order],
                 mean=mean[order], max=mx[order], min=mn[order],
                 prior_mean=prior[order] if np.isfinite(prior).any() else None)


def curves_figure(curves: list[Curve], title: str) -> Figure:
    """Two panels: test reward vs learner step and vs env steps; one colour per run."""
    fig = new_figure(12.0, 4.8)
    axes = fig.subplots(1, 2)
    fig.subplots_adjust(left=0.07, right=0.99, top=0.86, bottom=0.2, wspace=0.18)
    fig.suptitle(title, fontsize=11)
    # matplotlib's ten tab colours: up to ten runs without a colour drawn twice
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
              "tab:pink", "tab:gray", "tab:olive", "tab:cyan"]
    missing_env = []
    for k, c in enumerate(curves):
        col = colors[k % len(colors)]
        for ax, x in ((axes[0], c.learner_step), (axes[1], c.env_steps)):
            if x is None:
                continue
            ax.fill_between(x, c.min, c.max, color=col, alpha=0.12, lw=0)
            ax.plot(x, c.max, "-o", color=col, ms=3, lw=1.6, label=f"{c.label}: max")
            ax.plot(x, c.mean, "--", color=col, lw=1.2, label=f"{c.label}: mean")
            if c.prior_mean is not None:
                ax.plot(x, c.prior_mean, ":", color=col, lw=1.4,
                        label=f"{c.label}: mean with no search")
        if c.env_steps is None:
            missing_env.append(c.label)
    axes[0].set_xlabel("learner step (updates)")
    axes[1].set_xlabel("environment steps")
    for ax in axes:
        ax.set_ylabel("test episode return")
        ax.grid(alpha=0.3)
    axes[0].set_title("against training step", fontsize=9)
    axes[1].set_title("against environment steps", fontsize=9)
    axes[0].legend(fontsize=7, loc="best")
    if missing_env:
        axes[1].text(0.5, 0.02, "no env steps recorded for: " + ", ".join(missing_env),
                     transform=axes[1].transAxes, ha="center", fontsize=7, color="0.4")
    fig.text(0.01, 0.015, wrap("Greedy test episodes (no root noise, temperature 0). Solid: "
                               "maximum test return per evaluation (paper Fig. 5); dashed: mean; "
                               "band: min..max; dotted (where played): mean of episodes with no "
                               "search, the policy head's most probable actions. Sources: "
                               + "; ".join(f"{c.label} <- {c.source}" for c in curves), 12.0),
             fontsize=7, color="0.3")
    return fig


def run_curves(run_dirs: list[str | Path], out_dir: str | Path | None = None,
               labels: list[str] | None = None) -> list[Path]:
    """Overlay the runs' test curves; write curves.{png,svg,json} into out_dir (default: the
    first run's explain/ folder)."""
    curves, empty = [], []
    for i, d in enumerate(run_dirs):
        c = read_curve(d, labels[i] if labels and i < len(labels) else None)
        (curves if c is not None else empty).append(c if c is not None else str(d))
    if not curves:
        raise ExplainError("explain curves: no evaluation rows in " + ", ".join(map(str, run_dirs))
                           + " (eval.csv)")
    seen: dict[str, int] = {}
    for c in curves:  # two runs of the same preset and kind: tell them apart by folder
        seen[c.label] = seen.get(c.label, 0) + 1
    for c in curves:
        if seen[c.label] > 1:
            c.label = f"{c.label} [{Path(c.run_dir).name}]"
    title = "Test reward during training" + ("" if len(curves) == 1 else
                                             f" -- {len(curves)} runs")
    if empty:
        title += f" (no evaluations yet: {', '.join(Path(e).name for e in empty)})"
    fig = curves_figure(curves, title)
    out = Path(out_dir) if out_dir else explain_dir(run_dirs[0])
    out.mkdir(parents=True, exist_ok=True)
    paths = save_figure(fig, out / "curves")
    paths.append(write_json(out / "curves.json", {"figure": "curves", "runs": [
        {"label": c.label, "run_dir": c.run_dir, "source": c.source,
         "learner_step": c.learner_step, "env_steps": c.env_steps, "return_mean": c.mean,
         "return_max": c.max, "return_min": c.min, "prior_return_mean": c.prior_mean}
        for c in curves], "runs_without_evals": empty}))
    return paths

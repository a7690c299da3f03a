"""Metrics: one CSV per run (wide, fixed columns) and plain log lines.

Keys are namespaced (`learner/loss/value`, `actor/episode_return`, `eval/return_max`,
`perf/env_steps_per_s`). A row that lacks a key leaves its cell empty.
"""

from __future__ import annotations

import csv
import io
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from PIL import Image

from shared.logs import say

CSV_COLUMNS = [
    "wall_s", "phase", "learner/step", "actor/env_steps", "actor/episodes",
    "actor/episode_return",
    "learner/loss/total", "learner/loss/latent_nll", "learner/loss/reward", "learner/loss/value",
    "learner/loss/policy", "learner/loss/recon", "learner/loss/kl", "learner/loss/consistency",
    "learner/grad_norm", "learner/policy_lag", "replay/transitions",
    "perf/env_steps_per_s", "perf/updates_per_s", "perf/search_frac",
]


class MetricsWriter:
    """Appends rows to <run_dir>/metrics.csv (header written once; resumes append)."""

    def __init__(self, run_dir: str | Path, columns: list[str] | None = None) -> None:
        self.path = Path(run_dir) / "metrics.csv"
        self.columns = columns or CSV_COLUMNS
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        if not new:  # a resumed run appends under the header its file already has
            with open(self.path, newline="") as f:
                header = next(csv.reader(f), None)
            if header:
                self.columns = header
        self._f = open(self.path, "a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=self.columns, extrasaction="ignore")
        if new:
            self._w.writeheader()
            self._f.flush()

    def write(self, row: dict[str, Any]) -> None:
        clean = {}
        for k, v in row.items():
            if isinstance(v, float):
                clean[k] = "" if not math.isfinite(v) else f"{v:.6g}"
            else:
                clean[k] = v
        self._w.writerow(clean)
        self._f.flush()

    def close(self) -> None:
        self._f.close()


EVAL_COLUMNS = ["weights_version", "learner_step", "env_steps", "return_mean", "return_max",
                "return_min", "episodes", "wall_s", "eval_s", "time_unix", "prior_return_mean"]


def eval_seed(index: int) -> int:
    """The seed of evaluation number `index` (0-based) of a run: its episodes start there (one
    seed per episode from it), and so do its no-search episodes and its video, inline and in the
    evaluator role alike, so that each evaluation plays the same starts with and without search."""
    return 10_000 + 97 * index


@dataclass(frozen=True)
class EvalRecord:
    """One evaluation: greedy test episodes (no root noise, temperature 0) with one weights
    version. Written by inline training and by the evaluator role alike, one row of
    <run_dir>/eval.csv each (the paper's test reward against training step, Fig. 5)."""

    weights_version: int
    learner_step: int
    env_steps: float  # env steps of the run when these weights were published
    return_mean: float
    return_max: float
    return_min: float
    episodes: int
    wall_s: float  # run wall time (inline) or evaluator time since its start (distributed)
    eval_s: float  # how long the episodes took (with the prior's)
    time_unix: float
    # the mean return of the episodes played with no search (eval.prior_episodes), NaN: none
    prior_return_mean: float = float("nan")

    @staticmethod
    def of(returns: list[float], *, weights_version: int, learner_step: int, env_steps: float,
           wall_s: float, eval_s: float, prior_returns: list[float] | None = None) -> EvalRecord:
        prior = float(sum(prior_returns) / len(prior_returns)) if prior_returns else float("nan")
        return EvalRecord(weights_version=int(weights_version), learner_step=int(learner_step),
                          env_steps=float(env_steps), return_mean=float(sum(returns) / len(returns)),
                          return_max=float(max(returns)), return_min=float(min(returns)),
                          episodes=len(returns), wall_s=float(wall_s), eval_s=float(eval_s),
                          time_unix=round(time.time(), 3), prior_return_mean=prior)

    @staticmethod
    def from_row(row: dict[str, str]) -> EvalRecord:
        """Back from an eval.csv row (KeyError / ValueError if incomplete). Rows written before
        eval.csv had an env_steps or a prior_return_mean column read them as NaN."""
        ints = ("weights_version", "learner_step", "episodes")
        optional = ("env_steps", "prior_return_mean")
        return EvalRecord(**{k: int(float(row[k])) if k in ints else
                             float(row.get(k) or "nan") if k in optional else float(row[k])
                             for k in EVAL_COLUMNS})

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def tensorboard_row(self) -> dict[str, Any]:
        """eval/* scalars at the record's learner step."""
        keys = ("return_mean", "return_max", "return_min", "weights_version") + \
            (("prior_return_mean",) if self.prior_return_mean == self.prior_return_mean else ())
        return {"learner/step": self.learner_step,
                **{f"eval/{k}": getattr(self, k) for k in keys}}


class EvalWriter:
    """Appends EvalRecords to <run_dir>/eval.csv (header once; a resumed run appends)."""

    def __init__(self, run_dir: str | Path) -> None:
        self.path = Path(run_dir) / "eval.csv"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        columns = EVAL_COLUMNS
        if not new:  # a resumed run appends under the header its file already has
            with open(self.path, newline="") as f:
                columns = next(csv.reader(f), None) or EVAL_COLUMNS
        self._f = open(self.path, "a", newline="")
        self._w = csv.DictWriter(self._f, fieldnames=columns, extrasaction="ignore")
        if new:
            self._w.writeheader()
            self._f.flush()

    def write(self, rec: EvalRecord) -> None:
        self._w.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else
                              f"{v:.10g}" if isinstance(v, float) else v)
                          for k, v in rec.as_dict().items()})
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class TensorBoardWriter:
    """The same rows into TensorBoard event files under `log_dir` (<run_dir>/tb): every
    numeric value of a row becomes a scalar under its key (`learner/loss/value`, ...), at the
    row's `learner/step`. torch.utils.tensorboard's SummaryWriter; images as uint8 HWC.
    Rows without a step, strings and non-finite values are skipped."""

    def __init__(self, log_dir: str | Path, step_key: str = "learner/step",
                 flush_secs: int = 10) -> None:
        # torch and TensorBoard (slow to import) only where TensorBoard is written: the CSV side
        # of this module is used without torch too (bench.procs.read_metrics, Progress)
        from torch.utils.tensorboard import SummaryWriter

        self.step_key = step_key
        self.writer = SummaryWriter(str(log_dir), flush_secs=flush_secs)

    def write(self, row: dict[str, Any]) -> None:
        step = row.get(self.step_key)
        if step is None or step == "":
            return
        step = int(step)
        wall = time.time()
        for key, value in row.items():
            if key == self.step_key or isinstance(value, (bool, str)) or value is None:
                continue
            try:
                v = float(value)
            except (TypeError, ValueError):
                continue
            if math.isfinite(v):
                self.writer.add_scalar(key, v, step, walltime=wall)

    def add_images(self, images: dict[str, Any], step: int) -> None:
        for tag, img in images.items():
            self.writer.add_image(tag, img, int(step), dataformats="HWC")

    def add_video(self, tag: str, frames: Any, step: int, fps: float = 30.0) -> int:
        """A clip (uint8 [T, H, W, 3]) as TensorBoard's video record: an animated GIF in an
        image summary, shown in the Images tab. That is what SummaryWriter.add_video writes,
        but it encodes with moviepy, which this project does not install; Pillow (matplotlib's
        image library) encodes the same GIF here. Returns the GIF's size in bytes."""
        from tensorboard.compat.proto.summary_pb2 import Summary  # TensorBoard: as in __init__

        data = gif_bytes(frames, fps)
        _, h, w, c = frames.shape
        image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=data)
        self.writer._get_file_writer().add_summary(
            Summary(value=[Summary.Value(tag=tag, image=image)]), int(step), time.time())
        return len(data)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def gif_bytes(frames: Any, fps: float) -> bytes:
    """A looping animated GIF of RGB uint8 frames [T, H, W, 3] (Pillow)."""
    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(20, int(round(1000 / fps))), loop=0)
    return buf.getvalue()


class TeeWriter:
    """Rows to several writers (the CSV and TensorBoard): `write` and `close` go to each."""

    def __init__(self, *writers: Any) -> None:
        self.writers = writers

    def write(self, row: dict[str, Any]) -> None:
        for w in self.writers:
            w.write(row)

    def close(self) -> None:
        for w in self.writers:
            w.close()


def read_metrics(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class Progress:
    """Progress with a time-left estimate: a rewritten line on a terminal, plain lines otherwise."""

    def __init__(self, total: float, label: str, every_s: float = 10.0) -> None:
        self.total, self.label, self.every_s = total, label, every_s
        self.t0 = time.time()
        self.last = 0.0
        self.tty = sys.stderr.isatty()

    def update(self, done: float, extra: str = "", force: bool = False) -> None:
        now = time.time()
        if not force and now - self.last < (0.5 if self.tty else self.every_s):
            return
        self.last = now
        el = now - self.t0
        frac = min(done / self.total, 1.0) if self.total > 0 else 0.0
        eta = el * (1 - frac) / frac if frac > 0 else float("nan")
        eta_s = f"{eta / 60:.1f} min left" if math.isfinite(eta) else "estimating"
        msg = f"{self.label}: {100 * frac:5.1f}% {el / 60:.1f} min, {eta_s} {extra}"
        if self.tty:
            print("\r" + msg[:200].ljust(120), end="", file=sys.stderr, flush=True)
        else:
            say(msg)

    def close(self) -> None:
        if self.tty:
            print(file=sys.stderr)

"""Benchmark: what `eval.video_steps` costs a run. Prints JSON.

    python -m bench.video --run-dir D [--steps 200] [--repeats 2]

With the run's latest checkpoint it makes the evaluation's clip (one greedy episode of at most
--steps decisions, drawn as `lucidzero play` draws it, GIF-encoded into a scratch TensorBoard
directory) and times it; the run's own eval.csv gives the wall time between its evaluations
(median), so `share_of_run` is the clip's seconds over that gap: what the flag would add to that
run. The gap was measured when the run ran, under whatever else shared the cores then.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from explain.common import load_run  # noqa: E402
from explain.play import write_eval_video  # noqa: E402
from shared.metrics import TensorBoardWriter  # noqa: E402


def bench_video(run_dir: str, steps: int = 200, repeats: int = 2) -> dict[str, Any]:
    torch.set_num_threads(1)
    loaded = load_run(run_dir)
    cfg = replace(loaded.cfg, eval=replace(loaded.cfg.eval, video_steps=int(steps)))
    seconds, sizes = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tb = TensorBoardWriter(Path(tmp) / "tb")
        for i in range(repeats):
            seconds.append(write_eval_video(tb, cfg, loaded.spec, loaded.model, i, seed=10_000 + i,
                                            log=lambda s: None))
            tb.flush()
        tb.close()
        sizes = [p.stat().st_size for p in (Path(tmp) / "tb").iterdir()]
    gaps, evals = [], []
    path = Path(run_dir) / "eval.csv"
    if path.is_file():
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        wall = [float(r["wall_s"]) for r in rows]
        gaps = list(np.diff(wall))
        evals = [float(r["eval_s"]) for r in rows]
    gap = float(np.median(gaps)) if gaps else float("nan")
    video_s = float(np.median(seconds))
    return {"run_dir": str(run_dir), "env_id": loaded.spec.env_id, "obs_mode": loaded.spec.obs_mode,
            "video_steps": steps, "video_s": video_s, "video_s_all": seconds,
            "tb_bytes_per_clip": int(sum(sizes) / max(repeats, 1)),
            "eval_every_updates": loaded.cfg.eval.every_updates,
            "eval_gap_s_median": gap, "eval_s_median": float(np.median(evals)) if evals else None,
            "share_of_run": video_s / gap if gaps else None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--run-dir", required=True)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=2)
    a = p.parse_args()
    print(json.dumps(bench_video(a.run_dir, a.steps, a.repeats)))


if __name__ == "__main__":
    main()

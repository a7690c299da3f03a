"""`lucidzero explain`: pictures of what a checkpoint believes (paper Figs. 1, 2, 3 and 5).

    lucidzero explain latent  --run-dir D [--checkpoint F] [--samples 8] [--steps 200]
    lucidzero explain imagine --run-dir D [--horizon 10] [--dyn-samples 3] [--start T]
    lucidzero explain tree    --run-dir D [--step K] [--simulations 300] [--top-k 3]
    lucidzero explain ranking --run-dir D [--samples 10] [--candidates 24] [--horizon 20]
    lucidzero explain curves  --run-dir A [--run-dir B ...] [--label L ...] [--out DIR]
    lucidzero explain report  --run-dir D [--gather-only] [--steps 200]

The report also shows the episode video of `lucidzero play` (explain/play.mp4): kept when it was
made with the same checkpoint, else made anew (one greedy episode of at most --steps steps).

Every file goes under <run_dir>/explain/ (curves of several runs: the first run's, or --out);
the paths are printed one per line. The latest checkpoint is used unless --checkpoint names one.
Episodes are played greedily with the checkpoint's search (--policy random for uniform actions).
Exit status 2 when a picture cannot be made (no checkpoint; latent/imagine of the `muzero`
baseline, which has no decoder), with the reason on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

# explain/ and torch are imported inside the functions: launch.cli's parser imports this module
# for every `lucidzero` command, and explain/ loads matplotlib, torch and MuJoCo.

WHAT = ("latent", "imagine", "tree", "ranking", "curves", "report")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = __doc__
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("what", choices=WHAT, help="which picture")
    p.add_argument("--run-dir", dest="run_dirs", action="append", required=True, metavar="D",
                   help="run directory (repeat for `curves` to overlay runs)")
    p.add_argument("--checkpoint", default=None, help="checkpoint file (default: the latest)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes and the noise")
    p.add_argument("--policy", choices=("search", "random"), default="search",
                   help="how episodes are played: greedy search with the checkpoint, or random")
    p.add_argument("--steps", type=int, default=200,
                   help="latent/imagine: environment steps played to pick states from; "
                        "report: most steps of the episode video when it is made")
    p.add_argument("--samples", type=int, default=None,
                   help="latent: states shown (default 8); ranking: states probed (default 10)")
    p.add_argument("--horizon", type=int, default=None,
                   help="imagine: dynamics steps (default 10); ranking: simulator steps of the "
                        "policy's mode after each candidate (default 20)")
    p.add_argument("--candidates", type=int, default=24,
                   help="ranking: random actions per state besides the played one and its "
                        "single-actuator deviations")
    p.add_argument("--dyn-samples", type=int, default=3,
                   help="imagine: samples of the stochastic dynamics (extra rows)")
    p.add_argument("--start", type=int, default=0, help="imagine: first step of the segment")
    p.add_argument("--step", type=int, default=0, help="tree: decision K of the episode")
    p.add_argument("--simulations", type=int, default=None,
                   help="tree: simulations of the search (default: the run's search.simulations)")
    p.add_argument("--top-k", type=int, default=3, help="tree: children kept per node")
    p.add_argument("--max-nodes", type=int, default=40, help="tree: most nodes drawn")
    p.add_argument("--max-depth", type=int, default=8, help="tree: deepest level drawn")
    p.add_argument("--label", dest="labels", action="append", default=None,
                   help="curves: legend label per --run-dir (default: preset / model kind)")
    p.add_argument("--out", default=None, help="curves: output folder")
    p.add_argument("--gather-only", action="store_true",
                   help="report: make no picture, only gather the existing ones")


def _makers(args, loaded) -> dict:
    # explain/: only when a picture is made (see the top)
    from explain.curves import run_curves
    from explain.imagine import run_imagine
    from explain.latent import run_latent
    from explain.ranking import run_ranking
    from explain.tree import run_tree

    samples = args.samples
    horizon = args.horizon

    return {
        "latent": lambda: run_latent(loaded, 8 if samples is None else samples, args.steps,
                                     args.policy, args.seed),
        "imagine": lambda: run_imagine(loaded, 10 if horizon is None else horizon,
                                       args.dyn_samples, args.steps, args.start, args.policy,
                                       args.seed),
        "ranking": lambda: run_ranking(loaded, 10 if samples is None else samples,
                                       args.candidates, 20 if horizon is None else horizon,
                                       args.steps, args.policy, args.seed),
        "tree": lambda: run_tree(loaded, args.step, args.simulations, args.top_k,
                                 args.max_nodes, args.policy, args.seed,
                                 max_depth=args.max_depth),
        "curves": lambda: run_curves(args.run_dirs, args.out, args.labels),
        "play": lambda: report_video(loaded, args.steps, args.seed),
    }


def report_video(loaded, max_steps: int, seed: int) -> list:
    """The report's episode video: <run_dir>/explain/play.mp4 as `lucidzero play` left it when
    it was made with this checkpoint, else one greedy episode of at most `max_steps` steps."""
    # explain/: only when a picture is made (see the top)
    from explain.common import explain_dir
    from explain.play import run_play

    out = explain_dir(loaded.run_dir)
    try:
        made = json.loads((out / "play.json").read_text())
        if (out / "play.mp4").is_file() and made.get("checkpoint") == str(loaded.checkpoint):
            return [out / "play.mp4", out / "play.json"]
    except (OSError, ValueError):
        pass
    video, js, _ = run_play(loaded, episodes=1, seed=seed, max_steps=max_steps)
    return [video, js]


def run(args) -> int:
    # shared.models converts the read-only action table with torch.as_tensor: harmless here
    warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
    # torch and explain/: only when `lucidzero explain` runs (see the top)
    import torch

    from explain.common import ExplainError, load_run

    torch.set_num_threads(1)  # several processes share the cores (launch.cli caps the others)
    what = args.what
    if what != "curves" and len(args.run_dirs) > 1:
        print(f"lucidzero explain {what}: one --run-dir only (several are for `curves`)",
              file=sys.stderr)
        return 2
    run_dir = Path(args.run_dirs[0])
    try:
        if what == "curves":
            paths = _makers(args, None)["curves"]()
        elif what == "report":
            from explain.report import run_report  # explain/: see the top
            notes: dict[str, str] = {}
            try:
                loaded = load_run(run_dir, args.checkpoint)
            except ExplainError as e:  # no (usable) checkpoint: curves and what exists
                print(f"[explain] {e}", file=sys.stderr)
                loaded = None
                notes = {k: f"not made: {e}" for k in ("latent", "imagine", "tree", "play")}
            makers = None
            if not args.gather_only:
                makers = _makers(args, loaded)
                # the ranking check runs the simulator for every candidate (minutes on a
                # locomotion task): its own command, not part of the report
                makers.pop("ranking")
                if loaded is None:
                    makers = {"curves": makers["curves"]}
            paths = run_report(loaded, run_dir, makers, notes)
        else:
            loaded = load_run(run_dir, args.checkpoint)
            paths = _makers(args, loaded)[what]()
    except ExplainError as e:
        print(f"lucidzero explain {what}: {e}", file=sys.stderr)
        return 2
    for p in paths:
        print(p, flush=True)
    return 0

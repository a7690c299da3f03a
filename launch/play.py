"""`lucidzero play`: greedy episodes with a checkpoint, written as a video of what the agent sees,
believes and weighs (explain/play.py draws the panels).

    lucidzero play --run-dir D [--checkpoint F] [--episodes N] [--video out.mp4]
                   [--max-steps S] [--seed K] [--fps 30] [--mode eval|train|prior]
                   [--set search.FIELD=VALUE ...] [--values-of RUN_DIR ...]

`--mode train` plays with the training play's noise (root noise, temperature, actuator epsilon,
as the run's config sets them) instead of greedily: the policy whose moves fill the replay and
whose returns the value targets hold. `--mode prior` plays with no search: each move the policy
head's most probable action. Set beside `--mode eval` with the same seed it shows what the
search adds; each episode's line also says at what share of its moves the move played was the
policy's most probable one (1 for `prior`), and the mean of the network's value, of the
search's root value and of the real discounted return from each step: a ratio well below 1
says the values underestimate what the agent collects.

`--values-of RUN_DIR` (repeatable) reads the episodes played with another run's value head
(its latest checkpoint): each episode's line adds that head's mean value over the episode and
its ratio to the real discounted return, and the JSON each episode's `values_of`. Set a run that
falls beside one that balances: if the falling run's head rates the balance as the balancing
run's does, the two differ in what their searches do, not in what their values know. The other
run must share the env id, observation mode and frame stack.

`--set search.FIELD=VALUE` (repeatable) plays the checkpoint with another search than the one it
was trained with (more simulations, another root, the mixture-mean latent): a test-time question
that needs no training, e.g. whether 80 simulations would have done better than the run's 20. Only
the search section can be changed (the others shape the model or the training); the overrides go
into the JSON as `search_overrides`.

The video goes to <run_dir>/explain/play.mp4 unless --video names a file; the returns and lengths
go beside it as JSON (play.json, or out.json) and are printed at the end. `lucidzero explain
report` shows the video when it is at the default place. Exit status 2 with the reason on stderr
for a missing run directory, a missing or unreadable checkpoint, or a bad argument.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from dataclasses import replace

from shared.config import ConfigError, apply_overrides, parse_set_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = __doc__
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("--run-dir", required=True, help="run directory (config and checkpoints)")
    p.add_argument("--checkpoint", default=None, help="checkpoint file (default: the latest)")
    p.add_argument("--episodes", type=int, default=1, help="greedy episodes played")
    p.add_argument("--video", default=None,
                   help="output .mp4 (default <run_dir>/explain/play.mp4); JSON beside it")
    p.add_argument("--max-steps", type=int, default=0,
                   help="stop after this many decisions in all (0: whole episodes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes")
    p.add_argument("--fps", type=float, default=30.0, help="frames per second of the video")
    p.add_argument("--mode", choices=("eval", "train", "prior"), default="eval",
                   help="eval: greedy (the evaluation's episodes); train: the training play's "
                        "noise; prior: no search, the policy head's most probable actions")
    p.add_argument("--values-of", dest="values_of", action="append", default=[],
                   metavar="RUN_DIR",
                   help="also read the episodes with this run's value head (its latest "
                        "checkpoint; repeatable): its mean value and its ratio to the real "
                        "discounted return on each episode's line")
    p.add_argument("--set", dest="sets", action="append", default=[],
                   metavar="search.FIELD=VALUE",
                   help="play with this search setting instead of the run's (repeatable)")


def run(args: argparse.Namespace) -> int:
    # shared.models converts the read-only action table with torch.as_tensor: harmless here
    warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
    # torch and explain/ (matplotlib, MuJoCo, PyAV) only when `lucidzero play` runs: launch.cli's
    # parser imports this module for every `lucidzero` command
    import torch

    from explain.common import ExplainError, load_run
    from explain.play import check_readable, run_play

    torch.set_num_threads(1)  # several processes share the cores (launch.cli caps the others)
    bad = [f"--{name} {v}: must be at least {lo}" for name, v, lo in
           (("episodes", args.episodes, 1), ("max-steps", args.max_steps, 0))
           if v < lo]
    if args.fps <= 0:
        bad.append(f"--fps {args.fps}: must be positive")
    if args.video is not None and not args.video.lower().endswith(".mp4"):
        bad.append(f"--video {args.video}: the file name must end in .mp4")
    if bad:
        print(f"lucidzero play: {'; '.join(bad)}", file=sys.stderr)
        return 2
    try:
        overrides = parse_set_args(args.sets)
    except ConfigError as e:
        print(f"lucidzero play: {e}", file=sys.stderr)
        return 2
    others = [k for k in overrides if not k.startswith("search.")]
    if others:
        print(f"lucidzero play: --set {', '.join(others)}: only search.* fields can be changed "
              f"at play (the other sections shape the model or the training)", file=sys.stderr)
        return 2
    try:
        loaded = load_run(args.run_dir, args.checkpoint)
        if overrides:
            loaded = replace(loaded, cfg=apply_overrides(loaded.cfg, overrides))
        readers = [load_run(d) for d in args.values_of]
        for r in readers:  # refused before the episodes are played
            check_readable(loaded, r)
    except (ExplainError, ConfigError) as e:
        print(f"lucidzero play: {e}", file=sys.stderr)
        return 2
    video, js, summary = run_play(loaded, args.episodes, args.seed, args.video, args.max_steps,
                                  args.fps, args.mode, search_overrides=overrides,
                                  readers=readers)
    for i, ep in enumerate(summary["episodes"]):
        print(f"[play] episode {i + 1}: return {ep['return']:.2f}, length {ep['length']}"
              f"{'' if ep['ended'] else ' (cut by --max-steps)'}; values (mean over its steps):"
              f" network {ep['net_value_mean']:.1f}, search root {ep['root_value_mean']:.1f}"
              + (f", Q head {ep['q_value_mean']:.1f}" if "q_value_mean" in ep else "") +
              f", real discounted return {ep['real_value_mean']:.1f}"
              f" (network / real {ep['net_to_real']:.2f}); the policy's most probable action"
              f" played at {100 * ep['policy_mode_frac']:.0f}% of moves"
              + "".join(f"; {d}'s value head on it {v['value_mean']:.1f}"
                        f" ({d} / real {v['to_real']:.2f})"
                        for d, v in ep.get("values_of", {}).items()), flush=True)
    print(f"[play] mean return {summary['return_mean']:.2f}, mean length "
          f"{summary['length_mean']:.1f}; {summary['frames']} frames "
          f"{summary['frame_width']}x{summary['frame_height']} ({summary['codec']}, "
          f"{summary['video_bytes'] / 1e6:.2f} MB)", flush=True)
    print(video, flush=True)
    print(js, flush=True)
    print(json.dumps({k: summary[k] for k in ("return_mean", "length_mean", "steps")}), flush=True)
    return 0

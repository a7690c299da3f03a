"""The `lucidzero` command: one entry point, a subcommand per role or tool.

    lucidzero train --inline --preset P [--run-dir D] [--config F.toml] [--set k=v ...]
    lucidzero bench render|search|pipeline|learner|replay-restart|dynamics-fit [--json]
    lucidzero codebook --trajectories F --k 64 --out codebook.npy
    lucidzero play --run-dir D [--checkpoint F] [--episodes N] [--video out.mp4]

Every config problem is reported before anything starts, naming the field and the allowed values.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from pathlib import Path

from launch.inline import inline_loop
from shared import logs
from shared.codebook import build_codebook_file
from shared.config import PRESETS, ConfigError, load_config
from shared.envs import EnvError, make_spec


def _thread_caps(threads: int) -> None:
    # Several processes share 2 cores: cap torch's and llvmpipe's threads per process.
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    os.environ.setdefault("MUJOCO_GL", "egl")


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="inverted-pendulum",
                   help=", ".join(PRESETS))
    p.add_argument("--config", help="TOML file of overrides ([train] lr = 3e-4 ...)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override one field, e.g. --set env.obs_mode=pixels (repeatable)")


def _load(args):
    return load_config(args.preset, args.config, args.sets)


def _default_run_dir(cfg) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{cfg.preset}-{cfg.env.obs_mode}-{cfg.model.kind}-{stamp}"


def cmd_train(args) -> int:
    logs.setup("inline")
    cfg = _load(args)
    make_spec(cfg.env)  # refuse unknown ids / impossible grids before anything starts
    if not args.inline:
        print("lucidzero train: only --inline is available here; the distributed roles are "
              "started by launch/local.sh", file=sys.stderr)
        return 2
    if cfg.replay.prioritized:
        print("lucidzero train --inline: replay.prioritized is served by the replay server of a "
              "distributed run (launch/local.sh); the inline replay samples uniformly",
              file=sys.stderr)
        return 2
    run_dir = Path(args.run_dir) if args.run_dir else _default_run_dir(cfg)
    logs.say(f"run directory: {run_dir} (config.json, metrics.csv, eval.csv, checkpoints/)")
    summary = inline_loop(cfg, run_dir, log=logs.say).run()
    print(json.dumps(summary), flush=True)
    return 0


def cmd_bench(args) -> int:
    if args.what == "render":
        from bench.render import bench_render
        out = bench_render(args.env or "HalfCheetah-v5", args.size, args.steps)
    elif args.what == "learner":
        from bench.learner import bench_learner
        out = bench_learner(preset=args.preset or "hopper", sets=args.sets, rounds=args.rounds,
                            threads=args.threads)
    elif args.what == "replay-restart":
        from bench.replay_restart import bench_replay_restart
        out = bench_replay_restart(preset=args.preset or "hopper", sets=args.sets)
    elif args.what == "dynamics-fit":
        from bench.dynamics_fit import bench_dynamics_fit
        out = bench_dynamics_fit(env_id=args.env or "HalfCheetah-v5", updates=args.updates,
                                 hidden=tuple(int(x) for x in args.hidden.split(",")),
                                 mean_weights=tuple(float(x) for x in args.mean_weight.split(",")))
    elif args.what == "pipeline":
        from bench.pipeline import bench_pipeline
        out = bench_pipeline(preset=args.preset or "smoke", sets=args.sets)
    else:
        from bench.search import bench_search
        out = bench_search(env_id=args.env or "HalfCheetah-v5", num_envs=args.envs,
                           simulations=args.simulations, moves=args.moves,
                           preset=args.preset or "halfcheetah", sets=args.sets)
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0


def cmd_codebook(args) -> int:
    out = build_codebook_file(args.trajectories, args.k, args.out, seed=args.seed)
    print(json.dumps(out))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lucidzero", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("train", help="train an agent (inline: everything in one process)")
    _add_config_args(t)
    t.add_argument("--inline", action="store_true", help="self-play and training in one process")
    t.add_argument("--run-dir", help="where results go (default runs/<preset>-<obs>-<model>-<time>)")
    t.set_defaults(func=cmd_train)

    b = sub.add_parser("bench", help="benchmarks that print JSON")
    b.add_argument("what", choices=["render", "search", "pipeline", "learner",
                                          "replay-restart", "dynamics-fit"])
    b.add_argument("--env", default=None, help="gymnasium MuJoCo id (default HalfCheetah-v5)")
    b.add_argument("--size", type=int, default=64, help="render: frame side")
    b.add_argument("--steps", type=int, default=300, help="render: steps per path")
    b.add_argument("--envs", type=int, default=8, help="search: environments per actor")
    b.add_argument("--simulations", type=int, default=20, help="search: simulations per move")
    b.add_argument("--moves", type=int, default=30, help="search: moves timed per variant")
    b.add_argument("--preset", default=None,
                   help="preset of the model and env (search: halfcheetah, pipeline: smoke, "
                        "learner and replay-restart: hopper)")
    b.add_argument("--set", dest="sets", action="append", default=[], help="search, learner: overrides")
    b.add_argument("--rounds", type=int, default=7,
                   help="learner: interleaved rounds (plain, fast) of 3 updates each")
    b.add_argument("--threads", type=int, default=1, help="learner: torch threads")
    b.add_argument("--updates", type=int, default=20_000, help="dynamics-fit: updates per fit")
    b.add_argument("--hidden", default="0,256",
                   help="dynamics-fit: model.dynamics_hidden widths to fit, comma-separated")
    b.add_argument("--mean-weight", default="0",
                   help="dynamics-fit: weights of an MSE on the mixture mean beside the NLL "
                        "(train.consistency_on=mean), comma-separated; one fit per width and "
                        "weight")
    b.add_argument("--json", action="store_true", help="one line of JSON")
    b.set_defaults(func=cmd_bench)

    c = sub.add_parser("codebook", help="K-means action codebook from a trajectories file")
    c.add_argument("--trajectories", required=True, help=".npz with an 'actions' array, or .npy")
    c.add_argument("--k", type=int, default=64, help="number of codebook actions")
    c.add_argument("--out", required=True, help="output .npy (float32 [k, act_dim])")
    c.add_argument("--seed", type=int, default=0)
    c.set_defaults(func=cmd_codebook)
    # The distributed roles: each module exposes add_arguments(parser) and run(args) -> int.
    for name, module, help_ in ROLE_COMMANDS:
        r = sub.add_parser(name, help=help_)
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            r.set_defaults(func=lambda args, e=e, n=name: _missing(n, e))
            continue
        mod.add_arguments(r)
        hooks = _ROLE_HOOKS.get(name)
        r.set_defaults(func=mod.run if hooks is None else
                       (lambda args, run=mod.run, hooks=hooks: run(args, **hooks())))
    return p


ROLE_COMMANDS = [
    ("replay", "replay.cli", "the replay server: ingests segments, serves batches"),
    ("learner", "learner.service", "the learner: trains, checkpoints, serves weights"),
    ("actor", "actor.service", "a self-play actor: N envs, batched MCTS, streams segments"),
    ("evaluator", "actor.evaluator", "greedy test episodes for each new weights version"),
    ("reanalyse", "actor.reanalyse", "fresh search targets for stored rows (MuZero Reanalyse)"),
    ("keys", "shared.keys", "make CURVE key pairs for cross-host sockets"),
    ("explain", "launch.explain", "pictures of what a checkpoint believes"),
    ("play", "launch.play", "greedy episodes with a checkpoint, as a video beside the model's view"),
]


def _learner_hooks() -> dict:
    from explain.pictures import tensorboard_images  # matplotlib: only for the roles that draw
    return {"pictures": tensorboard_images}


def _evaluator_hooks() -> dict:
    from explain.play import write_eval_video
    return {"eval_video": write_eval_video}


# What the roles below explain/ are handed from above: the pictures they draw into TensorBoard
_ROLE_HOOKS = {"learner": _learner_hooks, "evaluator": _evaluator_hooks}


def _missing(name: str, err: Exception) -> int:
    print(f"lucidzero {name}: not available in this build ({err})", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _thread_caps(1)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, EnvError) as e:
        print(f"lucidzero {args.cmd}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: environment steps per second with a rendered frame each, gymnasium's rgb_array
path against LucidEnv's fast renderer (docs/DESIGN.md Sec. 6). Prints JSON.

    LP_NUM_THREADS=1 python -m bench.render --env HalfCheetah-v5 --size 64 --steps 300
"""

from __future__ import annotations

import os

# Both must be set before mujoco is imported: EGL for headless GL; one llvmpipe thread, since the
# processes of a run share the cores (docs/DESIGN.md Sec. 6). A caller's own values win.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium  # noqa: E402
import numpy as np  # noqa: E402

from shared.config import EnvConfig  # noqa: E402
from shared.envs import LucidEnv, make_spec  # noqa: E402


def _bench_default(env_id: str, size: int, steps: int, seed: int) -> float:
    """Steps/s of gymnasium.make(render_mode="rgb_array") with env.render() after every step."""
    env = gymnasium.make(env_id, render_mode="rgb_array", width=size, height=size)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    env.render()  # the first render makes the GL context; keep it out of the timing
    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(steps, low.shape[0])).astype(np.float32)
    start = time.perf_counter()
    for t in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[t])
        env.render()
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def _bench_fast(env_id: str, size: int, steps: int, seed: int) -> float:
    """Steps/s of LucidEnv in pixels mode (each step returns a rendered frame)."""
    # A 2-bin grid keeps even 17 actuators cheap to enumerate; the bench measures rendering.
    cfg = EnvConfig(env_id=env_id, obs_mode="pixels", image_size=size, bins=2,
                    max_joint_actions=2**17, max_episode_steps=10**9)
    spec = make_spec(cfg)
    env = LucidEnv(cfg, spec, seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.integers(spec.num_actions, size=steps)
    env.reset()  # makes the GL context
    start = time.perf_counter()
    for t in range(steps):
        _, _, terminated, truncated = env.step(int(actions[t]))
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def bench_render(env_id: str = "HalfCheetah-v5", size: int = 64, steps: int = 300,
                 seed: int = 0) -> dict[str, Any]:
    """Measure both paths in this process; return {env_id, size, steps, default_fps, fast_fps,
    speedup, lp_num_threads, mujoco_gl}. Resets inside the timing are counted (both paths)."""
    default_fps = _bench_default(env_id, size, steps, seed)
    fast_fps = _bench_fast(env_id, size, steps, seed)
    return {
        "env_id": env_id,
        "size": size,
        "steps": steps,
        "default_fps": round(default_fps, 1),
        "fast_fps": round(fast_fps, 1),
        "speedup": round(fast_fps / default_fps, 1),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
    }


def main(argv: list[str] | None = None) -> None:
    """Command line: print bench_render's result as one JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(json.dumps(bench_render(args.env, args.size, args.steps, args.seed)))


if __name__ == "__main__":
    main()

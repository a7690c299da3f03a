"""`lucidzero bench search`: the whole acting loop, batched against the one-tree reference.

Both variants step the same environments with the same model (untrained weights: search cost
does not depend on what the model knows): env step + render + encode + 20-simulation open-loop
search per move. The batched actor searches all N trees together (one network call per depth
level); the reference searches one tree at a time with batch-one calls (actor.mcts_reference).
torch and llvmpipe run on one thread: the figure is per core.
"""

from __future__ import annotations

import os

os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from actor.mcts import select_action  # noqa: E402
from actor.mcts_reference import search_one  # noqa: E402
from actor.self_play import SelfPlay, search_grid  # noqa: E402
from shared.config import load_config  # noqa: E402
from shared.envs import FrameStacker, LucidEnv, make_spec  # noqa: E402
from shared.models import build_model  # noqa: E402


def bench_search(env_id: str = "HalfCheetah-v5", num_envs: int = 8, simulations: int = 20,
                 moves: int = 30, preset: str = "halfcheetah", sets: list[str] | None = None
                 ) -> dict:
    torch.set_num_threads(1)
    sets = list(sets or []) + [f"env.env_id={env_id}", f"search.simulations={simulations}",
                               f"actor.num_envs={num_envs}"]
    cfg = load_config(preset, None, sets)
    spec = make_spec(cfg.env)
    torch.manual_seed(0)
    model = build_model(spec, cfg.model, cfg.train.value_scale).eval()

    # batched: the real acting loop
    sp = SelfPlay(cfg, spec, model, num_envs=num_envs, seed=0, mode="train")
    sp.play_move()  # warm-up
    t0 = time.perf_counter()
    steps = 0
    for _ in range(moves):
        stats, _ = sp.play_move()
        steps += stats.env_steps
    batched_s = time.perf_counter() - t0
    search_frac = sp.timing["search"] / (sp.timing["search"] + sp.timing["env"])
    sp.close()

    # reference: the same work one environment at a time, batch-one network calls
    envs = [LucidEnv(cfg.env, spec, seed=i) for i in range(num_envs)]
    stackers = [FrameStacker(spec.frame_stack) for _ in range(num_envs)]
    rngs = [np.random.default_rng([0, i]) for i in range(num_envs)]
    for e, s in zip(envs, stackers, strict=True):
        s.reset(e.reset())
    ref_moves = max(2, moves // 4)
    t0 = time.perf_counter()
    ref_steps = 0
    for _ in range(ref_moves):
        for i, (env, st) in enumerate(zip(envs, stackers, strict=True)):
            obs = torch.as_tensor(st.stacked()[None])
            state, logits, value = model.initial_inference(obs)
            visits, _, root = search_one(model, state, logits.numpy()[0], float(value[0]),
                                         cfg.search, cfg.train.discount, rngs[i], add_noise=True,
                                         grid=search_grid(spec))
            a = select_action(visits, cfg.search.temperature, rngs[i])
            if spec.sampled:  # visits of the root's candidates, in root.cands order
                a = root.cands[a]
            frame, _, term, trunc = env.step(a)
            ref_steps += 1
            if term or trunc:
                st.reset(env.reset())
            else:
                st.push(frame)
    ref_s = time.perf_counter() - t0
    for e in envs:
        e.close()
    batched = steps / batched_s
    reference = ref_steps / ref_s
    return {
        "env_id": env_id, "obs_mode": cfg.env.obs_mode, "image_size": cfg.env.image_size,
        "envs": num_envs, "simulations": simulations, "num_actions": spec.num_actions,
        "action_mode": cfg.env.action_mode,
        "sampled_actions": cfg.search.sampled_actions if spec.sampled else None,
        "model": cfg.model.kind, "channels": list(cfg.model.channels),
        "rnn_hidden": cfg.model.rnn_hidden, "torch_threads": torch.get_num_threads(),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "batched_env_steps_per_s": round(batched, 2),
        "reference_env_steps_per_s": round(reference, 2),
        "speedup": round(batched / reference, 2),
        "batched_moves": moves, "reference_moves": ref_moves,
        "batched_search_frac": round(search_frac, 3),
    }


if __name__ == "__main__":
    print(json.dumps(bench_search()))

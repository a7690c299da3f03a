"""`explain tree` (paper Fig. 3): the search tree behind one decision.

The open-loop search (actor.mcts.BatchedMCTS, no root noise) is run at step K of a greedy
episode and its whole tree is drawn left to right: each node with its action as actuator values,
its visit count N, mean value V = value_sum / N and mean reward R = reward_sum / N. The path
that maximises the return over expanded nodes,

    G(root -> n) = sum_{i=1..d} gamma^(i-1) R(n_i) + gamma^d V(n),   n_d = n,

is drawn in red, with the decoded mixture-mean latent of each of its nodes above it (the
dynamics re-run along the path's actions with noise=None). Searches of hundreds of simulations
are pruned to stay readable: the top-k children of each node by visits, at most `max_nodes`
nodes, the red path always kept; "+n pruned" says how many nodes are hidden below a node.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.offsetbox import AnnotationBbox, OffsetImage

from explain.common import (
    Loaded,
    StateRenderer,
    action_text,
    decode,
    explain_dir,
    new_figure,
    newest_frames,
    note,
    play_episodes,
    save_figure,
    search_action,
    wrap,
    write_json,
)


def tree_nodes(res, spec, tree: int = 0) -> list[dict]:
    """The nodes of tree `tree` of a SearchResult as dicts (id = index; the root is node 0)."""
    nodes = []
    for i in range(int(res.num_nodes[tree])):
        v = int(res.node_visits[tree, i])
        a = int(res.node_action[tree, i])
        nodes.append({
            "id": i, "parent": int(res.node_parent[tree, i]), "action": a,
            "actuators": spec.action_values(a).tolist() if a >= 0 else None,
            "visits": v,
            "mean_value": float(res.node_value_sum[tree, i]) / v if v else None,
            "mean_reward": float(res.node_reward_sum[tree, i]) / v if v and i else None,
            "prior": float(res.node_prior[tree, i]) if i else None,
        })
    depth = [0] * len(nodes)
    for n in nodes[1:]:  # a child is always made after its parent: parent id < child id
        depth[n["id"]] = depth[n["parent"]] + 1
    for n, d in zip(nodes, depth, strict=True):
        n["depth"] = d
    return nodes


def path_returns(nodes: list[dict], gamma: float) -> list[float | None]:
    """G(root -> n) for every expanded non-root node (None for the root and unvisited nodes)."""
    acc = [0.0] * len(nodes)  # discounted mean rewards from the root down to n
    out: list[float | None] = [None] * len(nodes)
    for n in nodes[1:]:
        d, p = n["depth"], n["parent"]
        if n["visits"] <= 0 or (p > 0 and out[p] is None):
            continue
        acc[n["id"]] = acc[p] + gamma ** (d - 1) * n["mean_reward"]
        out[n["id"]] = acc[n["id"]] + gamma**d * n["mean_value"]
    return out


def best_path(nodes: list[dict], gamma: float) -> tuple[list[int], float]:
    """(node ids root..n, G) of the expanded node n with the highest path return (lowest id on
    ties); ([0], V(root)) when the root has no child."""
    g = path_returns(nodes, gamma)
    cands = [(v, -i) for i, v in enumerate(g) if v is not None]
    if not cands:
        return [0], float(nodes[0]["mean_value"] or 0.0)
    best_g, neg = max(cands)
    path, i = [], -neg
    while i >= 0:
        path.append(i)
        i = nodes[i]["parent"]
    return path[::-1], float(best_g)


def prune(nodes: list[dict], top_k: int, max_nodes: int, keep: list[int], max_depth: int = 8
          ) -> tuple[set[int], dict[int, tuple[int, int]]]:
    """The node ids to draw, and for each drawn node the (count, visits) of what is hidden below
    it: the top_k children of each drawn node by visits (lower id on ties), then at most
    max_nodes of those by visits (a node's visits are at least any child's and its id is lower,
    so this keeps a connected tree), then every node of `keep` (the red path)."""
    children: dict[int, list[int]] = {}
    for n in nodes[1:]:
        children.setdefault(n["parent"], []).append(n["id"])
    shown = {0}
    frontier = [0]
    while frontier:
        nxt = []
        for p in frontier:
            kids = sorted(children.get(p, []), key=lambda c: (-nodes[c]["visits"], c))[:top_k]
            shown.update(kids)
            nxt += kids
        frontier = nxt
    if len(shown) > max_nodes:
        shown = set(sorted(shown, key=lambda c: (-nodes[c]["visits"], c))[:max(1, max_nodes)])
    shown.update(keep)
    # A search with tiny priors (64+ joint actions, an untrained model) can grow a chain dozens
    # of levels deep; past max_depth the drawing stops, and '+n pruned' counts the rest.
    shown = {i for i in shown if nodes[i]["depth"] <= max_depth}
    hidden: dict[int, tuple[int, int]] = {}
    for n in nodes[1:]:
        if n["id"] in shown:
            continue
        anc = n["parent"]
        while anc not in shown:
            anc = nodes[anc]["parent"]
        count, visits = hidden.get(anc, (0, 0))
        direct = n["parent"] == anc
        hidden[anc] = (count + 1, visits + (n["visits"] if direct else 0))
    return shown, hidden


@torch.no_grad()
def decode_path(loaded: Loaded, stack: np.ndarray, actions: list[int]) -> np.ndarray:
    """Decoded latents along an action sequence from the encoded stack, mixture mean
    (noise=None): float32 [len+1, H, W, 3] or [len+1, D]; row 0 decodes the root latent."""
    model = loaded.model
    mu, _ = model.representation.encode(torch.as_tensor(stack[None]))
    state = model.root_from_latent(mu)
    lat = [model.latent_of(state)]
    for a in actions:
        state, _, _ = model.transition(state, torch.as_tensor([int(a)]), None)
        lat.append(model.latent_of(state))
    return decode(model, torch.cat(lat, 0))


def _layout(nodes: list[dict], shown: set[int]) -> dict[int, float]:
    """Row (y) of each drawn node: leaves on consecutive rows in depth-first order (children by
    visits), a parent at the middle of its first and last child."""
    kids: dict[int, list[int]] = {}
    for n in nodes[1:]:
        if n["id"] in shown:
            kids.setdefault(n["parent"], []).append(n["id"])
    y: dict[int, float] = {}
    next_row = [0.0]

    def place(i: int) -> None:  # iterative would be longer; depth is bounded by max_depth
        ch = sorted(kids.get(i, []), key=lambda c: (-nodes[c]["visits"], c))
        if not ch:
            y[i] = next_row[0]
            next_row[0] += 1
            return
        for c in ch:
            place(c)
        y[i] = (y[ch[0]] + y[ch[-1]]) / 2

    place(0)
    return y


def tree_figure(nodes: list[dict], shown: set[int], hidden: dict[int, tuple[int, int]],
                path: list[int], best_g: float, spec, title: str, caption: str,
                thumbs: list[np.ndarray] | None, real_frame: np.ndarray | None,
                step: int, chosen: int) -> Figure:
    """Draw the pruned tree; thumbs[i] is the picture of path[i] (None: no pictures)."""
    y = _layout(nodes, shown)
    rows = max(y.values()) + 1
    depth = max(nodes[i]["depth"] for i in shown)
    row_in, col_in, thumb_in = 0.5, 2.55, 1.35
    has_thumbs = thumbs is not None or real_frame is not None
    top_pad = thumb_in if has_thumbs else 0.2
    width = col_in * (depth + 1) + 1.6
    height = row_in * rows + top_pad + 1.9
    fig = new_figure(width, height)
    ax = fig.add_axes((0.3 / width, 0.8 / height, 1 - 0.4 / width,
                       1 - (0.8 + 0.65) / height))
    ax.set_axis_off()
    pad_rows = top_pad / row_in
    ax.set_xlim(-0.95 if real_frame is not None else -0.3, depth + 0.95)
    ax.set_ylim(rows - 0.4, -0.6 - pad_rows)
    on_path = set(path)
    root_visits = max(nodes[0]["visits"], 1)
    labels = {i: _label(nodes[i], spec, step) for i in shown}
    # edges leave a parent at the end of its label, so no line runs through the text
    chars = max(len(line) for text in labels.values() for line in text.split("\n"))
    label_w = 0.1 + chars * 6.5 * 0.6 / 72 / col_in
    for i in shown:
        n = nodes[i]
        if i:
            p = n["parent"]
            red = i in on_path
            x0 = nodes[p]["depth"] + label_w
            ax.plot([x0, n["depth"]], [y[p], y[i]],
                    color="tab:red" if red else "0.7", lw=2.4 if red else 0.8,
                    zorder=2 if red else 1)
    for i in shown:
        n = nodes[i]
        red = i in on_path
        size = 18 + 160 * np.sqrt(n["visits"] / root_visits)
        ax.scatter([n["depth"]], [y[i]], s=size, color="tab:red" if red else "tab:blue",
                   edgecolor="k", linewidth=0.4, zorder=3)
        ax.text(n["depth"] + 0.07, y[i] - 0.02, labels[i], fontsize=6.5,
                va="center", ha="left", color="darkred" if red else "k", zorder=4,
                fontweight="bold" if red else "normal")
        if i in hidden:
            count, vis = hidden[i]
            ax.text(n["depth"] + 0.07, y[i] + 0.33, f"+{count} pruned ({vis} visits)",
                    fontsize=6, va="center", ha="left", color="0.45", style="italic")
    thumb_y = -0.45 - pad_rows / 2
    below = thumb_y + (thumb_in * 0.7 / 2) / row_in + 0.12  # just under a picture
    if thumbs is not None:
        for k, (i, img) in enumerate(zip(path, thumbs, strict=True)):
            x = nodes[i]["depth"]
            box = AnnotationBbox(OffsetImage(_fit(img), zoom=_zoom(img, thumb_in * 0.7)),
                                 (x, thumb_y), xycoords="data", frameon=True, pad=0.15,
                                 bboxprops={"edgecolor": "tab:red", "linewidth": 1.2}, zorder=5)
            ax.add_artist(box)
            # a faint guide down to the node, behind everything else
            ax.plot([x, x], [below + 0.45, y[i]], color="tab:red", lw=0.6, ls=":", alpha=0.45,
                    zorder=0)
            what = ("decoded root latent" if k == 0 else
                    f"depth {k}: after a{nodes[i]['action']}")
            ax.text(x, below, what, fontsize=6, ha="center", va="top", color="darkred", zorder=6)
    if real_frame is not None:
        box = AnnotationBbox(OffsetImage(_fit(real_frame), zoom=_zoom(real_frame, thumb_in * 0.7)),
                             (-0.55, thumb_y), xycoords="data", frameon=True, pad=0.15,
                             bboxprops={"edgecolor": "k"}, zorder=5)
        ax.add_artist(box)
        ax.text(-0.55, below, f"real frame, step {step}", fontsize=6, ha="center", va="top",
                zorder=6)
    fig.suptitle(title, fontsize=11, y=1 - 0.15 / height, va="top")
    fig.text(0.5, 1 - 0.45 / height, f"red: the path of highest return G = {best_g:.4g} "
             f"(sum of discounted mean rewards + discounted mean value at its end);   action "
             f"played (most visited root child): a{chosen} {action_text(spec, chosen)}",
             ha="center", va="top", fontsize=8.5, color="darkred")
    fig.text(0.01, 0.1 / height, wrap(caption, width), fontsize=7, color="0.25", ha="left", va="bottom",
             wrap=True)
    return fig


def _label(n: dict, spec, step: int) -> str:
    if n["id"] == 0:
        return f"root (step {step})\nN={n['visits']} V={n['mean_value']:.3g}"
    return (f"a{n['action']} {action_text(spec, n['action'])}\n"
            f"N={n['visits']} V={n['mean_value']:.3g} R={n['mean_reward']:.3g}")


def _fit(img: np.ndarray) -> np.ndarray:
    return img if img.dtype == np.uint8 else (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _zoom(img: np.ndarray, inches: float) -> float:
    # OffsetImage draws one image pixel as 1/72 inch times zoom (it scales by dpi/72 itself)
    return inches * 72.0 / img.shape[0]


def run_tree(loaded: Loaded, step: int = 0, simulations: int | None = None, top_k: int = 3,
             max_nodes: int = 40, policy: str = "search", seed: int = 0,
             render_size: int = 96, max_depth: int = 8) -> list[Path]:
    """Play to decision `step`, search there, draw the tree; write tree.{png,svg,json}."""
    episodes = play_episodes(loaded, max(step, 0), policy, seed, label="explain tree: playing")
    ep = episodes[0]
    t = min(step, ep.length if not ep.ended else ep.length - 1)
    if t != step:
        note(f"tree: the first episode ends after {ep.length} steps; searching at its last "
             f"decision, step {t}")
    stack = ep.stacks[t]
    sims = loaded.cfg.search.simulations if simulations is None else int(simulations)
    _, res = search_action(loaded, stack, sims, np.random.default_rng(seed))
    gamma = loaded.cfg.train.discount
    nodes = tree_nodes(res, loaded.spec)
    path, best_g = best_path(nodes, gamma)
    shown, hidden = prune(nodes, top_k, max_nodes, path, max_depth)
    drawn_path = [i for i in path if i in shown]
    g = path_returns(nodes, gamma)
    for n in nodes:
        n["on_best_path"] = n["id"] in path
        n["shown"] = n["id"] in shown
        n["path_return"] = g[n["id"]]
        n["pruned_below"] = hidden.get(n["id"], (0, 0))[0]

    thumbs, real_frame, why = None, None, ""
    pixels = loaded.spec.obs_mode == "pixels"
    renderer = None if pixels else StateRenderer(loaded, render_size)
    if pixels:
        real_frame = newest_frames(stack[None])[0]
    else:
        real_frame = renderer.render_sim(ep.qpos[t], ep.qvel[t])
    if not loaded.has_decoder:
        why = " No pictures of the path: the muzero baseline has no decoder."
    else:
        dec = decode_path(loaded, stack, [nodes[i]["action"] for i in drawn_path[1:]])
        if pixels:
            thumbs = list(dec)
        elif renderer.mappable:
            thumbs = [renderer.render_obs(x, ep.qpos[t]) for x in dec]
        else:
            why = " No pictures of the path: " + renderer.why_not + "."
    if renderer is not None:
        renderer.close()
    deeper = (f"; the red path goes {len(path) - len(drawn_path)} levels deeper than drawn"
              if len(drawn_path) < len(path) else "")
    pruned_note = (f"{len(shown)} of {len(nodes)} nodes shown (top {top_k} children per node by "
                   f"visits, at most {max_nodes} nodes, depth <= {max_depth}, the red path kept "
                   f"to that depth{deeper})"
                   if len(shown) < len(nodes) else f"all {len(nodes)} nodes shown")
    caption = (f"Open-loop MCTS at decision {t} of a greedy episode, {sims} simulations, no root "
               f"noise, discount {gamma}. {pruned_note}; '+n pruned' counts nodes hidden below a "
               f"node.\nEach node: its action (index and actuator values), N = visits, V = mean "
               f"value (value_sum/N), R = mean reward (reward_sum/N); dot size grows with N. "
               f"Pictures above the red path: decoded mixture-mean latent of each of its nodes."
               + why)
    title = f"Search tree (paper Fig. 3) -- {loaded.describe()}"
    chosen = int(res.root_actions[0, np.argmax(res.root_visits[0])])
    fig = tree_figure(nodes, shown, hidden, drawn_path, best_g, loaded.spec, title, caption, thumbs,
                      real_frame, t, chosen)
    out = explain_dir(loaded.run_dir)
    paths = save_figure(fig, out / "tree")
    paths.append(write_json(out / "tree.json", {
        "figure": "tree", "checkpoint": str(loaded.checkpoint), "learner_step": loaded.step,
        "env_id": loaded.spec.env_id, "obs_mode": loaded.spec.obs_mode, "step": t,
        "simulations": sims, "discount": gamma, "num_actions": loaded.spec.num_actions,
        "top_k": top_k, "max_nodes": max_nodes, "max_depth_drawn": max_depth,
        "num_nodes": len(nodes),
        "shown_nodes": len(shown), "best_path": path, "best_return": best_g,
        "chosen_action": chosen,
        "return_definition": "sum_{i=1..d} gamma^(i-1) mean_reward(n_i) + gamma^d mean_value(n_d)",
        "nodes": nodes}))
    return paths

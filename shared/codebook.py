"""K-means action codebooks: a discrete action set for many actuators (paper Sec. V).

A grid of `bins` values per actuator has bins**act_dim joint actions (4^17 for Humanoid), far
too many for a search tree. Paper Sec. V proposes the cluster centres of recorded continuous
actions instead: `build_codebook_file` reads recorded actions, clusters them with `kmeans` and
writes the centres as a `.npy` file that `env.action_mode=codebook` loads (`shared.envs`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from shared.files import atomic_write

__all__ = ["CodebookError", "build_codebook_file", "kmeans", "kmeans_inertia", "load_actions"]


class CodebookError(ValueError):
    """Recorded actions or K-means arguments are unusable; the message says what and why."""


def _sq_dists(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """float64 [N, k] squared Euclidean distances, via |x|^2 - 2 x.c + |c|^2 (no [N, k, d] array)."""
    d2 = (x * x).sum(1)[:, None] - 2.0 * x @ centres.T + (centres * centres).sum(1)[None, :]
    return np.maximum(d2, 0.0)  # rounding can make tiny distances negative


def _kmeans_pp_init(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding (Arthur & Vassilvitskii 2007): each next centre is drawn with
    probability proportional to its squared distance from the nearest centre chosen so far."""
    n = x.shape[0]
    centres = np.empty((k, x.shape[1]), np.float64)
    centres[0] = x[rng.integers(n)]
    closest = _sq_dists(x, centres[:1])[:, 0]
    for j in range(1, k):
        total = closest.sum()
        # All points coincide with chosen centres (duplicates in the data): pick uniformly.
        idx = rng.choice(n, p=closest / total) if total > 0 else int(rng.integers(n))
        centres[j] = x[idx]
        closest = np.minimum(closest, _sq_dists(x, centres[j : j + 1])[:, 0])
    return centres


def kmeans(actions: np.ndarray, k: int, seed: int, iters: int = 100) -> np.ndarray:
    """float32 [k, act_dim]: K-means (Lloyd's algorithm, k-means++ init) centres of `actions`
    (float [N, act_dim]).

    Deterministic for a given seed. A cluster that loses all its points is re-seeded at the point
    farthest from its current centre, so k distinct centres come back whenever the data has k
    distinct points. Stops early when the assignment no longer changes.
    """
    x = np.asarray(actions, np.float64)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise CodebookError(f"actions must be a non-empty 2-D array [N, act_dim], got shape {x.shape}")
    if not np.isfinite(x).all():
        raise CodebookError("actions contain NaN or infinite values")
    n = x.shape[0]
    if k < 1:
        raise CodebookError(f"k must be at least 1, got {k}")
    if n < k:
        raise CodebookError(f"k={k} clusters need at least k actions, got N={n}; record more "
                            f"actions or use a smaller k")
    if iters < 1:
        raise CodebookError(f"iters must be at least 1, got {iters}")
    rng = np.random.default_rng(seed)
    centres = _kmeans_pp_init(x, k, rng)
    labels = np.full(n, -1, np.int64)
    for _ in range(iters):
        d2 = _sq_dists(x, centres)
        new_labels = d2.argmin(1)
        counts = np.bincount(new_labels, minlength=k)
        empty = np.flatnonzero(counts == 0)
        if empty.size:
            # Re-seed each empty cluster at the point currently worst served, one at a time, so
            # two empty clusters do not land on the same point.
            worst = d2[np.arange(n), new_labels].copy()
            for j in empty:
                far = int(worst.argmax())
                centres[j] = x[far]
                new_labels[far] = j
                worst[far] = -1.0
            counts = np.bincount(new_labels, minlength=k)
        if np.array_equal(new_labels, labels):
            break
        labels = new_labels
        # Per-column bincount: the cluster sums without np.add.at's slow unbuffered loop.
        sums = np.stack([np.bincount(labels, weights=x[:, d], minlength=k)
                         for d in range(x.shape[1])], axis=1)
        centres = sums / counts[:, None]
    return centres.astype(np.float32)


def kmeans_inertia(actions: np.ndarray, centres: np.ndarray) -> float:
    """Sum over actions of the squared distance to the nearest centre (lower is tighter)."""
    x = np.asarray(actions, np.float64)
    return float(_sq_dists(x, np.asarray(centres, np.float64)).min(1).sum())


def load_actions(trajectories_path: str | Path) -> np.ndarray:
    """float32 [N, act_dim] recorded actions from a `.npz` (its `actions` array) or a `.npy`.

    Files are read with allow_pickle=False: a user's file is data, never code to unpickle, so an
    object or pickled array is refused with CodebookError.
    """
    path = Path(trajectories_path)
    if not path.is_file():
        raise CodebookError(f"trajectories file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    if suffix not in (".npz", ".npy"):
        raise CodebookError(f"trajectories file {str(path)!r}: expected .npz (with an `actions` "
                            f"array) or .npy, got {suffix or 'no suffix'!r}")
    try:
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                if "actions" not in archive.files:
                    raise CodebookError(f"trajectories file {str(path)!r} has no `actions` array; "
                                        f"arrays present: {', '.join(archive.files) or 'none'}")
                actions = archive["actions"]
        else:
            actions = np.load(path, allow_pickle=False)
    except CodebookError:
        raise
    except ValueError as e:  # numpy's refusal of object arrays under allow_pickle=False
        raise CodebookError(f"trajectories file {str(path)!r} holds an object/pickled array, "
                            f"which is refused (save plain float32 arrays): {e}") from None
    except (OSError, EOFError) as e:
        raise CodebookError(f"trajectories file {str(path)!r} cannot be read: {e}") from None
    if not isinstance(actions, np.ndarray) or actions.dtype.kind not in "fiu":
        dtype = getattr(actions, "dtype", type(actions).__name__)
        raise CodebookError(f"trajectories file {str(path)!r}: actions have dtype {dtype}; "
                            f"expected float32 [N, act_dim]")
    if actions.ndim != 2 or actions.shape[0] == 0 or actions.shape[1] == 0:
        raise CodebookError(f"trajectories file {str(path)!r}: actions have shape "
                            f"{actions.shape}; expected a non-empty float32 [N, act_dim]")
    actions = actions.astype(np.float32)
    if not np.isfinite(actions).all():
        bad = int((~np.isfinite(actions)).any(1).sum())
        raise CodebookError(f"trajectories file {str(path)!r}: {bad} action rows contain NaN "
                            f"or infinite values")
    return actions


def build_codebook_file(trajectories_path: str, k: int, out_path: str, seed: int = 0) -> dict[str, Any]:
    """Cluster the recorded actions of `trajectories_path` into k centres and write them to
    `out_path` as `.npy` float32 [k, act_dim] (what `env.codebook_path` expects).

    Returns {"n_actions", "act_dim", "k", "inertia", "out_path"}. The centres are means of
    recorded actions, so they stay inside the actuators' ranges the actions came from.
    """
    out = Path(out_path)
    if out.suffix.lower() != ".npy":
        raise CodebookError(f"out_path {str(out)!r}: the codebook is written as .npy; name it *.npy")
    actions = load_actions(trajectories_path)
    centres = kmeans(actions, k, seed=seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    # not durable: a lost codebook is rebuilt by running the command again
    atomic_write(out, lambda f: np.save(f, centres, allow_pickle=False), durable=False)
    return {
        "n_actions": int(actions.shape[0]),
        "act_dim": int(actions.shape[1]),
        "k": int(k),
        "inertia": kmeans_inertia(actions, centres),
        "out_path": str(out),
    }

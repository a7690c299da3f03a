"""shared.codebook (K-means action codebooks, paper Sec. V) and the `codebook` action mode."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import shared.codebook as codebook
from shared.codebook import CodebookError, build_codebook_file, kmeans, load_actions
from shared.config import EnvConfig
from shared.envs import EnvError, LucidEnv, make_spec

TRUE_CENTRES = np.array([[-0.8, -0.8, 0.0], [0.8, 0.8, 0.0], [0.8, -0.8, 0.5], [-0.8, 0.8, -0.5]])


def _clustered(n: int = 2000, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    labels = rng.integers(len(TRUE_CENTRES), size=n)
    return (TRUE_CENTRES[labels] + 0.03 * rng.standard_normal((n, 3))).astype(np.float32)


def _match(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """found's rows reordered to truth's (nearest each); asserts the matching is one-to-one."""
    order = [int(np.linalg.norm(found - t, axis=1).argmin()) for t in truth]
    assert len(set(order)) == len(truth)
    return found[order]


# -- kmeans -----------------------------------------------------------------------------------


def test_kmeans_recovers_well_separated_centres():
    centres = kmeans(_clustered(), k=4, seed=0)
    assert centres.shape == (4, 3) and centres.dtype == np.float32
    np.testing.assert_allclose(_match(centres, TRUE_CENTRES), TRUE_CENTRES, atol=0.01)


def test_kmeans_is_deterministic_for_a_seed():
    x = np.random.default_rng(0).uniform(-1, 1, (500, 2)).astype(np.float32)
    np.testing.assert_array_equal(kmeans(x, 8, seed=3), kmeans(x, 8, seed=3))


def test_kmeans_with_k_equal_to_distinct_points_returns_them_all():
    # Heavy duplicates: the only way to use k=3 clusters is one per distinct point.
    points = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], np.float32)
    x = np.repeat(points, [50, 1, 1], axis=0)
    centres = kmeans(x, 3, seed=0)
    np.testing.assert_allclose(_match(centres, points), points)


def test_kmeans_reseeds_an_empty_cluster(monkeypatch):
    # Force an initial centre far from all data: it owns no point after the first assignment
    # and must be re-seeded, so all four true clusters still get a centre.
    def bad_init(x, k, rng):
        return np.array([TRUE_CENTRES[0], TRUE_CENTRES[1], TRUE_CENTRES[2], [50.0, 50.0, 50.0]])

    monkeypatch.setattr(codebook, "_kmeans_pp_init", bad_init)
    centres = kmeans(_clustered(), k=4, seed=0)
    np.testing.assert_allclose(_match(centres, TRUE_CENTRES), TRUE_CENTRES, atol=0.01)


def test_kmeans_refuses_fewer_actions_than_clusters():
    with pytest.raises(CodebookError, match="k=5 clusters need at least k actions, got N=3"):
        kmeans(np.zeros((3, 2), np.float32), 5, seed=0)


# -- files ------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".npz", ".npy"])
def test_build_codebook_file_round_trip(tmp_path, suffix):
    actions = _clustered()
    src = tmp_path / f"traj{suffix}"
    if suffix == ".npz":
        np.savez(src, actions=actions, rewards=np.zeros(len(actions), np.float32))
    else:
        np.save(src, actions)
    out = tmp_path / "sub" / "codebook.npy"
    stats = build_codebook_file(str(src), k=4, out_path=str(out), seed=0)
    assert stats["n_actions"] == 2000 and stats["k"] == 4 and stats["out_path"] == str(out)
    assert 0 < stats["inertia"] < 2000 * 3 * 0.03**2 * 2  # about the noise's variance
    centres = np.load(out, allow_pickle=False)
    assert centres.dtype == np.float32 and centres.shape == (4, 3)
    np.testing.assert_array_equal(centres, kmeans(actions, 4, seed=0))


def test_pickled_object_arrays_are_refused(tmp_path):
    obj = tmp_path / "obj.npy"
    np.save(obj, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    with pytest.raises(CodebookError, match="object/pickled array"):
        load_actions(obj)
    npz = tmp_path / "obj.npz"
    np.savez(npz, actions=np.array([[1.0], "x"], dtype=object))
    with pytest.raises(CodebookError, match="object/pickled array"):
        load_actions(npz)


@pytest.mark.parametrize("actions, text", [
    (np.array([[0.0, np.nan], [0.1, 0.2]], np.float32), "NaN"),
    (np.zeros(5, np.float32), "shape"),
    (np.zeros((0, 3), np.float32), "shape"),
])
def test_bad_action_arrays_are_refused(tmp_path, actions, text):
    path = tmp_path / "bad.npy"
    np.save(path, actions)
    with pytest.raises(CodebookError, match=text):
        build_codebook_file(str(path), k=1, out_path=str(tmp_path / "cb.npy"))


def test_npz_without_actions_and_wrong_suffix_are_refused(tmp_path):
    path = tmp_path / "t.npz"
    np.savez(path, acts=np.zeros((4, 2), np.float32))
    with pytest.raises(CodebookError, match="no `actions` array; arrays present: acts"):
        load_actions(path)
    text = tmp_path / "t.txt"
    text.write_text("0.1, 0.2")
    with pytest.raises(CodebookError, match="expected .npz"):
        load_actions(text)


# -- the codebook action mode -----------------------------------------------------------------


def _codebook_cfg(path, **kw) -> EnvConfig:
    return EnvConfig(env_id="InvertedPendulum-v5", obs_mode="state", action_mode="codebook",
                     codebook_path=str(path), **kw)


def test_codebook_mode_uses_the_file_as_the_action_table(tmp_path):
    # InvertedPendulum: one actuator, range [-3, 3]. Build the file through the real builder.
    rng = np.random.default_rng(0)
    actions = np.concatenate([rng.normal(-2.0, 0.1, (100, 1)), rng.normal(0.0, 0.1, (100, 1)),
                              rng.normal(2.0, 0.1, (100, 1))]).astype(np.float32)
    np.save(tmp_path / "traj.npy", actions)
    build_codebook_file(str(tmp_path / "traj.npy"), k=3, out_path=str(tmp_path / "cb.npy"))
    cfg = _codebook_cfg(tmp_path / "cb.npy")
    spec = make_spec(cfg)
    assert spec.num_actions == 3 and spec.act_dim == 1
    np.testing.assert_allclose(np.sort(spec.action_table[:, 0]), [-2, 0, 2], atol=0.05)
    env = LucidEnv(cfg, spec, seed=0)
    try:
        env.reset()
        obs, reward, _, _ = env.step(int(np.abs(spec.action_table[:, 0]).argmin()))
        assert obs.shape == (4,) and reward == 1.0
    finally:
        env.close()


@pytest.mark.parametrize("table, text", [
    (np.zeros((4, 2), np.float32), r"shape \(4, 2\); expected \[K, 1\]"),
    (np.array([[0.0], [np.nan]], np.float32), "NaN"),
    (np.array([[0.0], [3.5]], np.float32), "outside the control range"),
    (np.zeros((0, 1), np.float32), "expected"),
])
def test_codebook_mode_refuses_bad_files(tmp_path, table, text):
    np.save(tmp_path / "cb.npy", table)
    with pytest.raises(EnvError, match=text):
        make_spec(_codebook_cfg(tmp_path / "cb.npy"))


def test_codebook_mode_without_a_file_builds_one_from_random_actions():
    # `--preset humanoid --set env.action_mode=codebook` starts with no file: K-means over
    # uniformly random actions, the middle action first, inside the control range, the same
    # table every time it is built
    from shared.config import preset

    cfg = replace(preset("humanoid").env, action_mode="codebook")
    a, b = make_spec(cfg), make_spec(cfg)
    assert a.num_actions == cfg.codebook_size == 64 and a.act_dim == 17
    np.testing.assert_array_equal(a.action_table, b.action_table)
    assert np.all(a.action_table[0] == (a.action_low + a.action_high) / 2)
    assert np.all(a.action_table >= a.action_low) and np.all(a.action_table <= a.action_high)
    assert len({tuple(r) for r in a.action_table.tolist()}) == 64  # distinct actions
    spread = a.action_table[1:].std(0) / (a.action_high - a.action_low)
    assert np.all(spread > 0.05), spread  # spread over the box, not collapsed at the middle


def test_codebook_mode_refuses_missing_and_pickled_paths(tmp_path):
    with pytest.raises(EnvError, match="does not exist"):
        make_spec(_codebook_cfg(tmp_path / "missing.npy"))
    np.save(tmp_path / "obj.npy", np.array([[0.0], None], dtype=object), allow_pickle=True)
    with pytest.raises(EnvError, match="object/pickled arrays are refused"):
        make_spec(_codebook_cfg(tmp_path / "obj.npy"))

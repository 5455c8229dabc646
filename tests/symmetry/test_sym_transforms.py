"""Transition transforms against SERL's own pose math, box policies, K = 1, plain/jit/vmap, and the grid
(K, width) as per-run data: one compiled program for a vmapped batch of grids."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation as R

from symmgrid_mjx.robot import serl
from symmgrid_mjx.symmetry import (
    GridParams,
    PositionEntry,
    SymmetryConfig,
    TransitionLayout,
    apply_copy,
    copy_displacements,
    draw_copies,
    grid_translations,
    inverse_shift_homographies,
    precompute_inverse_homographies,
    project,
    warp_images,
)

M = np.array([[-66.3742, 99.7526, 62.9547], [5.5959, 4.3313, 21.4402], [-1.0581, 0.0157, 1]])
TASK = serl.PEG_INSERT


def _episode_states(rng, b):
    """b (state, next_state, reset_pose, tcp7, next_tcp7) from SERL-like random resets (rz +-pi/6)."""
    reset6 = np.array(TASK.reset_pose) + np.concatenate(
        [rng.uniform(-0.05, 0.05, (b, 2)), np.zeros((b, 3)), rng.uniform(-np.pi / 6, np.pi / 6, (b, 1))], 1)
    reset7 = np.asarray(serl.pose6_to_pose7(reset6), np.float64)
    tcp7 = reset7.copy()
    tcp7[:, :3] += rng.uniform(-0.04, 0.04, (b, 3))
    nxt7 = tcp7.copy()
    nxt7[:, :3] += rng.uniform(-0.01, 0.01, (b, 3))
    vel, f, tq, g = rng.normal(size=(b, 6)), rng.normal(size=(b, 3)), rng.normal(size=(b, 3)), rng.random(b)
    st = np.asarray(serl.flat_state(tcp7, vel, f, tq, g, reset7))
    nst = np.asarray(serl.flat_state(nxt7, vel, f, tq, g, reset7))
    return st, nst, reset7.astype(np.float32), tcp7, nxt7, (vel, f, tq, g)


def _layout(**kw):
    return TransitionLayout.create(ego_keys=("wrist_1",), exo={"front": M}, **kw)


@pytest.mark.parametrize("frame", ["relative", "base"])
def test_translation_matches_serl_relative_frame(frame):
    rng = np.random.default_rng(0)
    cfg = SymmetryConfig(K=5, width=0.2, frame=frame)
    st, nst, reset7, tcp7, nxt7, (vel, f, tq, g) = _episode_states(rng, 16)
    k = jnp.asarray(rng.integers(0, 25, 16))
    obs, nobs = apply_copy(cfg, _layout(), {"state": st}, {"state": nst}, reset7, k)
    t = grid_translations(5, 0.2)[np.asarray(k)]
    t3 = np.concatenate([t, np.zeros((16, 1))], 1)
    rot = R.from_quat(reset7[:, 3:]).as_matrix()
    d_base = np.einsum("bij,bj->bi", rot, t3) if frame == "relative" else t3
    # the state SERL would observe had the robot stood at p + d_base, same reset pose
    moved = tcp7.copy()
    moved[:, :3] += d_base
    moved_n = nxt7.copy()
    moved_n[:, :3] += d_base
    pose = serl.STATE_SLICES["tcp_pose"]
    want, want_n = (np.asarray(serl.flat_state(x, vel, f, tq, g, reset7)) for x in (moved, moved_n))
    np.testing.assert_allclose(obs["state"][:, pose], want[:, pose], atol=2e-5)
    np.testing.assert_allclose(nobs["state"][:, pose], want_n[:, pose], atol=2e-5)
    # twist, wrench, gripper (and orientation) unchanged, as the method specifies
    rest = np.r_[0:4, 7:19]
    np.testing.assert_array_equal(obs["state"][:, rest], st[:, rest])
    if frame == "relative":  # the reference: t_k added to the relative x, y only
        np.testing.assert_allclose(obs["state"][:, 4:6] - st[:, 4:6], t, atol=1e-6)
        np.testing.assert_array_equal(obs["state"][:, 6:], st[:, 6:])
    _, db = copy_displacements(cfg, jnp.asarray(t, jnp.float32), reset7)
    np.testing.assert_allclose(db, d_base, atol=1e-6)


def test_extra_positions_and_untouched_entries():
    layout = TransitionLayout.create(
        ego_keys=(), extra_positions=[(19, 20), PositionEntry(21, 22, None, "relative")], state_dim=23)
    cfg = SymmetryConfig(K=3, width=0.1, frame="base")
    rng = np.random.default_rng(1)
    st = rng.normal(size=(8, 23)).astype(np.float32)
    reset = np.asarray(serl.pose6_to_pose7(np.array([0.5, 0, 0.2, np.pi, 0, 0.3])), np.float32)
    reset = np.broadcast_to(reset, (8, 7))
    k = jnp.arange(8)
    out, _ = apply_copy(cfg, layout, {"state": st}, {"state": st}, reset, k)
    t = grid_translations(3, 0.1)[:8]
    d_rel = np.einsum("bji,bj->bi", R.from_quat(reset[:, 3:]).as_matrix(), np.c_[t, np.zeros(8)])
    np.testing.assert_allclose(out["state"][:, 19:21] - st[:, 19:21], t, atol=1e-6)  # base-frame target
    np.testing.assert_allclose(out["state"][:, 21:23] - st[:, 21:23], d_rel[:, :2], atol=1e-6)
    np.testing.assert_allclose(out["state"][:, 4:7] - st[:, 4:7], d_rel, atol=1e-6)
    untouched = [i for i in range(23) if i not in (4, 5, 6, 19, 20, 21, 22)]
    np.testing.assert_array_equal(out["state"][:, untouched], st[:, untouched])


@pytest.mark.parametrize("frame", ["relative", "base"])
def test_exo_warp_uses_world_plane_displacement(frame):
    """A dot on the table at p moves to M (p + D) with D the base-frame displacement of the copy."""
    cfg = SymmetryConfig(K=3, width=0.1, frame=frame)
    reset = np.asarray(serl.pose6_to_pose7(np.array([0.5, 0, 0.2, np.pi, 0, 0.4])), np.float32)[None]
    p = np.array([0.05, 0.0])
    img = np.zeros((1, 128, 128, 3), np.uint8)
    u, v = np.round(project(M, p[None])[0]).astype(int)
    img[0, v - 1:v + 2, u - 1:u + 2] = 255
    wrist = np.random.default_rng(2).integers(0, 256, (1, 16, 16, 3), dtype=np.uint8)
    obs = {"state": np.zeros((1, 19), np.float32), "front": img, "wrist_1": wrist}
    k = jnp.array([2])  # offset (-0.0333, +0.0333)
    o, n = apply_copy(cfg, _layout(), obs, obs, reset, k)
    t = np.r_[grid_translations(3, 0.1)[2], 0.0]
    d = (R.from_quat(reset[0, 3:]).as_matrix() @ t if frame == "relative" else t)[:2]
    ys, xs = np.nonzero(np.asarray(o["front"][0, ..., 0]) > 60)
    target = project(M, (p + d)[None])[0] + ([u, v] - project(M, p[None])[0])
    assert np.hypot(xs.mean() - target[0], ys.mean() - target[1]) < 1.0
    assert np.array_equal(o["front"], n["front"])  # same k for obs and next_obs
    assert np.array_equal(o["wrist_1"], wrist)  # egocentric: unchanged
    if frame == "relative":  # rx = pi flips y: the relative +y shift is a world -y shift
        assert np.sign(d[1]) == -np.sign(t[1])


def test_k1_and_identity_copy_are_exact():
    rng = np.random.default_rng(3)
    st, nst, reset7, *_ = _episode_states(rng, 4)
    img = rng.integers(0, 256, (4, 32, 32, 3), dtype=np.uint8)
    obs, nobs = {"state": st, "front": img, "wrist_1": img}, {"state": nst, "front": img, "wrist_1": img}
    o, n = apply_copy(SymmetryConfig(K=1), _layout(), obs, nobs, reset7, jnp.zeros(4, jnp.int32))
    assert all(np.array_equal(o[k], obs[k]) and np.array_equal(n[k], nobs[k]) for k in obs)
    for frame in ("relative", "base"):  # the centre copy of an odd grid is the original
        o, n = apply_copy(SymmetryConfig(K=27, frame=frame), _layout(), obs, nobs, reset7, jnp.full(4, 364))
        assert all(np.array_equal(o[k], obs[k]) and np.array_equal(n[k], nobs[k]) for k in obs)


def _box_cfg(mode, frame="relative"):
    lo, hi = TASK.box_low[:2], TASK.box_high[:2]  # SERL's absolute safety box (base frame)
    return SymmetryConfig(K=9, width=0.3, frame=frame, out_of_box=mode, box_low=lo, box_high=hi)


def _brute_in_box(cfg, tcp7, nxt7, reset7, k, K=None, W=None):
    t = np.c_[grid_translations(K or cfg.K, W or cfg.width)[k], np.zeros(len(k))]
    rot = R.from_quat(reset7[:, 3:]).as_matrix()
    d = np.einsum("bij,bj->bi", rot, t) if cfg.frame == "relative" else t
    lo, hi = np.array(cfg.box_low), np.array(cfg.box_high)
    inside = lambda p: np.all((p[:, :2] + d[:, :2] >= lo) & (p[:, :2] + d[:, :2] <= hi), 1)  # noqa: E731
    return inside(tcp7) & inside(nxt7)


@pytest.mark.parametrize("frame", ["relative", "base"])
def test_mask_flags_exactly_the_out_of_box_copies(frame):
    rng = np.random.default_rng(4)
    cfg = _box_cfg("mask", frame)
    st, nst, reset7, tcp7, nxt7, _ = _episode_states(rng, 512)
    k, valid = draw_copies(cfg, _layout(), jax.random.key(0), st, nst, reset7)
    ref = _brute_in_box(cfg, tcp7, nxt7, reset7, np.asarray(k))
    agree = np.asarray(valid, bool) == ref
    assert agree.mean() > 0.995  # (float32 vs float64 only at the box edge)
    assert 0.03 < ref.mean() < 0.97  # both outcomes occur (W = 0.3 vs a 0.1 m box: few in-box)


def test_resample_draws_uniformly_among_in_box_copies():
    rng = np.random.default_rng(5)
    cfg = _box_cfg("resample")
    st, nst, reset7, tcp7, nxt7, _ = _episode_states(rng, 1)
    n = 6000
    rep = lambda a: np.repeat(a, n, 0)  # noqa: E731
    draw = jax.jit(lambda *a: draw_copies(cfg, _layout(), *a))
    k, valid = draw(jax.random.key(1), rep(st), rep(nst), rep(reset7))
    k = np.asarray(k)
    ok = _brute_in_box(cfg, rep(tcp7)[:81], rep(nxt7)[:81], rep(reset7)[:81], np.arange(81))
    assert 5 < ok.sum() < 81 and np.all(np.asarray(valid) == 1.0)
    assert set(np.unique(k)) <= set(np.nonzero(ok)[0])
    counts = np.bincount(k, minlength=81)[ok]
    assert stats.chisquare(counts).pvalue > 1e-3
    # a transition with no in-box copy falls back to the original (k = -1, valid = 0)
    far = st.copy()
    far[:, 4] += 1.0
    k2, v2 = draw_copies(cfg, _layout(), jax.random.key(2), far, far, reset7)
    assert int(k2[0]) == -1 and float(v2[0]) == 0.0
    o, _ = apply_copy(cfg, _layout(), {"state": far}, {"state": far}, reset7, k2)
    np.testing.assert_array_equal(o["state"], far)


def test_keep_is_uniform_and_valid():
    st = np.zeros((20000, 19), np.float32)
    reset = np.tile(np.array([0.5, 0, 0.2, 0, 0, 0, 1], np.float32), (20000, 1))
    k, valid = draw_copies(SymmetryConfig(K=3), _layout(), jax.random.key(3), st, st, reset)
    assert np.all(np.asarray(valid) == 1.0)
    assert stats.chisquare(np.bincount(np.asarray(k), minlength=9)).pvalue > 1e-3


def test_apply_copy_plain_jit_vmap_agree():
    rng = np.random.default_rng(6)
    cfg, layout = SymmetryConfig(K=27, frame="relative"), _layout()
    st, nst, reset7, *_ = _episode_states(rng, 6)
    img = rng.integers(0, 256, (6, 24, 24, 3), dtype=np.uint8)
    obs, nobs = {"state": st, "front": img, "wrist_1": img}, {"state": nst, "front": img, "wrist_1": img}
    k = jnp.asarray(rng.integers(0, 729, 6))
    fn = lambda o, n, r, kk: apply_copy(cfg, layout, o, n, r, kk)  # noqa: E731
    outs = [fn(obs, nobs, reset7, k), jax.jit(fn)(obs, nobs, reset7, k),
            jax.jit(jax.vmap(fn))(obs, nobs, reset7, k)]
    for other in outs[1:]:
        for a, b in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(other), strict=True):
            assert np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max() <= (
                1 if a.dtype == np.uint8 else 1e-5)
    # and the warp applied is exactly H(D)^-1 of the world displacement
    t = jnp.asarray(grid_translations(27, 0.3)[np.asarray(k)], jnp.float32)
    _, d = copy_displacements(cfg, t, reset7)
    ref = warp_images(jnp.asarray(img), inverse_shift_homographies(M, d[:, :2]))
    assert np.abs(np.asarray(outs[0][0]["front"], int) - np.asarray(ref, int)).max() <= 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"ego_keys": ("front",), "exo": {"front": M}}, "both ego and exo"),
        ({"exo": {"front": np.zeros((3, 3))}}, "homography for 'front'"),
        ({"exo": {"front": np.eye(2)}}, "homography for 'front'"),
        ({"extra_positions": [(4, 30)]}, "state indices \\[30\\]"),
        ({"extra_positions": [(4, 7)]}, "repeat"),
        ({"ego_keys": ("state",)}, "state_key='state'"),
    ],
)
def test_layout_validation(kwargs, match):
    with pytest.raises(ValueError, match=match) as e:
        TransitionLayout.create(**kwargs)
    assert "\n" not in str(e.value)


def test_layout_from_task_and_hashable():
    lay = TransitionLayout.from_task(serl.OBJECT_RELOCATION, {"front": M})
    assert lay.ego_keys == ("wrist_1",) and lay.exo_keys == ("front",)
    np.testing.assert_array_equal(lay.homography("front"), M)
    assert hash(lay) == hash(TransitionLayout.from_task(serl.OBJECT_RELOCATION, {"front": M}))
    with pytest.raises(ValueError, match="front"):
        TransitionLayout.from_task(serl.OBJECT_RELOCATION)
    assert TransitionLayout.from_task(serl.PEG_INSERT).exo_keys == ()


def _grid(K, W):
    return GridParams(jnp.asarray(K, jnp.int32), jnp.asarray(W, jnp.float32))


@pytest.mark.parametrize("frame", ["relative", "base"])
def test_grid_as_data_gives_the_compile_time_copies(frame):
    """Every copy k of (K, W) passed as data equals grid_translations(K, W)[k], under a config whose
    own K and width differ, and equals what the config (K, W) itself gives."""
    rng = np.random.default_rng(7)
    layout = _layout()
    st, nst, reset7, *_ = _episode_states(rng, 1)
    fn = jax.jit(lambda g, o, n, r, k: apply_copy(SymmetryConfig(K=27, width=0.3, frame=frame), layout, o, n, r,
                                                  k, g))
    for K, W in ((1, 0.3), (2, 0.05), (3, 0.1), (9, 0.175), (27, 0.3)):
        k = jnp.arange(K * K)
        zero, nxt, reset = np.zeros((K * K, 19), np.float32), np.repeat(nst, K * K, 0), np.repeat(reset7, K * K, 0)
        o, n = fn(_grid(K, W), {"state": zero}, {"state": nxt}, reset, k)  # tcp at 0: its translation
        t = grid_translations(K, W)
        rot = R.from_quat(reset7[0, 3:]).as_matrix()
        d_rel = np.c_[t, np.zeros(K * K)] if frame == "relative" else np.c_[t, np.zeros(K * K)] @ rot
        np.testing.assert_allclose(o["state"][:, 4:7], d_rel, rtol=4e-7, atol=1e-8)
        np.testing.assert_allclose(n["state"][:, 4:7] - nxt[:, 4:7], d_rel, atol=1e-7)
        if frame == "relative":  # offsets 0.0 exactly where the grid has them
            assert np.array_equal(o["state"][:, 4:6] == 0.0, t == 0.0)
        static = apply_copy(SymmetryConfig(K=K, width=W, frame=frame), layout, {"state": zero}, {"state": nxt},
                            reset, k)
        # eager vs jitted float32 arithmetic: an ulp of the offsets (~0.15 m) apart at most
        np.testing.assert_allclose(o["state"], static[0]["state"], rtol=2e-7, atol=3e-8)


def test_one_program_for_a_vmapped_batch_of_grids():
    """K in 1, 3, 9, 27 x two widths in one jitted vmap: traced once (also for a second batch of grids),
    each row translated and warped by its own grid, K = 1 rows bit-exact (float images too)."""
    rng = np.random.default_rng(8)
    cfg, layout, b = SymmetryConfig(K=27, width=0.3, frame="relative"), _layout(), 32
    traces = []

    def run(grid, key, st, nst, reset, img, fimg):
        traces.append(1)
        k, valid = draw_copies(cfg, layout, key, st, nst, reset, grid)
        o, n = apply_copy(cfg, layout, {"state": st, "front": img, "wrist_1": fimg},
                          {"state": nst, "front": img, "wrist_1": fimg}, reset, k, grid)
        return k, valid, o, n

    jrun = jax.jit(jax.vmap(run))
    grids = [(K, W) for K in (1, 3, 9, 27) for W in (0.1, 0.3)]
    r = len(grids)
    data = [_episode_states(rng, b) for _ in range(r)]
    st, nst, reset7 = (np.stack([d[i] for d in data]) for i in range(3))
    img = rng.integers(0, 256, (r, b, 20, 20, 3), dtype=np.uint8)
    fimg = rng.normal(size=(r, b, 4, 4, 3)).astype(np.float32)
    for batch in (grids, grids[::-1]):
        g = GridParams(jnp.array([K for K, _ in batch], jnp.int32), jnp.array([W for _, W in batch], jnp.float32))
        k, valid, o, n = jax.device_get(jrun(g, jax.random.split(jax.random.key(len(traces)), r), st, nst, reset7,
                                             img, fimg))
        for i, (K, W) in enumerate(batch):
            assert np.all((0 <= k[i]) & (k[i] < K * K)) and np.all(valid[i] == 1.0)
            t = grid_translations(K, W)[k[i]]
            np.testing.assert_allclose(o["state"][i, :, 4:6] - st[i, :, 4:6], t, atol=2e-7)
            np.testing.assert_allclose(n["state"][i, :, 4:6] - nst[i, :, 4:6], t, atol=2e-7)
            np.testing.assert_array_equal(o["wrist_1"][i].view(np.uint32), fimg[i].view(np.uint32))  # ego
            d = np.einsum("bij,bj->bi", R.from_quat(reset7[i, :, 3:]).as_matrix(), np.c_[t, np.zeros(b)])
            ref = warp_images(jnp.asarray(img[i]), inverse_shift_homographies(M, d[:, :2]))
            assert np.abs(o["front"][i].astype(int) - np.asarray(ref, int)).max() <= 1
            assert np.array_equal(o["front"][i], n["front"][i])
            if K == 1:  # the untranslated copy: state and images bit for bit
                np.testing.assert_array_equal(o["state"][i].view(np.uint32), st[i].view(np.uint32))
                np.testing.assert_array_equal(o["front"][i], img[i])
            else:
                assert len(np.unique(k[i])) > 1 and not np.array_equal(o["front"][i], img[i])
    assert len(traces) == 1


@pytest.mark.parametrize("mode", ["keep", "mask"])
def test_data_k_draws_exactly_the_first_k2_indices_uniformly(mode):
    box = {} if mode == "keep" else {"box_low": (-10.0, -10.0), "box_high": (10.0, 10.0)}
    cfg = SymmetryConfig(K=9, width=0.3, out_of_box=mode, **box)
    n = 20000
    st = np.zeros((n, 19), np.float32)
    reset = np.tile(np.array([0.5, 0, 0.2, 0, 0, 0, 1], np.float32), (n, 1))
    draw = jax.jit(lambda g, key: draw_copies(cfg, _layout(), key, st, st, reset, g))
    for K in (1, 2, 3, 5, 12):  # data K may exceed the config's K outside "resample"
        k, valid = (np.asarray(x) for x in draw(_grid(K, 0.3), jax.random.key(K)))
        assert set(np.unique(k)) == set(range(K * K))
        assert np.all(valid == 1.0)
        if K > 1:
            assert stats.chisquare(np.bincount(k, minlength=K * K)).pvalue > 1e-3


def test_resample_with_a_smaller_data_k_stays_in_its_grid():
    rng = np.random.default_rng(9)
    cfg = _box_cfg("resample")  # config K = 9: 81 candidates
    st, nst, reset7, tcp7, nxt7, _ = _episode_states(rng, 1)
    n = 4000
    rep = lambda a: np.repeat(a, n, 0)  # noqa: E731
    draw = jax.jit(lambda g, key, *a: draw_copies(cfg, _layout(), key, *a, grid=g))
    seen_partial = False
    for K, W in ((3, 0.3), (5, 0.2), (7, 0.3), (9, 0.3)):
        k, valid = (np.asarray(x) for x in draw(_grid(K, W), jax.random.key(K), rep(st), rep(nst), rep(reset7)))
        ok = _brute_in_box(cfg, np.repeat(tcp7, K * K, 0), np.repeat(nxt7, K * K, 0), np.repeat(reset7, K * K, 0),
                           np.arange(K * K), K, W)
        assert k.max() < K * K
        if ok.any():
            assert set(np.unique(k)) == set(np.nonzero(ok)[0]) and np.all(valid == 1.0)
            seen_partial |= 0 < ok.sum() < K * K
        else:
            assert np.all(k == -1) and np.all(valid == 0.0)
    assert seen_partial
    # a box holding every copy: all K^2 indices of the data grid drawn, none beyond
    wide = SymmetryConfig(K=9, width=0.3, out_of_box="resample", box_low=(-10.0, -10.0), box_high=(10.0, 10.0))
    k, _ = draw_copies(wide, _layout(), jax.random.key(0), rep(st), rep(nst), rep(reset7), _grid(4, 0.3))
    assert set(np.unique(np.asarray(k))) == set(range(16))


def test_base_frame_warp_matches_the_precomputed_table():
    """frame="base" builds H^-1 per sample; the old fixed table of precompute_inverse_homographies (float64
    on the host) gives the same images, within a grey level where float32 rounding lands on a pixel edge."""
    rng = np.random.default_rng(10)
    st, nst, reset7, *_ = _episode_states(rng, 200)
    img = rng.integers(0, 256, (200, 24, 24, 3), dtype=np.uint8)
    nimg = rng.integers(0, 256, (200, 24, 24, 3), dtype=np.uint8)
    for K, W, cfg_k in ((5, 0.2, 5), (27, 0.3, 27), (5, 0.2, 27)):
        cfg = SymmetryConfig(K=cfg_k, width=0.3 if cfg_k == 27 else W, frame="base")
        k = jnp.asarray(rng.integers(0, K * K, 200))
        table = precompute_inverse_homographies(M, grid_translations(K, W))[np.asarray(k)]
        fn = jax.jit(apply_copy, static_argnums=(0, 1))
        o, n = fn(cfg, _layout(), {"state": st, "front": img}, {"state": nst, "front": nimg}, reset7, k, _grid(K, W))
        for out, src in ((o, img), (n, nimg)):
            diff = np.abs(np.asarray(out["front"], int) - np.asarray(warp_images(jnp.asarray(src), table), int))
            assert diff.max() <= 1 and (diff > 0).mean() < 1e-3

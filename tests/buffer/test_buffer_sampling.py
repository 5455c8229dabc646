"""Sampling: uniform k and index, equality in distribution with a materialised K^2 buffer, K = 1 is a
plain buffer, plain/jit/vmap agree, no retracing, demo/online mixing and the episode loader."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import LAYOUT, SHAPES, Stream, cfg, stamp, unstamp
from scipy import stats

from symmgrid_mjx.buffer import (
    ReplaySpec,
    init,
    insert,
    insert_episodes,
    insert_sequence,
    make_buffer,
    sample,
    sample_mixed,
    size,
)
from symmgrid_mjx.robot import serl
from symmgrid_mjx.symmetry import apply_copy


def _filled(K=27, n=4, capacity=64, steps=None, seed=0, frame="relative"):
    spec = ReplaySpec.create(LAYOUT, cfg(K, frame), n, capacity, SHAPES, 6)
    fns = make_buffer(spec)
    st = fns.init()
    stream = Stream(n, seed=seed, max_len=6)
    for _ in range(steps or spec.lane_capacity):
        st = fns.insert(st, stream.step())
    return spec, fns, st


def test_copy_index_and_real_index_uniform_chi_square():
    spec, fns, st = _filled(K=27, n=4, capacity=64, steps=300)  # wrapped several times
    n_valid = int(size(spec, st))
    ks, ids = [], []
    for i in range(80):
        b = fns.sample(st, jax.random.key(i), 256)
        ks.append(np.asarray(b["copy_index"]))
        ids.append(np.asarray(b["observations"]["state"][:, 0]))
    ks, ids = np.concatenate(ks), np.concatenate(ids)
    assert stats.chisquare(np.bincount(ks, minlength=729)).pvalue > 1e-3
    _, counts = np.unique(ids, return_counts=True)
    assert len(counts) == n_valid  # every valid transition is drawn, nothing else
    assert stats.chisquare(counts).pvalue > 1e-3


def test_sampling_equals_materialised_k2_buffer_in_distribution():
    """K = 3 over 6 real transitions with random images, tcp and reset rotations: each sample equals
    one of the 54 materialised copies, and the 54 are drawn uniformly."""
    K, n_real = 3, 6
    spec = ReplaySpec.create(LAYOUT, cfg(K, "relative"), 1, n_real, SHAPES, 6)
    rng = np.random.default_rng(0)
    imgs = rng.integers(0, 256, (n_real + 1, 2, 8, 8, 3), dtype=np.uint8)
    st = np.zeros((n_real + 1, 19), np.float32)
    st[:, 0] = np.arange(n_real + 1)
    st[:, 4:10] = rng.normal(0, 0.05, (n_real + 1, 6))
    reset6 = np.c_[rng.uniform(0.4, 0.6, n_real), np.zeros((n_real, 2)), np.full(n_real, np.pi),
                   np.zeros(n_real), rng.uniform(-0.5, 0.5, n_real)]
    reset7 = np.asarray(serl.pose6_to_pose7(reset6), np.float32)
    obs = lambda i: {"state": st[i], "wrist_1": imgs[i, 0], "front": imgs[i, 1]}  # noqa: E731
    seq = {"observations": jax.tree.map(lambda *x: np.stack(x)[:, None], *[obs(i) for i in range(n_real)]),
           "next_observations": jax.tree.map(lambda *x: np.stack(x)[:, None],
                                             *[obs(i + 1) for i in range(n_real)]),
           "actions": np.zeros((n_real, 1, 6), np.float32), "rewards": np.zeros((n_real, 1), np.float32),
           "masks": np.ones((n_real, 1), np.float32), "dones": np.zeros((n_real, 1), bool),
           "reset_pose": reset7[:, None]}
    state = jax.jit(lambda s, x: insert_sequence(spec, s, x))(init(spec), seq)
    # the materialised buffer: every (transition, k)
    allk = np.tile(np.arange(K * K), n_real)
    idx = np.repeat(np.arange(n_real), K * K)
    mo, mn = apply_copy(spec.symmetry, LAYOUT, jax.tree.map(lambda x: x[idx, 0], seq["observations"]),
                        jax.tree.map(lambda x: x[idx, 0], seq["next_observations"]), reset7[idx], allk)
    mo, mn = jax.device_get((mo, mn))
    key = np.c_[mo["state"], mn["state"]]
    smp = jax.jit(lambda s, k: sample(spec, s, k, 512))
    counts = np.zeros(len(idx), int)
    for i in range(12):
        b = jax.device_get(smp(state, jax.random.key(i)))
        bk = np.c_[b["observations"]["state"], b["next_observations"]["state"]]
        d = np.abs(bk[:, None, :] - key[None]).max(-1)
        match = np.argmin(d, 1)
        assert np.all(d[np.arange(len(match)), match] < 1e-5)
        assert np.all((d < 1e-5).sum(1) == 1)  # exactly one materialised entry
        assert np.array_equal(allk[match], b["copy_index"])
        for part, ref in (("observations", mo), ("next_observations", mn)):
            for cam in ("wrist_1", "front"):
                assert np.abs(b[part][cam].astype(int) - ref[cam][match].astype(int)).max() <= 1
        counts += np.bincount(match, minlength=len(idx))
    assert stats.chisquare(counts).pvalue > 1e-3


def test_k1_is_exactly_a_plain_buffer():
    rng = np.random.default_rng(1)
    spec = ReplaySpec.create(LAYOUT, cfg(1), 2, 10, SHAPES, 6)
    fns = make_buffer(spec)
    st = fns.init()
    stream = Stream(2, seed=1)
    store = {}
    img_for = lambda ids: np.stack([np.random.default_rng(int(i)).integers(0, 256, (8, 8, 3), np.uint8)  # noqa: E731
                                    for i in ids])
    for _ in range(23):
        tr = stream.step()  # a consistent stream: each obs id has one random image
        tr["observations"]["front"] = img_for(tr["observations"]["state"][:, 0])
        tr["next_observations"]["front"] = img_for(tr["next_observations"]["state"][:, 1])
        tr["observations"]["state"][:, 4:10] = rng.normal(size=(2, 6))
        for w in range(2):
            store[tr["observations"]["state"][w, 0]] = (tr["observations"]["front"][w],
                                                       tr["observations"]["state"][w], tr["actions"][w])
        st = fns.insert(st, tr)
    b = jax.device_get(fns.sample(st, jax.random.key(0), 64))
    assert np.all(b["copy_index"] == 0) and np.all(b["copy_valid"] == 1)
    for i, oid in enumerate(b["observations"]["state"][:, 0]):
        img, s, a = store[oid]
        assert np.array_equal(b["observations"]["front"][i], img)  # bit-exact: no warp, no translation
        assert np.array_equal(b["observations"]["state"][i], s)
        assert np.array_equal(b["actions"][i], a)
    assert np.array_equal(b["next_observations"]["front"], img_for(b["next_observations"]["state"][:, 1]))


def test_plain_jit_vmap_agree():
    spec = ReplaySpec.create(LAYOUT, cfg(27), 2, 12, SHAPES, 6)
    stream = Stream(2, seed=2)
    trs = [stream.step() for _ in range(8)]  # lane capacity 6: wraps
    plain = init(spec)
    for tr in trs:
        plain = insert(spec, plain, tr)
    fns = make_buffer(spec)
    jitted = fns.init()
    for tr in trs:
        jitted = fns.insert(jitted, tr)
    seq = jax.tree.map(lambda *x: np.stack(x), *trs)
    scanned = fns.insert_sequence(fns.init(), seq)
    for a, b, c in zip(*(jax.tree.leaves(x) for x in (plain, jitted, scanned)), strict=True):
        assert np.array_equal(a, b) and np.array_equal(a, c)
    key = jax.random.key(5)
    s_plain, s_jit = sample(spec, plain, key, 64), fns.sample(jitted, key, 64)
    for a, b in zip(jax.tree.leaves(s_plain), jax.tree.leaves(s_jit), strict=True):
        tol = 1 if a.dtype == np.uint8 else 1e-5
        assert np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max() <= tol
    # vmap over two independent buffers (e.g. seeds) and two keys
    other = init(spec)
    stream2 = Stream(2, seed=9)
    other = fns.insert_sequence(fns.init(), jax.tree.map(lambda *x: np.stack(x),
                                                         *[stream2.step() for _ in range(9)]))
    both = jax.tree.map(lambda x, y: jnp.stack([x, y]), plain, other)
    keys = jax.random.split(key, 2)
    vm = jax.jit(jax.vmap(lambda s, k: sample(spec, s, k, 32)))(both, keys)
    for i, stt in enumerate((plain, other)):
        single = fns.sample(stt, keys[i], 32)
        np.testing.assert_allclose(vm["observations"]["state"][i], single["observations"]["state"], atol=1e-5)
        assert np.array_equal(vm["copy_index"][i], single["copy_index"])
        assert np.abs(np.asarray(vm["observations"]["front"][i], int)
                      - np.asarray(single["observations"]["front"], int)).max() <= 1
    vins = jax.jit(jax.vmap(lambda s, tr: insert(spec, s, tr)))(
        both, jax.tree.map(lambda x: np.stack([x, x]), trs[0]))
    single = insert(spec, other, trs[0])
    assert all(np.array_equal(a[1], b) for a, b in zip(jax.tree.leaves(vins), jax.tree.leaves(single),
                                                        strict=True))


def test_no_retracing_across_inserts_and_samples():
    spec = ReplaySpec.create(LAYOUT, cfg(27), 3, 12, SHAPES, 6)
    traces = {"insert": 0, "sample": 0}

    def ins(s, tr):
        traces["insert"] += 1
        return insert(spec, s, tr)

    def smp(s, k):
        traces["sample"] += 1
        return sample(spec, s, k, 32)

    jins, jsmp = jax.jit(ins, donate_argnums=0), jax.jit(smp)
    st = init(spec)
    stream = Stream(3, seed=4, max_len=3)
    for i in range(40):
        st = jins(st, stream.step())
        if i % 5 == 4:
            jax.block_until_ready(jsmp(st, jax.random.key(i)))
    assert traces == {"insert": 1, "sample": 1}


def test_donation_reuses_the_state():
    spec, fns, st = _filled(K=3, n=2, capacity=8, steps=2)
    old = st.frames["front"]
    st = fns.insert(st, Stream(2, seed=5).step())
    assert old.is_deleted()  # donated: the caller's old buffers are consumed, storage updated in place
    assert np.array_equal(st.t, [3, 3])


def test_sample_mixed_half_and_half():
    spec_on, fns_on, on = _filled(K=27, n=4, capacity=32, seed=0)
    spec_demo = ReplaySpec.create(LAYOUT, cfg(27), 1, 40, SHAPES, 6)
    eps = []
    rng = np.random.default_rng(3)
    base = 5_000
    for length in (4, 1, 6):
        ids = base + np.arange(length + 1)
        base += 100
        o = lambda i: {"state": np.c_[i, np.roll(i, -1), np.zeros((len(i), 17))].astype(np.float32),  # noqa: E731
                       "wrist_1": stamp(i), "front": stamp(i + 1_000_000)}
        obs, nobs = o(ids[:-1]), o(ids[1:])
        nobs["state"][:, 1] = ids[1:]
        obs["state"][:, 1] = ids[1:]
        eps.append({"observations": obs, "next_observations": nobs,
                    "actions": rng.normal(size=(length, 6)).astype(np.float32),
                    "rewards": np.zeros(length, np.float32), "masks": np.ones(length, np.float32),
                    "dones": np.zeros(length, bool),
                    "reset_pose": np.tile([0.5, 0, 0.2, 1, 0, 0, 0], (length, 1))})
    demo = insert_episodes(spec_demo, init(spec_demo), eps)
    assert int(size(spec_demo, demo)) == 11
    b = jax.device_get(jax.jit(lambda a, d, k: sample_mixed(spec_on, a, spec_demo, d, k, 256))(
        on, demo, jax.random.key(0)))
    oid = b["observations"]["state"][:, 0]
    assert b["copy_index"].shape == (256,) and b["observations"]["front"].shape == (256, 8, 8, 3)
    assert np.all(oid[:128] < 5_000) and np.all(oid[128:] >= 5_000)
    for part, col in (("observations", 0), ("next_observations", 1)):  # demo episode ends are correct too
        assert np.array_equal(unstamp(b[part]["wrist_1"]), b[part]["state"][:, col])
        assert np.array_equal(unstamp(b[part]["front"]), b[part]["state"][:, col] + 1_000_000)
    assert len(np.unique(oid[128:])) == 11
    with pytest.raises(ValueError, match="fraction_a=0.0"):
        sample_mixed(spec_on, on, spec_demo, demo, jax.random.key(0), 256, 0.0)
    with pytest.raises(ValueError, match="num_worlds=1"):
        insert_episodes(spec_on, on, eps)


def test_invalid_transitions_are_never_sampled_and_the_rest_stay_uniform():
    """Delayed auto-reset inserts a reset-step transition that must never be drawn (`valid`=0)."""
    spec = ReplaySpec.create(LAYOUT, cfg(1), 4, 64, SHAPES, 6)
    fns = make_buffer(spec)
    st = fns.init()
    stream = Stream(4, seed=3, max_len=6)
    rng = np.random.default_rng(0)
    invalid_ids = set()
    for _ in range(40):
        tr = stream.step()
        valid = rng.random(4) > 0.3
        invalid_ids |= set(tr["observations"]["state"][~valid, 0].astype(int).tolist())
        st = fns.insert(st, {**tr, "valid": valid})
    ids = np.concatenate([np.asarray(fns.sample(st, jax.random.key(i), 128)["observations"]["state"][:, 0])
                          for i in range(30)]).astype(int)
    assert not set(ids.tolist()) & invalid_ids
    counts = np.bincount(ids)
    counts = counts[counts > 0]
    assert stats.chisquare(counts).pvalue > 1e-3

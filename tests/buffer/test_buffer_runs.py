"""Per-run data in one allocation: each run's real capacity (`lane_limit`) and grid (K, width), vmapped
runs in one program; and `max_transitions`, which shrinks the allocation without changing any sample."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import LAYOUT, SHAPES, Stream, cfg, unstamp

from symmgrid_mjx.buffer import ReplaySpec, init, insert, make_buffer, sample, sample_mixed, size
from symmgrid_mjx.symmetry import GridParams, grid_params, grid_translations


def _stack(tree, r):
    return jax.tree.map(lambda x: np.stack([x] * r), tree)


def test_per_run_capacity_evicts_fifo_at_its_own_limit():
    """Two runs, real capacities 10 and 24 over 2 worlds (lane limits 5 and 12) in one allocation of 24,
    fed the same stream: each holds exactly its own newest transitions per world, as a NumPy FIFO."""
    n = 2
    spec = ReplaySpec.create(LAYOUT, cfg(3), n, 24, SHAPES, 6, episode_length_hint=1)  # F = 2L + 1: no stale frame
    assert spec.lane_capacity == 12
    limits = (5, 12)
    states = jax.jit(jax.vmap(lambda c: init(spec, c)))(jnp.array([10, 24]))
    assert states.lane_limit.tolist() == list(limits)
    ins = jax.jit(jax.vmap(lambda s, tr: insert(spec, s, tr)), donate_argnums=0)
    smp = jax.jit(jax.vmap(lambda s, k: sample(spec, s, k, 256)))
    sizes = jax.jit(jax.vmap(lambda s: size(spec, s)))
    fifo = [[collections.deque(maxlen=lim) for _ in range(n)] for lim in limits]  # the reference
    stream = Stream(n, seed=11, max_len=7)
    for step in range(30):
        tr = stream.step()
        for r in range(2):
            for w in range(n):
                fifo[r][w].append(int(tr["observations"]["state"][w, 0]))
        states = ins(states, _stack(tr, 2))
        assert sizes(states).tolist() == [sum(len(q) for q in fifo[r]) for r in range(2)]
        if step in (3, 8, 29):  # before either wraps, after run 0 wrapped, after both did
            ids = [set() for _ in range(2)]
            for i in range(6):
                b = jax.device_get(smp(states, jax.random.split(jax.random.key(100 * step + i), 2)))
                for r in range(2):
                    oid = b["observations"]["state"][r, :, 0]
                    assert np.array_equal(unstamp(b["observations"]["wrist_1"][r]), oid)
                    assert np.array_equal(unstamp(b["next_observations"]["wrist_1"][r]),
                                          b["next_observations"]["state"][r, :, 1])
                    ids[r] |= set(oid.astype(int).tolist())
            for r in range(2):
                assert ids[r] == {i for q in fifo[r] for i in q}


def test_full_limit_run_equals_the_plain_buffer_and_init_clips():
    spec = ReplaySpec.create(LAYOUT, cfg(3), 2, 24, SHAPES, 6)
    stream = Stream(2, seed=12, max_len=4)
    trs = [stream.step() for _ in range(17)]
    plain, limited = init(spec), init(spec, 24)
    for tr in trs:
        plain, limited = insert(spec, plain, tr), insert(spec, limited, tr)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(limited), strict=True):
        assert np.array_equal(a, b)
    assert [int(init(spec, c).lane_limit) for c in (1, 9, 10, 11, 24, 10**12)] == [1, 5, 5, 6, 12, 12]
    assert int(jax.jit(lambda c: init(spec, c).lane_limit)(jnp.int32(1000))) == 12
    for bad in (0, -3, True):
        with pytest.raises(ValueError, match=f"capacity={bad!r}"):
            init(spec, bad)


@pytest.mark.parametrize(("min_len", "max_len", "hint", "frames"), [(1, 1, 1, 30), (1, 3, 1, 30), (5, 40, 5, 19)])
def test_max_transitions_shrinks_storage_and_changes_no_sample(min_len, max_len, hint, frames):
    """A run of 15 inserts over 4 worlds stores the same transitions and frames, and samples the same
    batches, in an allocation capped at 60 transitions as in one of 400, for episodes of >= hint steps
    (hint 1: episodes of length 1 move the frame cursor by 2 per insert, the worst case for the frame
    ring, and the cap is the 2T frames 15 inserts can write); with hint 5 the cap is 15 + 3 + 1 frames."""
    kw = dict(episode_length_hint=hint)
    full = ReplaySpec.create(LAYOUT, cfg(27), 4, 400, SHAPES, 6, **kw)
    capped = ReplaySpec.create(LAYOUT, cfg(27), 4, 400, SHAPES, 6, max_transitions=60, **kw)
    assert (full.lane_capacity, full.frame_capacity) == (100, 100 + -(-100 // hint) + 1)
    assert (capped.lane_capacity, capped.frame_capacity) == (15, frames)
    assert ReplaySpec.create(LAYOUT, cfg(27), 4, 400, SHAPES, 6, max_transitions=10**6, **kw) == full
    fa, fb = make_buffer(full), make_buffer(capped)
    a, b = fa.init(), fb.init()
    stream = Stream(4, seed=max_len, max_len=max_len, min_len=min_len)
    for _ in range(15):
        tr = stream.step()
        a, b = fa.insert(a, tr), fb.insert(b, tr)
    assert int(size(full, a)) == int(size(capped, b)) == 60
    assert sum(x.nbytes for x in jax.tree.leaves(b)) < 0.3 * sum(x.nbytes for x in jax.tree.leaves(a))
    for i in range(4):
        sa, sb = fa.sample(a, jax.random.key(i), 128), fb.sample(b, jax.random.key(i), 128)
        for x, y in zip(jax.tree.leaves(sa), jax.tree.leaves(sb), strict=True):
            assert np.array_equal(x, y)
    with pytest.raises(ValueError, match="max_transitions=0"):
        ReplaySpec.create(LAYOUT, cfg(27), 4, 400, SHAPES, 6, max_transitions=0)


def test_sample_takes_the_run_grid_as_data():
    """One K = 27 spec sampled with per-run grids: K = 1 is the plain buffer (copy 0, untranslated,
    bit-exact frames), grid_params(config) is the default, and a vmapped batch of grids traces once."""
    spec = ReplaySpec.create(LAYOUT, cfg(27), 2, 16, SHAPES, 6)
    fns = make_buffer(spec)
    st = fns.init()
    stream = Stream(2, seed=13, max_len=5)
    for _ in range(12):
        st = fns.insert(st, stream.step())
    key = jax.random.key(0)
    k1 = jax.device_get(fns.sample(st, key, 64, GridParams(jnp.int32(1), jnp.float32(0.3))))
    assert np.all(k1["copy_index"] == 0)
    np.testing.assert_array_equal(k1["observations"]["state"][:, 4:7], 0.0)  # the stream's tcp is 0
    assert np.array_equal(unstamp(k1["observations"]["front"]), k1["observations"]["state"][:, 0] + 1_000_000)
    default, given = fns.sample(st, key, 64), fns.sample(st, key, 64, grid_params(spec.symmetry))
    assert np.array_equal(default["copy_index"], given["copy_index"])
    for x, y in zip(jax.tree.leaves(default), jax.tree.leaves(given), strict=True):  # constant-folded vs traced
        assert np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)).max() <= (1 if x.dtype == np.uint8
                                                                                       else 3e-8)
    traces = []

    def smp(s, k, g):
        traces.append(1)
        return sample_mixed(spec, s, spec, s, k, 64, grid=g)

    vm = jax.jit(jax.vmap(smp, in_axes=(None, 0, 0)))
    Ks, Ws = np.array([1, 3, 9, 27, 5]), np.array([0.3, 0.1, 0.3, 0.175, 0.2], np.float32)
    for perm in (np.arange(5), np.arange(5)[::-1]):
        g = GridParams(jnp.asarray(Ks[perm], jnp.int32), jnp.asarray(Ws[perm]))
        b = jax.device_get(vm(st, jax.random.split(key, 5), g))
        for r, (K, W) in enumerate(zip(Ks[perm], Ws[perm], strict=True)):
            k = b["copy_index"][r]
            assert np.all((k >= 0) & (k < K * K)) and (K == 1 or len(np.unique(k)) > 1)
            rel = b["observations"]["state"][r, :, 4:6]  # relative frame: the tcp (0) plus t_k
            np.testing.assert_allclose(rel, grid_translations(int(K), float(W))[k], rtol=4e-7, atol=1e-9)
    assert len(traces) == 1

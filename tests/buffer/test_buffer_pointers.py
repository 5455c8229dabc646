"""Pointer frames: every stored and sampled image belongs to its transition, across episode ends and
many ring wrap-arounds; the two reference defects are absent; storage does not depend on K."""

import jax
import numpy as np
import pytest
from conftest import LAYOUT, SHAPES, Stream, cfg, unstamp

from symmgrid_mjx.buffer import ReplaySpec, init, insert, make_buffer, real_capacity, size
from symmgrid_mjx.symmetry import SymmetryConfig


def _spec(K=27, n=3, capacity=30, unit="real", hint=5, frame="relative"):  # F = 13 (odd)
    return ReplaySpec.create(LAYOUT, cfg(K, frame), n, capacity, SHAPES, 6, unit, episode_length_hint=hint)


def _check_all_valid(spec, st, expected_valid):
    """Exhaustive: every valid transition's obs/next frames carry its ids. Returns #wrap cases seen."""
    F, L = spec.frame_capacity, int(st.lane_limit)
    wraps = 0
    for w in range(spec.num_worlds):
        t, oldest = int(st.t[w]), int(st.oldest[w])
        assert t - oldest == expected_valid[w]
        for j in range(oldest, t):
            s = j % L
            f0 = int(st.obs_frame[w, s])
            oid, nid = st.state[w, s, 0], st.next_state[w, s, 1]
            assert unstamp(st.frames["wrist_1"][w, f0 % F]) == oid
            assert unstamp(st.frames["front"][w, f0 % F]) == oid + 1_000_000
            assert unstamp(st.frames["wrist_1"][w, (f0 + 1) % F]) == nid
            assert unstamp(st.frames["front"][w, (f0 + 1) % F]) == nid + 1_000_000
            assert st.rewards[w, s] == oid
            wraps += (f0 % F) == F - 1
        # maximality: the transition just before `oldest` (if still in the ring) lost its obs frame
        if oldest > max(0, t - L):
            s = (oldest - 1) % L
            assert unstamp(st.frames["wrist_1"][w, int(st.obs_frame[w, s]) % F]) != st.state[w, s, 0]
    return wraps


@pytest.mark.parametrize("max_len, run_capacity", [(1, None), (5, None), (40, None), (1, 21), (5, 21)])
def test_pointers_exhaustive_over_7x_capacity(max_len, run_capacity):
    """run_capacity 21 of an allocation of 30 (3 worlds): a ring of 7 per lane in slots for 10."""
    spec = _spec()
    fns = make_buffer(spec)
    st = fns.init(run_capacity)
    L = spec.lane_capacity if run_capacity is None else 7
    assert int(st.lane_limit) == L
    stream = Stream(spec.num_worlds, seed=max_len, max_len=max_len)
    frames_hi = np.zeros(spec.num_worlds, int)  # host model of the frame cursor
    obs_abs = [[] for _ in range(spec.num_worlds)]
    wraps = ends = 0
    for step in range(7 * L):
        tr = stream.step()
        for w in range(spec.num_worlds):
            obs_abs[w].append(frames_hi[w])
        hi = frames_hi + 2
        frames_hi = frames_hi + 1 + tr["dones"]
        ends += tr["dones"].sum()
        st = fns.insert(st, tr)
        t = step + 1
        expected = [sum(1 for j in range(max(0, t - L), t)
                        if obs_abs[w][j] >= hi[w] - spec.frame_capacity) for w in range(spec.num_worlds)]
        if step % 3 == 0 or step > 6 * L:
            wraps += _check_all_valid(spec, jax.device_get(st), expected)
    assert ends > 5 and wraps > 0  # episode ends and the ring's wrap (obs at slot F-1, next at 0) covered
    if max_len == 40:  # long episodes: the lanes are full
        assert int(size(spec, st)) == spec.capacity
    if run_capacity is not None:  # nothing was written past the run's ring
        assert not np.any(np.asarray(st.state)[:, L:]) and not np.any(np.asarray(st.valid)[:, L:])


def test_two_buffers_share_the_worlds_episode_by_episode():
    """Two policies' buffers over the same N worlds (relocation's forward/backward): each episode goes whole
    to the buffer of the policy that acts in it (`insert(..., active=)`); every stored transition of either
    buffer still carries its own frames, across many episode switches and ring wrap-arounds, and the two
    hold exactly the transitions given to each."""
    spec = _spec(n=3, capacity=30)
    bufs = [init(spec), init(spec)]
    stream = Stream(spec.num_worlds, seed=3, max_len=4)
    owner = np.zeros(spec.num_worlds, int)  # the policy of each world's current episode
    ids = [[[] for _ in range(spec.num_worlds)] for _ in range(2)]  # obs ids given to each buffer, per lane
    switches = 0
    for _ in range(8 * spec.lane_capacity):
        tr = stream.step()
        for p in range(2):
            bufs[p] = insert(spec, bufs[p], tr, active=owner == p)
            for w in np.flatnonzero(owner == p):
                ids[p][w].append(int(tr["observations"]["state"][w, 0]))
        flip = tr["dones"] & (stream.rng.random(spec.num_worlds) < 0.5)
        switches += int(flip.sum())
        owner = np.where(flip, 1 - owner, owner)
    assert switches > 10
    for p in range(2):
        st = jax.device_get(bufs[p])
        assert np.array_equal(st.t, [len(x) for x in ids[p]])  # a lane counts only what it was given
        for w in range(spec.num_worlds):
            held = [int(st.state[w, j % spec.lane_capacity, 0]) for j in range(int(st.oldest[w]), int(st.t[w]))]
            assert held and held == ids[p][w][len(ids[p][w]) - len(held):]  # the newest, in order
        expected = [int(st.t[w]) - int(st.oldest[w]) for w in range(spec.num_worlds)]
        _check_all_valid(spec, st, expected)
        b = jax.device_get(make_buffer(spec).sample(bufs[p], jax.random.key(p), 64))
        assert np.array_equal(unstamp(b["observations"]["wrist_1"]), b["observations"]["state"][:, 0])
        assert np.array_equal(unstamp(b["next_observations"]["wrist_1"]), b["next_observations"]["state"][:, 1])
        assert set(b["observations"]["state"][:, 0].astype(int)) <= {i for lane in ids[p] for i in lane}


@pytest.mark.parametrize("frame", ["relative", "base"])
def test_sampled_images_belong_to_their_transition_100pct(frame):
    # virtual capacity as in the paper's semantics: 27^2 * 24 virtual entries = 24 real transitions
    spec = _spec(K=27, n=4, capacity=729 * 24, unit="virtual", frame=frame)
    assert spec.capacity == 24
    fns = make_buffer(spec)
    st = fns.init()
    stream = Stream(spec.num_worlds, seed=7, max_len=4)
    for _ in range(5 * spec.lane_capacity):
        st = fns.insert(st, stream.step())
    hits = 0
    for i in range(8):
        b = jax.device_get(fns.sample(st, jax.random.key(i), 256))
        oid, nid = b["observations"]["state"][:, 0], b["next_observations"]["state"][:, 1]
        assert np.array_equal(unstamp(b["observations"]["wrist_1"]), oid)
        assert np.array_equal(unstamp(b["observations"]["front"]), oid + 1_000_000)  # warped exo frame
        assert np.array_equal(unstamp(b["next_observations"]["wrist_1"]), nid)
        assert np.array_equal(unstamp(b["next_observations"]["front"]), nid + 1_000_000)
        assert np.array_equal(b["rewards"], oid)
        assert np.all(nid > 0) and np.all(oid > 0)
        hits += len(oid)
    assert hits == 8 * 256


def test_reference_defects_absent_by_construction():
    """Defect 1: the image ring was sized ceil(capacity / K^2) (T + 1) against a state ring of
    `capacity`. Ours is sized from real transitions per lane, identically for every K, and always has
    F >= L + 1 slots. Defect 2: the frame window at the wrap used a negative index; ours addresses
    frame f + 1 modulo F (checked exhaustively, wrap cases included, above)."""
    for unit, cap in (("real", 500), ("virtual", 729 * 500)):
        specs = [ReplaySpec.create(LAYOUT, SymmetryConfig(K=K, width=0.3), 5, cap if unit == "real" else cap,
                                   SHAPES, 6, "real") for K in (1, 3, 27)]
        assert len({(s.lane_capacity, s.frame_capacity) for s in specs}) == 1
        for s in specs:
            assert s.frame_capacity >= s.lane_capacity + 1
    v = ReplaySpec.create(LAYOUT, SymmetryConfig(K=27, width=0.3), 5, 729 * 500, SHAPES, 6, "virtual")
    assert v.capacity == 500 and v.frame_capacity * v.num_worlds >= v.capacity + v.num_worlds


def test_bytes_per_transition_independent_of_K_and_matches_allocation():
    sizes = {}
    for K in (1, 3, 27):
        spec = ReplaySpec.create(LAYOUT, SymmetryConfig(K=K, width=0.3), 2, 64, SHAPES, 6)
        st = init(spec)
        nbytes = sum(x.nbytes for x in jax.tree.leaves(st))
        per = nbytes / spec.capacity
        assert abs(per - spec.bytes_per_transition) < 32 / spec.capacity + 1e-9  # only the counters differ
        sizes[K] = per
    assert sizes[1] == sizes[3] == sizes[27]
    frame_bytes = 2 * 8 * 8 * 3
    spec = ReplaySpec.create(LAYOUT, SymmetryConfig(K=27, width=0.3), 2, 64, SHAPES, 6)
    assert frame_bytes <= spec.bytes_per_transition - 200 <= 1.2 * frame_bytes


def test_capacity_units_and_validation():
    lay, c27 = LAYOUT, SymmetryConfig(K=27, width=0.3)
    assert real_capacity(3_600_000, "virtual", 27) == 4938 and real_capacity(4938, "real", 27) == 4938
    assert real_capacity(8, "virtual", 2) == 2 and real_capacity(7, "virtual", 1) == 7
    for args, match in [((100, "virtual", 27), "K\\^2=729"), ((10, "rows", 3), "capacity_unit='rows'"),
                        ((0, "real", 3), "capacity=0"), ((10, "real", 0), "K=0")]:
        with pytest.raises(ValueError, match=match) as e:
            real_capacity(*args)
        assert "\n" not in str(e.value)
    assert ReplaySpec.create(lay, c27, 1, 3_600_000, SHAPES, 6, "virtual").capacity == 4938
    s = ReplaySpec.create(lay, c27, 8, 4938 * 729, SHAPES, 6, "virtual")
    assert s.capacity == 4944 and s.lane_capacity == 618  # rounded up to a multiple of N
    assert ReplaySpec.create(lay, c27, 1, 100, SHAPES, 6).virtual_capacity == 72_900
    for args, match in [((0, 10), "num_worlds=0"), ((1, 0), "capacity=0"), ((1, 100, "virtual"), "K\\^2=729"),
                        ((1, 10, "rows"), "capacity_unit='rows'")]:
        with pytest.raises(ValueError, match=match):
            ReplaySpec.create(lay, c27, args[0], args[1], SHAPES, 6, *args[2:])
    with pytest.raises(ValueError, match="image keys"):
        ReplaySpec.create(lay, c27, 1, 10, {"wrist_1": (8, 8, 3)}, 6)
    spec = ReplaySpec.create(lay, c27, 2, 10, SHAPES, 6)
    tr = Stream(2).step()
    tr["actions"] = tr["actions"][:, :5]
    with pytest.raises(ValueError, match="actions has shape \\(2, 5\\)"):
        insert(spec, init(spec), tr)
    tr = Stream(3).step()
    with pytest.raises(ValueError, match="has shape \\(3, "):
        insert(spec, init(spec), tr)

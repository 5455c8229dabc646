"""Grid formula (NumPy reference and the traced one), identity/odd/even properties, config validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.symmetry import (
    GridParams,
    SymmetryConfig,
    copy_translation,
    grid_offsets,
    grid_params,
    grid_translations,
    identity_copy_index,
)


def test_paper_grid_k27_w030():
    o = grid_offsets(27, 0.30)
    assert o.shape == (27,)
    np.testing.assert_allclose(np.diff(o), 0.30 / 27)  # 11.1 mm pitch
    assert abs(0.30 / 27 - 0.0111) < 1e-4
    np.testing.assert_allclose([o[0], o[-1]], [-0.30 / 2 + 0.30 / 54, 0.30 / 2 - 0.30 / 54])
    assert abs(o[-1] - 0.1444) < 1e-4 and abs(o[0] + 0.1444) < 1e-4
    # the paper's absolute form: t_b = (p - W/2) + (2b - 1) W / (2K), b = 1..K, for p = 0.42
    p, b = 0.42, np.arange(1, 28)
    np.testing.assert_allclose(p + o, (p - 0.15) + (2 * b - 1) * 0.30 / 54)
    t = grid_translations(27, 0.30)
    assert t.shape == (729, 2)
    assert len({tuple(r) for r in np.round(t, 9)}) == 729
    np.testing.assert_allclose(t[5 * 27 + 3], [o[5], o[3]])  # k = i * K + j
    assert SymmetryConfig(K=27, width=0.30).num_copies == 729


def test_k1_is_identity_and_odd_even():
    np.testing.assert_array_equal(grid_translations(1, 0.3), [[0.0, 0.0]])
    assert identity_copy_index(1) == 0
    for K in (3, 5, 27):
        t = grid_translations(K, 0.2)
        k0 = identity_copy_index(K)
        assert np.all(t[k0] == 0.0)
        assert np.sum(np.all(np.abs(t) < 1e-12, 1)) == 1
        np.testing.assert_allclose(t.mean(0), 0.0, atol=1e-12)  # centred on p
    for K in (2, 4, 26):
        t = grid_translations(K, 0.2)
        assert identity_copy_index(K) is None
        assert np.min(np.abs(grid_offsets(K, 0.2))) == pytest.approx(0.2 / (2 * K))
        assert not np.any(np.all(np.abs(t) < 1e-12, 1))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"K": 0}, "K=0"),
        ({"K": -3}, "K=-3"),
        ({"K": 2.5}, "K=2.5"),
        ({"K": True}, "K=True"),
        ({"width": 0.0}, "width=0.0"),
        ({"width": -0.1}, "width=-0.1"),
        ({"width": 0.5, "workspace_limit": 0.4}, "width=0.5.*0.4"),
        ({"frame": "world"}, "frame='world'"),
        ({"out_of_box": "clip"}, "out_of_box='clip'"),
        ({"out_of_box": "mask"}, "needs box_low"),
        ({"box_low": (0.1, 0.1), "box_high": (0.0, 0.2)}, "box_low"),
        ({"box_low": (0.1,), "box_high": (0.2, 0.2)}, "box_low"),
    ],
)
def test_config_validation_one_line_errors(kwargs, match):
    with pytest.raises(ValueError, match=match) as e:
        SymmetryConfig(**kwargs)
    assert "\n" not in str(e.value)


def test_config_hashable_and_defaults():
    a, b = SymmetryConfig(), SymmetryConfig()
    assert a == b and hash(a) == hash(b)
    assert (a.K, a.width, a.frame, a.out_of_box) == (27, 0.30, "relative", "keep")
    assert a.pitch == pytest.approx(0.30 / 27)
    with pytest.raises(ValueError, match="K=0"):
        grid_offsets(0, 0.3)


def test_traced_grid_matches_the_numpy_reference_in_one_compile():
    traces = []

    def fn(grid, k):
        traces.append(1)
        return copy_translation(grid, k)

    jfn = jax.jit(fn)
    kmax = 27 * 27
    for K, W in ((1, 0.3), (2, 0.2), (3, 0.1), (4, 0.175), (9, 0.15), (26, 0.3), (27, 0.3)):
        t = np.asarray(jfn(GridParams(jnp.int32(K), jnp.float32(W)), jnp.arange(kmax) % (K * K)), np.float64)
        ref = grid_translations(K, W)[np.arange(kmax) % (K * K)]
        np.testing.assert_allclose(t, ref, rtol=4e-7, atol=0)  # float32 rounding of W and the division
        assert np.array_equal(t == 0.0, ref == 0.0)  # the centre of an odd grid is exactly 0.0
    assert len(traces) == 1
    g = grid_params(SymmetryConfig(K=9, width=0.15))
    assert (g.K.dtype, g.width.dtype, int(g.K), float(g.width)) == (jnp.int32, jnp.float32, 9, np.float32(0.15))
    # K, width and k broadcast together: one row per grid
    both = copy_translation(GridParams(jnp.array([[1], [3]], jnp.int32), jnp.array([[0.3], [0.1]])), jnp.zeros(5))
    np.testing.assert_allclose(both[0], 0.0, atol=0)
    np.testing.assert_allclose(both[1], np.broadcast_to(grid_translations(3, 0.1)[0], (5, 2)), rtol=4e-7)

"""benchmarks/homography_fidelity.py's border-replicated count (each pixel's warp source, none outside the image at
D = 0) and its buffer-turnover logic: the owner streams it builds and the project's replay buffer it drives (FIFO
eviction and ages as a plain count says, per policy)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
hf = pytest.importorskip("homography_fidelity")


def test_never_success_stream_is_forward_time_limit_episodes_with_a_reset_step_between() -> None:
    s = hf.never_success_stream(350, 100)
    assert (s["owner"] == 0).all()
    assert np.flatnonzero(s["done"]).tolist() == [99, 200, 301]  # 100 steps, then a reset step + 100 steps
    assert np.flatnonzero(~s["valid"]).tolist() == [100, 201, 302]


def test_tile_stream_repeats_whole_episodes_of_both_directions() -> None:
    # Head: forward steps 0-3 (done at 3); then reset+episode backward (4-7), forward (8-11), backward (12-15).
    owner = np.array([0] * 4 + [1] * 4 + [0] * 4 + [1] * 4, np.int32)
    done = np.zeros(16, bool)
    done[[3, 7, 11, 15]] = True
    valid = np.ones(16, bool)
    valid[[4, 8, 12]] = False
    s = hf.tile_stream({"owner": owner, "done": done, "valid": valid, "truncated": np.zeros(16, bool)}, 30)
    assert len(s["owner"]) == 30
    # The period is steps 4-11 (a backward then a forward episode), from the first reset step on.
    assert s["owner"].tolist() == owner[:4].tolist() + (owner[4:12].tolist() * 4)[:26]
    assert np.flatnonzero(~s["valid"]).tolist() == [4, 8, 12, 16, 20, 24, 28]


def test_simulated_buffers_evict_first_in_first_out_per_policy() -> None:
    """Virtual capacity 729 * 40: K = 27 holds 40 real transitions per policy, K = 1 and 3 all of them."""
    cfg = hf.robot_regime_config([1, 3, 27], 0.175, "virtual").with_overrides({"run.online_capacity": 729 * 40})
    s = hf.never_success_stream(150, 30)
    s["owner"] = (np.arange(150) >= 100).astype(np.int32)  # steps 0-99 forward's, 100-149 backward's
    rows = {(r["K"], r["policy"]): r for r in hf.simulate_buffers(cfg, s)}
    assert [rows[(k, "forward")]["real_capacity"] for k in (1, 3, 27)] == [29160, 3240, 40]
    f27, b27, f1 = rows[(27, "forward")], rows[(27, "backward")], rows[(1, "forward")]
    assert (f27["received"], f27["held"], f27["evicted"]) == (100, 40, 60)
    assert (b27["received"], b27["held"], b27["evicted"]) == (50, 40, 10)
    assert f1["evicted"] == 0 and f1["held"] == 100
    # Ages (150 - step) over the held valid steps: forward holds steps 60-99, all valid except the reset step 92.
    held = [t for t in range(60, 100) if s["valid"][t]]
    assert f27["mean_age_steps"] == pytest.approx(np.mean([150 - t for t in held]))
    assert f27["oldest_age_steps"] == 90


def _tilted_camera_homography(res: int) -> np.ndarray:
    """M of a camera 0.7 m above the table looking down at (0.3, 0, 0) from x = 1 m (like the peg's front camera)."""
    from symmgrid_mjx.symmetry.homography import camera_plane_homography, intrinsics_from_fovy, mujoco_camera_to_opencv

    pos = np.array([1.0, 0.0, 0.7])
    f = np.array([0.3, 0.0, 0.0]) - pos
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    xmat = np.stack([x, np.cross(x, f), -f], 1)  # MuJoCo camera axes as columns: it looks along its -z
    r_wc, t_wc = mujoco_camera_to_opencv(pos, xmat.ravel())
    return camera_plane_homography(intrinsics_from_fovy(45.0, res, res), r_wc, t_wc, 0.0)


def test_zero_shift_replicates_no_pixel_and_sources_are_the_warps() -> None:
    """D = 0 maps every pixel to itself (numerically inverting M T M^-1 put 7 of these 64 x 64 edge pixels outside);
    a shift replicates a border, at the sources the training's H(D)^-1 gives."""
    import jax.numpy as jnp

    from symmgrid_mjx.symmetry.homography import inverse_shift_homographies

    res = 64
    m = _tilted_camera_homography(res)
    d = np.array([[0.0, 0.0], [0.05, 0.0], [0.0, -0.05]])
    sx, sy, inside = hf.warp_sources(m, d, res)
    assert inside.shape == (3, res, res)
    assert int((~inside[0]).sum()) == 0
    vv, uu = np.meshgrid(np.arange(res, dtype=np.float64), np.arange(res, dtype=np.float64), indexing="ij")
    assert np.array_equal(sx[0], uu.ravel()) and np.array_equal(sy[0], vv.ravel())
    assert (~inside[1:]).sum((1, 2)).min() > 0  # a real shift does replicate a border
    hinv = np.asarray(inverse_shift_homographies(m, jnp.asarray(d)), np.float64)
    src = hinv @ np.stack([uu.ravel(), vv.ravel(), np.ones(res * res)], 0)
    np.testing.assert_allclose(src[:, 0] / src[:, 2], sx, atol=1e-3)
    np.testing.assert_allclose(src[:, 1] / src[:, 2], sy, atol=1e-3)

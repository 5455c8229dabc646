"""Shared helpers for the buffer tests: a stamped multi-world stream of transitions."""

import numpy as np
import pytest

from symmgrid_mjx.symmetry import SymmetryConfig, TransitionLayout

M = np.array([[-66.3742, 99.7526, 62.9547], [5.5959, 4.3313, 21.4402], [-1.0581, 0.0157, 1]])
HW = 8
SHAPES = {"wrist_1": (HW, HW, 3), "front": (HW, HW, 3)}
LAYOUT = TransitionLayout.create(ego_keys=("wrist_1",), exo={"front": M})


def stamp(ids):
    """Uniform-colour frames encoding an integer id (base 256 over 3 channels); warps keep them exact."""
    ids = np.asarray(ids, np.int64)
    c = np.stack([ids % 256, ids // 256 % 256, ids // 65536 % 256], -1).astype(np.uint8)
    return np.broadcast_to(c[..., None, None, :], ids.shape + (HW, HW, 3)).copy()


def unstamp(frames):
    f = np.asarray(frames).astype(np.int64)
    assert np.all(f == f[..., :1, :1, :]), "frame is not uniform: it was mixed with another frame"
    c = f[..., 0, 0, :]
    return c[..., 0] + 256 * c[..., 1] + 65536 * c[..., 2]


class Stream:
    """N worlds with auto-reset episodes of random length; every observation has a unique id.

    state[0] = obs id, state[1] = next-obs id (entries the symmetry leaves alone); images stamp the id
    (wrist_1: id, front: id + 1_000_000 so the cameras differ)."""

    def __init__(self, n, seed=0, max_len=5, action_dim=6, min_len=1):
        self.n, self.rng, self.max_len, self.action_dim = n, np.random.default_rng(seed), max_len, action_dim
        self.min_len = min_len
        self.next_id = 1
        self.cur = self._new(n)
        self.left = self.rng.integers(min_len, max_len + 1, n)

    def _new(self, k):
        ids = np.arange(self.next_id, self.next_id + k)
        self.next_id += k
        return ids

    def obs(self, ids):
        st = np.zeros((len(ids), 19), np.float32)
        st[:, 0] = ids
        return {"state": st, "wrist_1": stamp(ids), "front": stamp(ids + 1_000_000)}

    def step(self):
        nxt = self._new(self.n)  # the true next obs (final obs when the episode ends)
        self.left -= 1
        done = self.left == 0
        obs, nobs = self.obs(self.cur), self.obs(nxt)
        obs["state"][:, 1] = nxt
        nobs["state"][:, 1] = nxt
        tr = {
            "observations": obs,
            "actions": self.rng.normal(size=(self.n, self.action_dim)).astype(np.float32),
            "rewards": self.cur.astype(np.float32),
            "masks": np.where(done & (self.rng.random(self.n) < 0.5), 0.0, 1.0).astype(np.float32),
            "dones": done,
            "next_observations": nobs,
            "reset_pose": np.tile(np.array([0.5, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0], np.float32), (self.n, 1)),
        }
        reset_ids = self._new(int(done.sum()))  # auto-reset: a fresh obs, never the final one
        self.cur = np.where(done, 0, nxt)
        self.cur[done] = reset_ids
        self.left[done] = self.rng.integers(self.min_len, self.max_len + 1, int(done.sum()))
        return tr


@pytest.fixture
def layout():
    return LAYOUT


def cfg(K=27, frame="relative"):
    return SymmetryConfig(K=K, width=0.3, frame=frame)

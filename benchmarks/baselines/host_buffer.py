"""Host baseline: our rendition of the reference SymmGrid buffer (NumPy storage on the CPU, the copy
index drawn at sample time, the state translated in NumPy, one cv2.remap per exocentric image in a
Python loop with the K^2 inverse maps precomputed once). Used only as the benchmark's baseline.

Like the reference it adds t_k to the relative tcp x, y and warps with fixed maps (no per-transition
reset rotation). Unlike the reference it has neither of its two pointer defects: obs and next_obs
frames are simply stored per real transition (a plain ring), so its storage is 2 frames per camera.
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np


def _grid(K: int, width: float) -> np.ndarray:
    o = (2.0 * np.arange(1, K + 1) - 1.0 - K) * width / (2.0 * K)
    gx, gy = np.meshgrid(o, o, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], -1)


def inverse_maps(m: np.ndarray, translations: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(K^2, 2, H, W) float32 source maps of H(t_k)^-1 = M T(-t_k) M^-1 for cv2.remap."""
    h, w = hw
    m = np.asarray(m, np.float64)
    minv = np.linalg.inv(m)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(h * w)])
    out = np.empty((len(translations), 2, h, w), np.float32)
    for k, t in enumerate(translations):
        tm = np.array([[1.0, 0, -t[0]], [0, 1.0, -t[1]], [0, 0, 1.0]])
        s = m @ tm @ minv @ pix
        out[k] = (s[:2] / s[2]).reshape(2, h, w)
    return out


class HostSymmetricBuffer:
    """Ring of `capacity` real transitions in NumPy; sample() returns the augmented batch."""

    def __init__(self, capacity: int, state_dim: int, action_dim: int, image_shapes: Mapping[str, tuple],
                 exo_homographies: Mapping[str, np.ndarray], K: int, width: float,
                 tcp_xy: tuple[int, int] = (4, 5)) -> None:
        self.capacity, self.K, self.tcp_xy = capacity, K, tcp_xy
        self.t = _grid(K, width).astype(np.float32)
        self.exo = dict(exo_homographies)
        self.maps = {k: inverse_maps(m, self.t, image_shapes[k][:2]) for k, m in self.exo.items()}
        self.state = np.zeros((capacity, state_dim), np.float32)
        self.next_state = np.zeros_like(self.state)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.masks = np.zeros(capacity, np.float32)
        self.obs = {k: np.zeros((capacity,) + tuple(s), np.uint8) for k, s in image_shapes.items()}
        self.next_obs = {k: np.zeros_like(v) for k, v in self.obs.items()}
        self.ptr = self.size = 0

    @property
    def nbytes(self) -> int:
        arrs = [self.state, self.next_state, self.actions, self.rewards, self.masks,
                *self.obs.values(), *self.next_obs.values()]
        return sum(a.nbytes for a in arrs)

    def insert(self, tr: Mapping) -> None:
        """One transition per world; leaves have a leading axis N."""
        n = len(tr["rewards"])
        idx = (self.ptr + np.arange(n)) % self.capacity
        self.state[idx] = tr["observations"]["state"]
        self.next_state[idx] = tr["next_observations"]["state"]
        self.actions[idx], self.rewards[idx], self.masks[idx] = tr["actions"], tr["rewards"], tr["masks"]
        for k in self.obs:
            self.obs[k][idx] = tr["observations"][k]
            self.next_obs[k][idx] = tr["next_observations"][k]
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict:
        idx = rng.integers(0, self.size, batch_size)
        k = rng.integers(0, self.K * self.K, batch_size)
        x, y = self.tcp_xy
        st, nst = self.state[idx].copy(), self.next_state[idx].copy()
        for s in (st, nst):
            s[:, x] += self.t[k, 0]
            s[:, y] += self.t[k, 1]
        obs, nxt = {"state": st}, {"state": nst}
        for key in self.obs:
            o, n = self.obs[key][idx], self.next_obs[key][idx]
            if key in self.maps:  # the reference's per-image loop
                mp = self.maps[key]
                o = np.stack([cv2.remap(o[i], mp[k[i], 0], mp[k[i], 1], cv2.INTER_LINEAR,
                                        borderMode=cv2.BORDER_REPLICATE) for i in range(batch_size)])
                n = np.stack([cv2.remap(n[i], mp[k[i], 0], mp[k[i], 1], cv2.INTER_LINEAR,
                                        borderMode=cv2.BORDER_REPLICATE) for i in range(batch_size)])
            obs[key], nxt[key] = o, n
        return {"observations": obs, "actions": self.actions[idx], "rewards": self.rewards[idx],
                "masks": self.masks[idx], "next_observations": nxt, "copy_index": k}

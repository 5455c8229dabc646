"""Training configuration: one frozen, validated `TrainConfig`, its CLI flags and device profiles.

`profile="auto"` picks the settings for the device it runs on and says so in the run's log:
on a GPU SERL's (128^2 images, batch 256, 200k online buffer), on a CPU a small profile that shows
a first evaluation within minutes on 2 cores (fewer worlds, 32^2 images, batch 64, 8 eval episodes,
MuJoCo C physics: `EnvConfig.impl="c"`).
Flags given explicitly always win over the profile.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from symmgrid_mjx.robot import serl

PROFILES: dict[str, dict[str, Any]] = {
    "gpu": dict(num_worlds=64, image_size=128, batch_size=256, updates_per_iter=16, online_capacity=200_000,
                eval_episodes=50, eval_every=4096, env_steps=60_000, iters_per_call=8, checkpoint_every=16384,
                conv_trunk="patch4"),  # 1.7-2.1x the default trunk's updates/s on an H100, learns as fast
    "cpu": dict(num_worlds=8, image_size=32, batch_size=64, updates_per_iter=4, online_capacity=20_000,
                eval_episodes=8, eval_every=800, env_steps=8_000, iters_per_call=1, checkpoint_every=1600,
                impl="c"),  # 8,000 steps: 9.5 min on 2 cores, eval success 0 -> 0.38 (4,000 stopped at 0)
}
FRAMES = ("relative", "base")
OUT_OF_BOX = ("keep", "resample")  # the buffer's "mask" needs masked losses, which RLPD lacks
CAPACITY_UNITS = ("real", "virtual")
CONV_LOWERINGS = (  # = agents.networks.CONV_LOWERINGS (not imported: no jax here)
    "patches", "stem_patches", "s2d_stem", "pad_stem", "xla")
CONV_TRUNKS = ("default", "patch4")  # = the names of agents.networks.CONV_TRUNKS
GRAPH_MODES = ("auto", "warp", "warp_staged", "warp_staged_ex", "jax", "none")  # = envs.base.GRAPH_MODES
OPTIMIZER_LAYOUTS = ("tree", "flat")  # = AgentConfig.optimizer_layout's values
ACTOR_EMBEDDINGS = ("fresh", "reuse")  # = AgentConfig.actor_embedding's values
TARGET_BATCHINGS = ("per_update", "per_call")  # = AgentConfig.target_batching's values
IMPLS = ("warp", "c")  # the envs' physics (EnvConfig.impl; "jax" cannot render)


def auto_conv_lowering(num_seeds: int) -> str:
    """`conv_lowering="auto"`: `lax.conv` for one agent, patch matmuls for seeds vmapped together.

    Measured (benchmarks/RESULTS.md): one agent on an H100, xla 200 vs patches 183 critic upd/s (fp32,
    128^2), 293 vs 189 (bf16); on 2 CPU cores about level. Seeds vmapped together turn `lax.conv` into
    grouped convs: 3 seeds on an H100 trained 2,048 env steps in 19.8 s with patches (sharing the GPU with a
    second study) against 27.9 s with xla alone; on CPU, patches gained 11% there, xla lost 14%."""
    return "patches" if num_seeds > 1 else "xla"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    task: str = "peg_insert"
    K: int = 27
    width: float = 0.3
    frame: str = "relative"
    out_of_box: str = "keep"
    seed: int = 0
    num_seeds: int = 1  # seeds seed, seed+1, ... trained together (vmapped, one compile)
    num_devices: int = 1  # local devices the seed axis is sharded over (0: all); num_seeds must divide evenly
    profile: str = "auto"
    num_worlds: int = 64
    image_size: int = 128
    batch_size: int = 256
    updates_per_iter: int = 16  # critic updates per env step of all worlds (a multiple of critic_actor_ratio)
    critic_actor_ratio: int = 4
    online_capacity: int = 200_000
    capacity_unit: str = "real"
    demo_capacity: int = 10_000
    num_demos: int | None = None
    learning_starts: int = 200
    env_steps: int = 60_000
    eval_every: int = 4096
    eval_episodes: int = 50
    iters_per_call: int = 8
    checkpoint_every: int = 16384
    encoder: str = "conv"
    conv_trunk: str = "default"  # a named variant of the conv encoder's trunk (agents.networks.CONV_TRUNKS)
    compute_dtype: str = "float32"
    conv_lowering: str = "auto"  # how encoder convs are lowered (same function; see agents/networks.py)
    optimizer_layout: str = "tree"  # AgentConfig.optimizer_layout: Adam per leaf, or on one flat vector
    actor_embedding: str = "fresh"  # AgentConfig.actor_embedding: re-encode for the actor, or reuse
    target_batching: str = "per_update"  # AgentConfig.target_batching: per_call is an approximation
    state_only: bool = False
    graph_mode: str = "auto"  # the envs' Warp launch mode on a GPU (EnvConfig.graph_mode)
    impl: str = "warp"  # the envs' physics (EnvConfig.impl): MJX-Warp, or "c" (MuJoCo C; the CPU profile's)
    run_dir: str = "runs/default"
    resolved_profile: str = ""  # which profile filled the defaults (informational)

    def __post_init__(self) -> None:
        def bad(name: str, allowed: str) -> ValueError:
            return ValueError(f"{name}={getattr(self, name)!r} is invalid; allowed: {allowed}")

        serl.get_task_params(self.task)
        if not isinstance(self.K, int) or self.K < 1:
            raise bad("K", "a positive integer (K=1 is the SERL baseline)")
        if not isinstance(self.width, int | float) or not 0 < self.width <= 1.0:
            raise bad("width", "a width in (0, 1.0] m")
        choices = (("frame", FRAMES), ("out_of_box", OUT_OF_BOX), ("conv_lowering", ("auto", *CONV_LOWERINGS)),
                   ("conv_trunk", CONV_TRUNKS), ("optimizer_layout", OPTIMIZER_LAYOUTS),
                   ("actor_embedding", ACTOR_EMBEDDINGS), ("target_batching", TARGET_BATCHINGS),
                   ("graph_mode", GRAPH_MODES), ("impl", IMPLS), ("capacity_unit", CAPACITY_UNITS),
                   ("profile", ("auto", "gpu", "cpu", "none")))
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise bad(name, ", ".join(allowed))
        for name in ("num_seeds", "num_worlds", "image_size", "batch_size", "updates_per_iter", "critic_actor_ratio",
                     "online_capacity", "demo_capacity", "env_steps", "eval_every", "eval_episodes",
                     "iters_per_call", "checkpoint_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise bad(name, "a positive integer")
        if self.updates_per_iter % self.critic_actor_ratio:
            raise bad("updates_per_iter", f"a multiple of critic_actor_ratio={self.critic_actor_ratio}")
        if self.batch_size % 2:
            raise bad("batch_size", "an even number (half online, half demos)")
        if not isinstance(self.num_devices, int) or self.num_devices < 0:
            raise bad("num_devices", "0 (all local devices) or a positive integer")
        if self.num_devices > 1 and self.num_seeds % self.num_devices:
            raise bad("num_devices", f"a divisor of num_seeds={self.num_seeds} (each device trains whole seeds)")
        if not isinstance(self.learning_starts, int) or self.learning_starts < 0:
            raise bad("learning_starts", "a non-negative integer")
        if self.num_demos is not None and (not isinstance(self.num_demos, int) or self.num_demos < 1):
            raise bad("num_demos", "a positive integer")
        if self.conv_lowering == "auto":  # the resolved value is what config.json records
            object.__setattr__(self, "conv_lowering", auto_conv_lowering(self.num_seeds))

    @property
    def params(self) -> serl.TaskParams:
        return serl.get_task_params(self.task)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def resolve_profile(overrides: dict[str, Any], platform: str) -> TrainConfig:
    """Defaults <- profile for `platform` ('gpu'/'cpu') <- explicit overrides."""
    profile = overrides.get("profile", "auto")
    name = platform if profile == "auto" else profile
    base = dict(PROFILES.get(name, {}))
    base.update(overrides)
    base["resolved_profile"] = name
    return TrainConfig(**base)


def add_train_args(p: argparse.ArgumentParser) -> None:
    """Flags for `python -m symmgrid_mjx train`; unset flags fall back to the profile's values."""
    f = TrainConfig
    p.add_argument("--task", default=None, help=f"task (default {f.task})")
    p.add_argument("--K", type=int, default=None, help="grid size per axis (1 = SERL baseline; default 27)")
    p.add_argument("--width", type=float, default=None, help="symmetry workspace width W in m (default 0.3)")
    p.add_argument("--frame", choices=FRAMES, default=None, help="frame the translations are applied in")
    p.add_argument("--out-of-box", choices=OUT_OF_BOX, default=None, help="copies leaving the safety box")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--devices", dest="num_devices", type=int, default=None,
                   help="shard the seeds over this many local devices (0: all; default 1)")
    p.add_argument("--profile", choices=("auto", "gpu", "cpu", "none"), default=None,
                   help="defaults for this device (auto: by the JAX backend)")
    for name in ("num_seeds", "num_worlds", "image_size", "batch_size", "updates_per_iter", "online_capacity",
                 "demo_capacity", "num_demos", "learning_starts", "env_steps", "eval_every", "eval_episodes",
                 "iters_per_call", "checkpoint_every"):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=None)
    p.add_argument("--capacity-unit", choices=CAPACITY_UNITS, default=None,
                   help="online capacity counted in real transitions or virtual entries (x K^2, as the paper)")
    p.add_argument("--encoder", choices=("conv", "resnet10"), default=None)
    p.add_argument("--conv-trunk", choices=CONV_TRUNKS, default=None,
                   help="conv encoder trunk: default (3x3 convs, stride 2; the CPU profile's) or patch4 (a 4x4/4 "
                        "patchify stem; the GPU profile's)")
    p.add_argument("--compute-dtype", choices=("float32", "bfloat16"), default=None)
    p.add_argument("--conv-lowering", choices=("auto", *CONV_LOWERINGS), default=None,
                   help="how encoder convs become XLA ops (same function); auto (default): xla for one seed, "
                        "patches for seeds vmapped together")
    p.add_argument("--optimizer-layout", choices=OPTIMIZER_LAYOUTS, default=None,
                   help="Adam per parameter leaf (tree) or on one concatenated vector (flat; same arithmetic)")
    p.add_argument("--actor-embedding", choices=ACTOR_EMBEDDINGS, default=None,
                   help="the actor update re-encodes its batch (fresh) or reuses the embedding of the round's "
                        "last critic update (reuse: one encoder pass fewer per round)")
    p.add_argument("--target-batching", choices=TARGET_BATCHINGS, default=None,
                   help="critic targets per update (per_update: SERL) or all U of a training call at once from "
                        "its initial target critic and actor (per_call: an approximation, for throughput)")
    p.add_argument("--state-only", action="store_true", default=None, help="no cameras (smoke tests)")
    p.add_argument("--graph-mode", choices=GRAPH_MODES, default=None,
                   help="how the envs' Warp kernels are launched on a GPU (EnvConfig.graph_mode; auto: MJX's)")
    p.add_argument("--impl", choices=IMPLS, default=None,
                   help="the envs' physics: warp (MJX-Warp; the GPU profile's) or c (MuJoCo C on the host, one "
                        "callback per substep; the CPU profile's)")
    p.add_argument("--run-dir", default=None, help="output folder (default runs/<task>_K<K>_s<seed>)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue a run from its last checkpoint")


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    keys = [f.name for f in dataclasses.fields(TrainConfig)]
    return {k: getattr(args, k) for k in keys if getattr(args, k, None) is not None}


def load_run_config(run_dir: str | Path) -> TrainConfig:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise ValueError(f"--resume {str(run_dir)!r} is not a run directory (no config.json)")
    return TrainConfig.from_dict(json.loads(path.read_text()))

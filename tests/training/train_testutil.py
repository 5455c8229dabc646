"""Shared pieces of tests/training: the tiny state-only reach config, one demo transition, and the
multi-seed run sharded over 4 forced host devices (a subprocess: XLA_FLAGS must be set before JAX starts)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax.numpy as jnp

TINY = {"env.task": "peg_reach", "env.cameras": (), "run.num_worlds": 8, "symmetry.K": 3, "symmetry.width": 0.05,
        "run.batch_size": 64, "run.updates_per_iter": 8, "run.iters_per_call": 2, "run.learning_starts": 240,
        "run.eval_episodes": 8, "run.eval_every": 320, "run.env_steps": 960, "run.checkpoint_every": 320,
        "run.online_capacity": 4000, "run.demo_capacity": 500, "run.num_demos": 4,
        "run.seed": 1,  # a seed whose untrained policy fails (seed 0's initial actions happen to pass the goal)
        # 64-wide MLPs (SERL's 256): the tiny run's train calls ~2x faster on CPU; seeds 1, 2 and 3 each still
        # reached 1.0 eval success by 960 env steps.
        "agent.network.hidden_dims": (64, 64)}
NUM_SEEDS = 4  # the multi-seed trainer's (test_runner: vmapped = alone; test_sharding: 4 devices = 1 device)


def one_transition() -> dict:
    """One demo transition, so the demo buffer can be sampled before any demo rollout."""
    return {"observations": {"state": jnp.zeros((1, 19))}, "actions": jnp.zeros((1, 6)), "rewards": jnp.ones(1),
            "masks": jnp.zeros(1), "dones": jnp.ones(1, bool), "next_observations": {"state": jnp.zeros((1, 19))},
            "reset_pose": jnp.array([[0.5, 0, 0.2, 1, 0, 0, 0.0]])}


def multi_seed_config(cfg_dict: dict, **overrides):
    """The tiny run's resolved config with NUM_SEEDS seeds (and dotted-path `overrides`)."""
    from symmgrid_mjx.training.config import TrainConfig

    return TrainConfig.from_dict(cfg_dict).with_overrides({"run.num_seeds": NUM_SEEDS, **overrides})


def one_train_call(trainer) -> dict:
    """init, one demo transition, one `train` call: the env state, the critic leaves' sums and the devices."""
    import jax
    import numpy as np

    from symmgrid_mjx.buffer import replay

    ts = trainer.initial_state()
    ts = ts.replace(demo=jax.vmap(lambda d: replay.insert(trainer.setup.demo_spec, d, one_transition()))(ts.demo))
    ts, _ = trainer.train(ts)  # policy steps of every world (inserted online) + the seeds' updates
    return {"state": np.asarray(ts.env.obs["state"]).tolist(),
            "critic": [float(np.asarray(x).sum()) for x in jax.tree.leaves(ts.agent.critic)],
            "devices": sorted({str(d) for d in ts.env.obs["state"].devices()})}


SCRIPT = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, sys.argv[2])
    import jax
    from symmgrid_mjx.training import programs
    from train_testutil import multi_seed_config, one_train_call
    base = json.loads(sys.argv[1])
    out = {"n_devices": len(jax.devices())}
    cfg = multi_seed_config(base, **{"run.devices": 4})
    out["4"] = one_train_call(programs.Trainer(programs.make_setup(cfg)))
    print("RESULT" + json.dumps(out))
""")


class ShardedRun:
    """SCRIPT for the multi-seed config `base` in a subprocess with 4 forced host devices, output to files
    (no pipe to fill while nobody reads it)."""

    def __init__(self, base: dict, log_dir: Path) -> None:
        # Appended: the parent's flags (tests/conftest.py) must hold here too for the results to compare.
        flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
        env = dict(os.environ, XLA_FLAGS=flags)
        self.out, self.err = log_dir / "sharded.out", log_dir / "sharded.err"
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen([sys.executable, "-c", SCRIPT, json.dumps(base), str(Path(__file__).parent)],
                                         env=env, stdout=out, stderr=err, text=True)

    def result(self, timeout: float = 600) -> tuple[int, str, str]:
        """(returncode, stdout, stderr) once it has ended."""
        try:
            self.proc.wait(timeout=timeout)
        finally:
            self.kill()
        return self.proc.returncode, self.out.read_text(), self.err.read_text()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

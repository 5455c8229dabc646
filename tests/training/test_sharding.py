"""Seeds sharded over 4 (forced host) devices give the same results as one device (state-only).

XLA_FLAGS must be set before JAX starts, so the comparison runs in a subprocess."""

import json
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import json, jax, jax.numpy as jnp, numpy as np
    from symmgrid_mjx.buffer import replay
    from symmgrid_mjx.training import loop
    from symmgrid_mjx.training.config import resolve_profile
    base = dict(task="peg_reach", state_only=True, num_worlds=2, K=3, width=0.05, batch_size=8, num_seeds=4,
                updates_per_iter=4, iters_per_call=1, learning_starts=4, num_demos=2, run_dir="/tmp/unused")
    one = {"observations": {"state": jnp.zeros((1, 19))}, "actions": jnp.zeros((1, 6)), "rewards": jnp.ones(1),
           "masks": jnp.zeros(1), "dones": jnp.ones(1, bool), "next_observations": {"state": jnp.zeros((1, 19))},
           "reset_pose": jnp.array([[0.5, 0, 0.2, 1, 0, 0, 0.0]])}
    out = {"n_devices": len(jax.devices())}
    for nd in (1, 4):
        tr = loop.Trainer(loop.make_setup(resolve_profile(dict(base, num_devices=nd), "cpu")))
        ts = tr.initial_state()
        ts = ts.replace(demo=jax.vmap(lambda d: replay.insert(tr.setup.demo_spec, d, one))(ts.demo))
        ts, _ = tr.train(ts)  # one policy step of every world (inserted online) + the seeds' updates
        out[nd] = {"state": np.asarray(ts.env.obs["state"]).tolist(),
                   "critic": [float(np.asarray(x).sum()) for x in jax.tree.leaves(ts.agent.critic)],
                   "devices": sorted({str(d) for d in ts.env.obs["state"].devices()})}
    try:  # a graph mode that fails when sharded: refused up front, in one line
        loop.make_setup(resolve_profile(dict(base, num_devices=4, graph_mode="warp_staged"), "cpu"))
        out["staged_error"] = None
    except ValueError as e:
        out["staged_error"] = str(e)
    print("RESULT" + json.dumps(out))
""")


def test_seed_sharding_over_4_devices_matches_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")]
    assert proc.returncode == 0 and line, proc.stderr[-3000:]
    out = json.loads(line[0][len("RESULT"):])
    assert out["n_devices"] == 4
    assert len(out["4"]["devices"]) == 4 and len(out["1"]["devices"]) == 1
    import numpy as np

    np.testing.assert_allclose(out["4"]["state"], out["1"]["state"], atol=1e-4)
    np.testing.assert_allclose(out["4"]["critic"], out["1"]["critic"], rtol=1e-3, atol=1e-3)
    assert "graph_mode='warp_staged' fails when sharded over GPUs" in out["staged_error"]
    assert "\n" not in out["staged_error"]

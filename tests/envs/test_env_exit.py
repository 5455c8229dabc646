"""A script that dispatches an MJX-Warp step and ends (normally or by an exception) exits instead of
hanging at interpreter shutdown (`envs.base.wait_for_device_work`, registered with atexit on import)."""

import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import sys
    import jax
    import jax.numpy as jnp
    from symmgrid_mjx.envs import EnvConfig, make_env

    env = make_env(EnvConfig(cameras=()), num_worlds=1)  # impl="warp", the default
    state = jax.jit(env.step)(jax.jit(env.reset)(jax.random.PRNGKey(0)), jnp.zeros(env.action_size))
    print("dispatched", flush=True)
    if sys.argv[1] == "raise":
        raise RuntimeError("boom")
""")


@pytest.mark.slow
def test_script_exits_after_a_normal_end_and_after_an_exception():
    procs = {how: subprocess.Popen([sys.executable, "-c", SCRIPT, how], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True) for how in ("end", "raise")}
    out = {}
    try:
        for how, p in procs.items():
            out[how] = p.communicate(timeout=300)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert procs["end"].returncode == 0, out["end"][1][-2000:]
    assert "dispatched" in out["end"][0]
    assert procs["raise"].returncode == 1, out["raise"][1][-2000:]
    assert "dispatched" in out["raise"][0] and "RuntimeError: boom" in out["raise"][1]

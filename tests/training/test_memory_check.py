"""`programs.check_memory`: a compiled program that needs more device memory than JAX may use fails before
it runs, in one line naming the need, the limit and what to change; within the limit (or on a device that
reports none) it passes."""

import jax
import jax.numpy as jnp
import pytest

from symmgrid_mjx.training.programs import check_memory


class _Device:
    device_kind = "NVIDIA H100 80GB HBM3"

    def __init__(self, limit):
        self.limit = limit

    def memory_stats(self):
        return None if self.limit is None else {"bytes_limit": self.limit}


@pytest.fixture(scope="module")
def compiled():
    """A 64 MiB state, donated and updated in place."""
    f = jax.jit(lambda x: x.at[0].add(jnp.sum(jnp.ones((8 * 2**20,)) * x[1])), donate_argnums=0)
    return f.lower(jax.ShapeDtypeStruct((16 * 2**20,), jnp.float32)).compile()


def test_a_program_over_the_limit_fails_in_one_line(compiled):
    with pytest.raises(ValueError) as e:
        check_memory(compiled, "train", _Device(32 * 2**20))
    msg = str(e.value)
    assert "\n" not in msg and "the train program needs" in msg and "NVIDIA H100" in msg
    assert "(64 MiB of state" in msg and "more than the 32 MiB" in msg and "--parallel-runs" in msg


def test_a_program_within_the_limit_or_without_one_passes(compiled):
    mem = compiled.memory_analysis()
    need = mem.argument_size_in_bytes + mem.output_size_in_bytes - mem.alias_size_in_bytes + mem.temp_size_in_bytes
    assert need >= 64 * 2**20  # the state counts once: donated and aliased to the output
    check_memory(compiled, "train", _Device(need))
    check_memory(compiled, "train", _Device(None))
    with pytest.raises(ValueError):
        check_memory(compiled, "train", _Device(need - 1))

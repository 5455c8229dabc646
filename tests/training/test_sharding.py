"""Seeds sharded over 4 (forced host) devices give the same results as one device (state-only).

XLA_FLAGS must be set before JAX starts, so the sharded run is a subprocess (`sharded_run`, started
when the multi-seed trainer is built, so both compile at once). The one-device reference is the
session's multi-seed trainer: the tiny config with 4 seeds vmapped, shared with test_runner."""

import json

import numpy as np
import pytest
from train_testutil import NUM_SEEDS, one_train_call


@pytest.mark.slow
def test_seed_sharding_over_4_devices_matches_one_device(multi_seed_trainer, sharded_run):
    cfg = multi_seed_trainer.setup.cfg
    assert cfg.run.num_seeds == NUM_SEEDS == 4 and cfg.run.devices == 1
    one_device = one_train_call(multi_seed_trainer)  # in this process, while the subprocess may still run
    returncode, stdout, stderr = sharded_run.result(timeout=600)
    line = [ln for ln in stdout.splitlines() if ln.startswith("RESULT")]
    assert returncode == 0 and line, stderr[-3000:]
    out = json.loads(line[0][len("RESULT"):])
    out["1"] = one_device
    assert out["n_devices"] == 4
    assert len(out["4"]["devices"]) == 4 and len(out["1"]["devices"]) == 1

    # rtol for the wrench entries (N, N m: a difference of the F/T reading and the hand's weight, so float
    # summation order across the two layouts shows at ~1e-3 relative); positions stay within 1e-4
    np.testing.assert_allclose(out["4"]["state"], out["1"]["state"], atol=1e-4, rtol=1e-3)
    np.testing.assert_allclose(out["4"]["critic"], out["1"]["critic"], rtol=1e-3, atol=1e-3)

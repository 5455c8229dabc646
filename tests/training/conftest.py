"""Session-scoped compiled trainers shared by the training tests."""

import pytest
from train_testutil import TINY, ShardedRun, multi_seed_config

from symmgrid_mjx.training import programs
from symmgrid_mjx.training.config import resolve_profile


@pytest.fixture(scope="session")
def tiny_config_dict(tmp_path_factory) -> dict:
    return resolve_profile({**TINY, "run.run_dir": str(tmp_path_factory.mktemp("unused"))}, "cpu").to_dict()


@pytest.fixture(scope="session")
def sharded_run(request, tmp_path_factory, tiny_config_dict):
    """The multi-seed config sharded over 4 devices, running in a subprocess from the moment the first test
    asks for it or for `multi_seed_trainer` (so it compiles while other tests run); test_sharding reads it."""
    run = ShardedRun(tiny_config_dict, tmp_path_factory.mktemp("sharded"))
    yield run
    run.kill()


@pytest.fixture(scope="session")
def multi_seed_trainer(request, tiny_config_dict):
    """The tiny run's config with NUM_SEEDS seeds vmapped on one device, compiled once for test_runner
    (each seed = that seed run alone) and test_sharding (the same seeds sharded over 4 devices)."""
    if any("sharded_run" in getattr(item, "fixturenames", ()) for item in request.session.items):
        request.getfixturevalue("sharded_run")  # start the sharded twin now: it compiles alongside this one
    return programs.Trainer(programs.make_setup(multi_seed_config(tiny_config_dict)))

"""Reset-free training (object relocation): two policies per run as a batch axis of the one jitted step, each
episode in the buffer of the policy acting in it, a policy updated only once its own buffer is ready, and the
evaluation of each direction from its own tray."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx.buffer import replay
from symmgrid_mjx.training import programs, runner
from symmgrid_mjx.training.config import TrainConfig

WORLDS, SEEDS = 4, 2
CFG = {"env.task": "object_relocation", "env.cameras": (), "env.impl": "c", "run.num_worlds": WORLDS,
       "run.num_seeds": SEEDS, "run.batch_size": 16, "run.updates_per_iter": 8, "run.iters_per_call": 30,
       "run.learning_starts": 100, "run.online_capacity": 2000, "run.env_steps": 480, "run.demo_capacity": 300,
       "run.eval_episodes": WORLDS, "symmetry.K": 3, "symmetry.width": 0.175,
       "agent.network.hidden_dims": (64, 64)}  # SERL's 256 wide: its one train call 63 -> 31 s alone


@pytest.fixture(scope="module")
def trainer():
    return programs.Trainer(programs.make_setup(TrainConfig().with_overrides(CFG)))


def _demo_transition(reset_y: jax.Array) -> dict:
    return {"observations": {"state": jnp.zeros((1, 19))}, "actions": jnp.zeros((1, 7)), "rewards": jnp.ones(1),
            "masks": jnp.zeros(1), "dones": jnp.ones(1, bool), "next_observations": {"state": jnp.zeros((1, 19))},
            "reset_pose": jnp.asarray([0.5, 0.0, 0.2, 1, 0, 0, 0.0]).at[1].set(reset_y)[None]}


@pytest.fixture(scope="module")
def collected(trainer):
    """Four collect calls (120 steps of every world: one time-limit end each, random actions) from the
    initial state, whose worlds start on trays 0, 1, 0, 1 in every run."""
    ts = trainer.initial_state()
    assert trainer.setup.policies == 2
    trays = np.tile(np.arange(WORLDS) % 2, SEEDS).astype(np.int32)
    assert np.array_equal(np.asarray(ts.env.info["task_id"]), trays)
    for _ in range(4):
        ts, info = trainer.step(ts, False)
    return ts, info, trays


def test_each_episode_goes_to_its_policys_buffer(trainer, collected):
    ts, info, trays = collected
    spec = trainer.setup.online_spec
    on = jax.device_get(programs.by_policy(ts.online, 2))
    owner = trays.reshape(SEEDS, WORLDS)
    assert np.array_equal(np.asarray(info["policy"])[:, -1, -1], owner)  # no success: each world kept its direction
    tray_y = [float(trainer.setup.env.params.tray_reset_pose(k)[1]) for k in range(2)]
    for s in range(SEEDS):
        for p in range(2):
            row = jax.tree.map(lambda x, s=s, p=p: x[s, p], on)
            mine = owner[s] == p
            assert np.array_equal(row.t, np.where(mine, 120, 0))  # whole lanes, nothing of the other direction
            if mine.any():
                assert int(replay.size(spec, row)) == 120 * mine.sum()
                assert row.valid[mine].sum() == 119 * mine.sum()  # one reset step per world, never sampled
                y = row.reset_pose[mine, :120, 1]
                assert np.all(np.abs(y - tray_y[p]) < np.abs(y - tray_y[1 - p]))  # started on its own tray


def test_a_policy_learns_only_once_its_own_buffer_is_ready(trainer, collected):
    ts, _, _ = collected
    demo = jax.vmap(lambda d, y: replay.insert(trainer.setup.demo_spec, d, _demo_transition(y)))(
        ts.demo, jnp.asarray([0.025, -0.2]))
    # Run 1's backward buffer emptied: the train call's own steps (30 x 2 worlds) stay under learning_starts.
    empty = replay.init(trainer.setup.online_spec, trainer.setup.cfg.run.online_capacity)
    online = jax.tree.map(lambda x, e: jnp.asarray(x).at[3].set(e), ts.online, empty)
    ts = ts.replace(demo=demo, online=online)
    before = jax.device_get(ts.agent.critic)
    ts = jax.tree.map(jnp.copy, ts)
    ts, _ = trainer.step(ts, True)
    changed = [not all(np.array_equal(np.asarray(a)[r], np.asarray(b)[r])
                       for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(ts.agent.critic), strict=True))
               for r in range(SEEDS * 2)]
    assert changed == [True, True, True, False]  # run 1's backward policy has too little data of its own
    assert np.asarray(ts.updates).tolist() == [240, 240, 240, 0]


def test_update_info_is_that_of_the_policies_that_updated():
    info = {"q": jnp.asarray([[[1.0, 50.0], [2.0, 4.0], [7.0, 9.0]], [[3.0, 70.0], [4.0, 6.0], [7.0, 9.0]]])}
    ready = jnp.asarray([[True, False], [True, True], [False, False]])  # (S=3, P=2); info (rounds=2, S, P)
    # run 0: its forward policy only; run 1: both; run 2 (nothing updated): both
    assert np.allclose(programs.updated_mean(info, ready)["q"], [2.0, 4.0, 8.0])


def test_each_direction_is_evaluated_from_its_own_tray(trainer, collected):
    ts, _, _ = collected
    ev, _ = runner.evaluate(trainer, ts.agent, jax.random.PRNGKey(0), WORLDS)
    for name in ("success", "episode_len", "goal_distance"):
        assert ev[name].shape == (SEEDS,)
        np.testing.assert_allclose(ev[name], (ev[f"{name}_forward"] + ev[f"{name}_backward"]) / 2, rtol=1e-6)
    assert np.all(ev["episode_len"] == 100)  # an untrained policy does not succeed
    for way in ("forward", "backward"):  # the task's progress metric, its share of episodes
        assert ev[f"ball_lifted_{way}"].shape == (SEEDS,) and np.all((ev[f"ball_lifted_{way}"] >= 0)
                                                                    & (ev[f"ball_lifted_{way}"] <= 1))
    # The same policy from the other tray: the goal is the other tray, so the final distances differ.
    assert not np.allclose(ev["goal_distance_forward"], ev["goal_distance_backward"])

"""The reward classifier in the simulation: collect, train, evaluate, and the image reward inside the env step."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from symmgrid_mjx import cli
from symmgrid_mjx import reward as rw
from symmgrid_mjx.agents import NetworkConfig
from symmgrid_mjx.agents import classifier as C
from symmgrid_mjx.envs import BatchedEnv
from symmgrid_mjx.training import classifier as tcl
from symmgrid_mjx.training import programs
from symmgrid_mjx.training.config import TrainConfig

SIZE, WORLDS, PER_CLASS = 16, 4, 12
SMALL_NET = NetworkConfig(use_proprio=False, conv_features=(8, 8), hidden_dims=(16,), bottleneck_dim=8,
                          num_spatial_blocks=2)


@pytest.fixture(scope="module")
def env():
    return tcl.labelled_env("peg_insert", SIZE, WORLDS)


@pytest.fixture(scope="module")
def dataset(env, tmp_path_factory):
    out = tmp_path_factory.mktemp("clf_data")
    meta = tcl.collect(tcl.CollectConfig(image_size=SIZE, per_class=PER_CLASS, num_worlds=WORLDS), out,
                       progress=False, batched=env)
    return out, meta


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("clf") / "clf"
    cfg = tcl.TrainClassifierConfig(classifier=C.ClassifierConfig(network=SMALL_NET), steps=40, batch_size=16,
                                    check_every=20, val_fraction=0.25)
    last = tcl.train(cfg, dataset[0], out, progress=False)
    return out, last


def test_collect_writes_balanced_labelled_frames(dataset):
    folder, meta = dataset
    images, labels, head = rw.load_dataset(folder)
    assert labels.sum() == PER_CLASS and (labels == 0).sum() == PER_CLASS
    assert head["cameras"] == ["wrist_1", "wrist_2"] and head["task"] == "peg_insert" and head["source"] == "sim"
    assert all(images[c].shape == (2 * PER_CLASS, SIZE, SIZE, 3) for c in head["cameras"])
    assert 0 < meta["near_misses"] <= PER_CLASS // 2 or meta["frames_seen"]["near_miss"] == 0
    # success frames look different from failures: the mean positive frame is not the mean negative one
    pos, neg = images["wrist_1"][labels == 1].mean(0), images["wrist_1"][labels == 0].mean(0)
    assert np.abs(pos - neg).mean() > 1.0


def test_split_is_stratified_and_disjoint():
    labels = np.array([1] * 10 + [0] * 30)
    tr, va = tcl.split(labels, 0.2, 0)
    assert set(tr).isdisjoint(va) and len(tr) + len(va) == 40
    assert labels[va].sum() == 2 and (labels[va] == 0).sum() == 6


def test_confusion_counts():
    m = tcl.confusion(np.array([1, 1, 0, 0, 1]), np.array([1, 0, 0, 1, 1]))
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (2, 1, 1, 1)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)


def test_train_writes_a_loadable_classifier_with_its_log(trained):
    out, last = trained
    clf = rw.load_classifier(out)
    assert clf.spec.task == "peg_insert" and clf.spec.image_size == SIZE and clf.spec.cameras == ("wrist_1", "wrist_2")
    lines = [json.loads(x) for x in (out / "train_log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [20, 40]
    doc = json.loads((out / "classifier.json").read_text())
    assert doc["validation"]["step"] == 40 and doc["training"]["val_frames"] == last["val_states"]


def test_eval_counts_every_state_of_every_episode(trained, env, tmp_path):
    clf = rw.load_classifier(trained[0])
    res = tcl.evaluate(clf, episodes=WORLDS, out=tmp_path, progress=False, batched=env)
    steps = res["steps_per_episode"]
    assert res["episodes"] == WORLDS and res["states"] == WORLDS * steps
    assert res["tp"] + res["fn"] == round(res["positive_rate"] * res["states"])
    assert (tmp_path / "errors.png").is_file()


def _half_positive(clf: rw.Classifier, images) -> rw.Classifier:
    """The classifier with its output bias moved so that about half of `images` score as success."""
    z = np.asarray(C.logits(clf.spec.config, clf.params, images))
    params = jax.tree.map(lambda a: a, clf.params)
    params["params"]["logit"]["bias"] = params["params"]["logit"]["bias"] - float(np.median(z)) + 1e-4
    return rw.Classifier(clf.spec, params)


def test_reward_inside_the_env_step_equals_the_classifier_outside(trained, env):
    clf = rw.load_classifier(trained[0])
    s = env.reset(jax.random.PRNGKey(3))
    clf = _half_positive(clf, {c: s.obs[c] for c in clf.spec.cameras})
    with_clf = BatchedEnv(env.env, lambda images: rw.classifier_success(clf, images))
    step = jax.jit(with_clf.step_worlds)  # from env's reset state (a fresh one: no reward either way; one compile less)
    seen_hit = seen_miss = 0
    for t in range(6):
        a = jax.random.uniform(jax.random.PRNGKey(t), (WORLDS, 6), minval=-1, maxval=1)
        s = step(s, a, jax.random.split(jax.random.PRNGKey(100 + t), WORLDS))
        outside = np.asarray(rw.classifier_success(clf, {c: s.obs[c] for c in clf.spec.cameras}))
        live = np.asarray(s.info["reset_step"]) == 0
        np.testing.assert_array_equal(np.asarray(s.reward)[live], outside[live])
        np.testing.assert_array_equal(np.asarray(s.done)[live], outside[live])  # no time limit within 6 steps
        assert np.all(np.asarray(s.reward)[~live] == 0)
        seen_hit += int(outside[live].sum())
        seen_miss += int((1 - outside[live]).sum())
        assert np.all(np.asarray(s.metrics["success"]) == 0)  # the privileged success is kept: far from the hole
    assert seen_hit > 0 and seen_miss > 0


def test_image_reward_needs_cameras(env):
    from symmgrid_mjx.envs import EnvConfig, make_env

    with pytest.raises(ValueError, match="without cameras"):
        BatchedEnv(make_env(EnvConfig(task="peg_reach", cameras=(), impl="c"), 1), lambda images: images)


def test_train_config_reward_flags():
    with pytest.raises(ValueError, match="allowed: --reward classifier --classifier DIR, or neither"):
        TrainConfig().with_overrides({"run.reward": "classifier"})
    with pytest.raises(ValueError, match="allowed: --reward classifier --classifier DIR, or neither"):
        TrainConfig().with_overrides({"run.classifier": "x"})
    with pytest.raises(ValueError, match="reward='learned' is invalid; allowed: privileged, classifier"):
        TrainConfig().with_overrides({"run.reward": "learned"})


def test_trainer_refuses_a_mismatched_classifier(trained):
    cfg = TrainConfig().with_overrides({"env.image_size": 32, "env.impl": "c", "run.reward": "classifier",
                                        "run.classifier": str(trained[0]), "run.num_worlds": 2})
    with pytest.raises(ValueError, match=r"is for peg_insert at 16\^2 .* invalid for peg_insert at 32\^2"):
        programs.image_reward(cfg)
    ok = cfg.with_overrides({"env.image_size": SIZE})
    fn = programs.image_reward(ok)
    x = {c: jnp.zeros((2, SIZE, SIZE, 3), jnp.uint8) for c in ("wrist_1", "wrist_2")}
    outside = rw.classifier_success(rw.load_classifier(trained[0]), x)
    np.testing.assert_array_equal(np.asarray(fn(x)), np.asarray(outside))


def test_cli_errors_are_one_line(tmp_path):
    """As a process (all of stderr is the one line) for train; in this process for the classifier commands."""
    argv = ["train", "--reward", "classifier", "--classifier", "/nonexistent/clf", "--env-steps", "8"]
    r = subprocess.run([sys.executable, "-m", "symmgrid_mjx", *argv], capture_output=True, text=True, cwd=tmp_path,
                       timeout=300)
    assert r.returncode == 2, r.stderr
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    message = "error: --classifier '/nonexistent/clf' is invalid; allowed: a folder written by `classifier train`"
    assert len(lines) == 1 and lines[0].startswith(message), r.stderr


@pytest.mark.parametrize("argv, message", [
    (["classifier", "eval", "--classifier", "/nonexistent/clf"], "error: --classifier '/nonexistent/clf' is invalid"),
    (["classifier", "train", "--data", "/nonexistent/data", "--out", "/tmp/unused"], "error: --data"),
])
def test_classifier_cli_errors_are_one_line(argv, message, capsys):
    assert cli.main(argv) == 2
    out = capsys.readouterr()
    lines = [x for x in out.err.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith(message), out.err

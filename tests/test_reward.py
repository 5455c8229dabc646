"""Labelled datasets, classifier files and the robot-side classifier call (symmgrid_mjx/reward.py)."""

import json

import jax
import numpy as np
import pytest

from symmgrid_mjx import reward as rw
from symmgrid_mjx.agents import NetworkConfig
from symmgrid_mjx.agents import classifier as C

CAMS = ("wrist_1", "wrist_2")
SIZE = 16


def meta(**kw):
    return {"task": "peg_insert", "image_size": SIZE, "cameras": list(CAMS), "source": "sim", **kw}


def frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return {c: rng.integers(0, 255, (n, SIZE, SIZE, 3), dtype=np.uint8) for c in CAMS}


def test_dataset_parts_append_and_load_back(tmp_path):
    a, b = frames(5, 0), frames(3, 1)
    rw.save_dataset_part(tmp_path, a, np.array([1, 0, 1, 0, 0]), meta())
    rw.save_dataset_part(tmp_path, b, np.array([1, 1, 1]), meta(source="robot"))
    images, labels, m = rw.load_dataset(tmp_path)
    assert labels.tolist() == [1, 0, 1, 0, 0, 1, 1, 1]
    for c in CAMS:
        np.testing.assert_array_equal(images[c], np.concatenate([a[c], b[c]]))
    assert m["frames"] == 8 and m["positives"] == 5
    assert [p["source"] for p in m["parts"]] == ["sim", "robot"]


def test_dataset_refuses_a_part_of_another_size_or_cameras(tmp_path):
    rw.save_dataset_part(tmp_path, frames(2), np.array([1, 0]), meta())
    with pytest.raises(ValueError, match="image_size=32 is invalid"):
        rw.save_dataset_part(tmp_path, frames(2), np.array([1, 0]), meta(image_size=32))
    with pytest.raises(ValueError, match="cameras"):
        rw.save_dataset_part(tmp_path, {"wrist_1": frames(2)["wrist_1"]}, np.array([1, 0]), meta())
    with pytest.raises(ValueError, match="dataset.json"):
        rw.load_dataset(tmp_path / "missing")


@pytest.fixture(scope="module")
def classifier():
    net = NetworkConfig(image_keys=CAMS, use_proprio=False, conv_features=(4, 4), hidden_dims=(8,), bottleneck_dim=4,
                        num_spatial_blocks=2)
    cfg = C.ClassifierConfig(network=net)
    params = C.init_classifier(cfg, frames(2), jax.random.PRNGKey(0))
    return rw.Classifier(rw.ClassifierSpec("peg_insert", SIZE, cfg), params)


def test_classifier_folder_round_trip(tmp_path, classifier):
    rw.save_classifier(tmp_path / "clf", classifier.spec, classifier.params, {"validation": {"precision": 1.0}})
    back = rw.load_classifier(tmp_path / "clf")
    assert back.spec == classifier.spec
    x = frames(6, 3)
    np.testing.assert_array_equal(np.asarray(C.logits(back.spec.config, back.params, x)),
                                  np.asarray(C.logits(classifier.spec.config, classifier.params, x)))
    doc = json.loads((tmp_path / "clf" / "classifier.json").read_text())
    assert doc["threshold"] == 0.5 and doc["validation"] == {"precision": 1.0}


def test_missing_or_mismatched_classifier_is_one_line(tmp_path, classifier):
    with pytest.raises(ValueError, match=r"^--classifier .* is invalid; allowed: a folder written by") as e:
        rw.load_classifier(tmp_path / "none")
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="is for peg_insert at 16\\^2 .* invalid for peg_insert at 32\\^2") as e:
        classifier.spec.check_compatible("peg_insert", 32, CAMS)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="invalid for cable_route"):
        classifier.spec.check_compatible("cable_route", SIZE, CAMS)
    with pytest.raises(ValueError, match="cameras wrist_1"):
        classifier.spec.check_compatible("peg_insert", SIZE, ("wrist_1",))
    classifier.spec.check_compatible("peg_insert", SIZE, CAMS + ("front",))  # extra cameras are fine


def test_robot_side_call_equals_the_batched_function(classifier):
    x = frames(4, 5)
    batched = np.asarray(rw.classifier_success(classifier, x))
    call = rw.RewardClassifier(classifier)
    single = [call({c: x[c][i] for c in CAMS}) for i in range(4)]
    horizon = [call({c: x[c][i][None] for c in CAMS}) for i in range(4)]  # SERL's horizon-1 axis
    assert single == horizon == batched.tolist()
    with pytest.raises(ValueError, match=r"image 'wrist_1' of shape \(8, 8, 3\) is invalid"):
        call({"wrist_1": np.zeros((8, 8, 3), np.uint8), "wrist_2": x["wrist_2"][0]})

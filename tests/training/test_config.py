"""The nested run config: JSON round trip, dotted overrides, profiles, generated flags, and the CLI's
one-line errors (exit 2) for bad values, resume flags it cannot honour, and a setup that fails."""

import json

import pytest
from train_testutil import TINY

from symmgrid_mjx import cli
from symmgrid_mjx.training import config as tc
from symmgrid_mjx.training.config import TrainConfig, resolve_profile


def test_json_round_trip_and_task_derived_fields():
    cfg = resolve_profile({"symmetry.K": 9, "agent.network.hidden_dims": (64, 64)}, "cpu")
    back = TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and back.agent.network.hidden_dims == (64, 64)
    net = cfg.agent.network
    assert net.action_dim == cfg.env.params.action_dim and net.image_keys == cfg.env.camera_names
    assert cfg.symmetry.box_low == tuple(cfg.env.params.box_low[:2])
    state_only = cfg.with_overrides({"env.cameras": ()})
    assert state_only.agent.network.image_keys == ()


def test_profiles_fill_defaults_and_flags_win():
    cpu, gpu = resolve_profile({}, "cpu"), resolve_profile({}, "gpu")
    assert cpu.run.profile == "cpu" and cpu.env.impl == "c" and cpu.env.image_size == 32
    assert gpu.run.profile == "gpu" and gpu.env.impl == "warp" and gpu.agent.network.conv_trunk == "patch4"
    assert resolve_profile({"env.impl": "warp", "run.profile": "cpu"}, "gpu").env.impl == "warp"
    assert resolve_profile({"run.profile": "none"}, "gpu") == TrainConfig().with_overrides({"run.profile": "none"})
    with pytest.raises(ValueError, match="config field 'run.nope' is invalid"):
        TrainConfig().with_overrides({"run.nope": 1})
    # The task's defaults sit under the profile and the flags: relocation's are the paper's best grid and SERL's
    # frozen pretrained encoder (ours pretrained in the simulation), plus behaviour cloning on the demos (not SERL's).
    reloc = resolve_profile({"env.task": "object_relocation", "env.cameras": ()}, "cpu")
    assert (reloc.symmetry.K, reloc.symmetry.width) == (3, 0.175) and (cpu.symmetry.K, cpu.symmetry.width) == (27, 0.3)
    for c, want in ((reloc, ("pretrain", True, 1.0)), (cpu, ("", False, 0.0))):
        assert (c.run.encoder_weights, c.agent.network.freeze_trunk, c.agent.bc_weight) == want
    assert resolve_profile({"env.task": "object_relocation", "env.cameras": (), "symmetry.K": 9}, "cpu").symmetry.K == 9


def test_one_flag_per_user_field():
    flags = tc.config_flags()
    paths = set(tc.field_paths())
    assert set(flags.values()) == paths - tc.DERIVED
    assert {"--K", "--width", "--task", "--image-size", "--impl", "--batch-size", "--conv-trunk", "--encoder",
            "--compute-dtype", "--capacity-unit", "--seed", "--num-seeds", "--devices"} <= set(flags)


@pytest.mark.parametrize("argv, needle", [
    (["train", "--K", "0"], "K=0 is invalid"),
    (["train", "--width", "-0.1"], "width=-0.1 m is invalid"),
    (["train", "--task", "pegg"], "'pegg'"),
    (["train", "--batch-size", "three"], "--batch-size='three' is invalid; allowed: a int"),
    (["train", "--conv-trunk", "patch8"], "conv_trunk='patch8' is invalid"),
    (["train", "--impl", "fft"], "impl='fft' is invalid"),
    (["train", "--out-of-box", "mask"], "out_of_box='mask' is invalid; allowed: keep, resample"),
    (["train", "--hidden-dims", "a,b"], "--hidden-dims='a,b' is invalid"),
    (["train", "--resume", "/nonexistent/run"], "allowed: a run directory"),
])
def test_cli_errors_exit_2_with_one_line(argv, needle, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err and "Traceback" not in err, err


def test_resume_refuses_flags_it_cannot_honour(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cfg = resolve_profile({**TINY, "run.run_dir": str(run_dir)}, "cpu")
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    assert cli.main(["train", "--resume", str(run_dir), "--K", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--K is invalid with --resume" in err and "--env-steps" in err and "\n" not in err
    parser = cli.build_parser()
    args = parser.parse_args(["train", "--resume", str(run_dir), "--env-steps", "900"])
    resumed = cli.train_config(args, "cpu")
    assert resumed.run.env_steps == 900 and resumed.with_overrides({"run.env_steps": 960}) == cfg


def test_a_failed_setup_leaves_no_run_behind(tmp_path, capsys):
    run_dir = tmp_path / "bad"
    assert cli.main(["train", "--task", "peg_reach", "--devices", "4", "--cameras", "", "--run-dir",
                     str(run_dir)]) == 2
    assert "devices=4 is invalid" in capsys.readouterr().err
    assert not (run_dir / "config.json").exists()  # the rerun is not refused as "already holds a run"


def test_default_run_dir_moves_to_a_free_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs/peg_insert_K27_W0.3_s0").mkdir(parents=True)
    (tmp_path / "runs/peg_insert_K27_W0.3_s0_2").mkdir()
    args = cli.build_parser().parse_args(["train"])
    assert cli.train_config(args, "cpu").run.run_dir == "runs/peg_insert_K27_W0.3_s0_3"


def test_compile_cache_choice(tmp_path, monkeypatch):
    import jax

    calls = {}
    monkeypatch.setattr(jax.config, "update", lambda k, v: calls.__setitem__(k, v))
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    assert cli.compile_cache("off") is None and not calls
    target = tmp_path / "cache"
    assert cli.compile_cache(str(target)) == str(target) and target.is_dir()
    assert calls["jax_compilation_cache_dir"] == str(target)
    assert calls["jax_compilation_cache_max_size"] == 2 * 1024**3  # filelock is a dependency: the cap holds
    calls.clear()
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cli.compile_cache("auto") == str(tmp_path / ".cache/symmgrid_mjx/jax")  # this suite runs on CPU
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/elsewhere")
    calls.clear()
    assert cli.compile_cache(str(target)) == "/elsewhere" and not calls  # the user's setting wins


def test_compile_cache_drops_entries_without_atime(tmp_path):
    (tmp_path / "jit_a-1-cache").write_bytes(b"x")
    (tmp_path / "jit_a-1-atime").write_bytes(b"t")
    (tmp_path / "jit_b-2-cache").write_bytes(b"y")  # its -atime was never written (killed run)
    assert cli.drop_orphan_cache_entries(str(tmp_path)) == ["jit_b-2-cache"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["jit_a-1-atime", "jit_a-1-cache"]

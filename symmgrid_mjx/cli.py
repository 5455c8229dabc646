"""Command line: `python -m symmgrid_mjx {train,study,classifier,demos,rollout,fake-robot,deploy} ...`.

Owns argument parsing and the one-line error contract: bad input exits 2 with `error: ...` naming
the bad value and what is allowed, never a traceback. Each subcommand hands off to one library call.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from symmgrid_mjx.argparsing import OneLineParser


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _positive_int(name: str):
    def parse(v: str) -> int:
        try:
            i = int(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}={v!r} is invalid; allowed: a positive integer") from None
        if i < 1:
            raise argparse.ArgumentTypeError(f"{name}={v!r} is invalid; allowed: a positive integer")
        return i

    return parse


def _quiet_warp() -> None:
    try:
        import warp as wp

        wp.config.quiet = True
    except ImportError:
        pass


def _env_config(args: argparse.Namespace, cameras=None):
    from symmgrid_mjx.envs import EnvConfig, get_task

    get_task(args.task)  # unknown/unsimulated task: a clear error before any compile
    return EnvConfig(task=args.task, image_size=args.image_size, cameras=cameras)


def cmd_rollout(args: argparse.Namespace) -> None:
    """Scripted expert in N batched worlds: a PNG contact sheet of every camera and a GIF."""
    import jax
    import numpy as np

    from symmgrid_mjx.envs import BatchedEnv, get_task, make_env
    from symmgrid_mjx.render import media

    _quiet_warp()
    cfg = _env_config(args)
    rec = get_task(args.task)
    env = make_env(cfg, args.worlds)
    be = BatchedEnv(env)
    expert = jax.jit(jax.vmap(lambda info, k: rec.expert(info, k, 0.0)))
    key = jax.random.PRNGKey(args.seed)
    s = be.reset(key)
    cams = list(env.cameras)
    clip, sheet_rows, successes = [], [], np.zeros(args.worlds, bool)
    from tqdm.auto import tqdm

    for t in tqdm(range(args.steps), desc="rollout"):
        key, ka, ks = jax.random.split(key, 3)
        s = be.step(s, expert(s.info, jax.random.split(ka, args.worlds)), ks)
        obs = jax.device_get(s.obs)
        successes |= np.asarray(s.metrics["success"]) > 0
        clip.append(media.tile([{c: obs[c][0] for c in cams}], cams))
        if t in (0, args.steps // 3, 2 * args.steps // 3, args.steps - 1):  # a row per moment
            sheet_rows.append({f"{w}/{c}": obs[c][w] for w in range(min(4, args.worlds)) for c in cams})
    out = Path(args.out)
    cols = [f"{w}/{c}" for w in range(min(4, args.worlds)) for c in cams]
    media.write_png(out / "contact_sheet.png", media.tile(sheet_rows, cols))
    media.write_gif(out / "rollout.gif", clip, fps=10)
    print(f"{int(successes.sum())}/{args.worlds} worlds succeeded within {args.steps} steps; "
          f"wrote {out / 'contact_sheet.png'} and {out / 'rollout.gif'}")


def cmd_demos(args: argparse.Namespace) -> None:
    from symmgrid_mjx.envs.demos import collect_demos, save_demos

    _quiet_warp()
    cfg = _env_config(args)
    eps, stats = collect_demos(cfg, args.episodes, seed=args.seed, num_worlds=args.worlds)
    meta = {"task": args.task, "image_size": args.image_size, "seed": args.seed, "expert": "scripted", **stats}
    path = save_demos(args.out or f"demos/{args.task}.npz", eps, meta)
    print(f"wrote {len(eps)} demos ({stats['successes']}/{stats['attempts']} expert successes) to {path}")


DEFAULT_COMPILE_CACHE = "~/.cache/symmgrid_mjx/jax"


def drop_orphan_cache_entries(path: str) -> list[str]:
    """Delete cache entries that lack their `-atime` file (a process killed between the two writes);
    with one present, JAX's size-capped cache fails every later write with a FileNotFoundError warning."""
    dropped = []
    for name in os.listdir(path):
        if name.endswith("-cache") and not os.path.exists(os.path.join(path, name[: -len("-cache")] + "-atime")):
            try:
                os.remove(os.path.join(path, name))
                dropped.append(name)
            except OSError:
                pass
    return dropped


def compile_cache(choice: str | None) -> str | None:
    """Turn on JAX's persistent compilation cache; returns the folder used (None: off).

    Default ("auto"): on CPU only, where it was measured (a repeated small `train` run: first evaluation
    at 52-56 s instead of 73-75 s, identical metrics); on GPU it stays off until verified with MJX-Warp's
    FFI calls there. A JAX_COMPILATION_CACHE_DIR set by the user is left alone.
    """
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or choice == "off":
        return os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if choice in (None, "auto"):
        if jax.default_backend() != "cpu":
            return None
        choice = DEFAULT_COMPILE_CACHE
    path = os.path.expanduser(choice)
    os.makedirs(path, exist_ok=True)
    drop_orphan_cache_entries(path)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    try:
        import filelock  # noqa: F401 - JAX needs it for the size cap; without it every cache read warns
    except ImportError:
        print("compilation cache: no size cap (pip install filelock to cap it at 2 GB)", flush=True)
    else:
        jax.config.update("jax_compilation_cache_max_size", 2 * 1024**3)  # LRU-evicted beyond 2 GB
    return path


RESUMABLE = ("run.env_steps", "run.eval_every", "run.eval_episodes", "run.checkpoint_every")


def _fresh_dir(base: str) -> str:
    """`base` if it does not exist yet, else the first free `base_2`, `base_3`, ..."""
    name, i = base, 1
    while Path(name).exists():
        i += 1
        name = f"{base}_{i}"
    return name


def train_config(args: argparse.Namespace, platform: str):
    """The resolved TrainConfig of a `train` command line: a resumed run's saved config (only its schedule may
    change), or defaults <- the device profile <- the flags given."""
    from symmgrid_mjx.training import config as tc

    over = tc.overrides_from_args(args)
    if args.resume:
        bad = [p for p in over if p not in RESUMABLE]
        if bad:
            allowed = ", ".join(tc.flag_of(p) for p in RESUMABLE)
            raise CliError(f"{tc.flag_of(bad[0])} is invalid with --resume (a resumed run keeps its config); "
                           f"allowed: {allowed}")
        return tc.load_run_config(args.resume).with_overrides({**over, "run.run_dir": str(args.resume)})
    cfg = tc.resolve_profile(over, "gpu" if platform == "gpu" else "cpu")
    if not cfg.run.run_dir:  # default name; a second run gets _2, _3, ... instead of mixing with the first
        s = cfg.symmetry
        cfg = cfg.with_overrides({"run.run_dir": _fresh_dir(f"runs/{cfg.task}_K{s.K}_W{s.width:g}_s{cfg.run.seed}")})
    return cfg


def cmd_train(args: argparse.Namespace) -> None:
    import json

    import jax

    from symmgrid_mjx.envs import get_task
    from symmgrid_mjx.training import logs, runner

    _quiet_warp()
    platform = jax.default_backend()
    cfg = train_config(args, platform)
    cache = compile_cache(args.compile_cache)
    if cache:
        print(f"compilation cache: {cache} (--compile-cache off to disable)", flush=True)
    r, e = cfg.run, cfg.env
    if not args.resume:
        physics = "MuJoCo C" if e.impl == "c" else "MJX-Warp"
        print(f"profile: {r.profile} (backend {platform}): {r.num_worlds} worlds ({physics}), {e.image_size}^2 "
              f"images, batch {r.batch_size}, {r.updates_per_iter} critic updates per step of all worlds, "
              f"{r.env_steps} env steps, eval {r.eval_episodes} episodes every {r.eval_every}; run dir {r.run_dir}",
              flush=True)
    task_cls = get_task(e.task).task_cls
    logger = logs.RunLogger(r.run_dir, r.env_steps, e.camera_names, peaks=task_cls.PEAK_METRICS,
                            goal_angle=task_cls.GOAL_ANGLE)
    try:
        summary = runner.run(cfg, resume=bool(args.resume), progress_fn=logger)
    finally:
        logger.close()
    print(json.dumps({k: v for k, v in summary.items() if k != "trace_counts"}), flush=True)


STUDY_OWNED = frozenset({"symmetry.K", "symmetry.width", "run.num_seeds", "run.run_dir"})  # the study's own flags


def _number_list(name: str, typ: type, allowed: str):
    """Parser of a comma-separated list of `typ` values (empty items skipped) for flag `name`."""
    def parse(v: str) -> tuple:
        try:
            return tuple(typ(x) for x in v.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}={v!r} is invalid; allowed: comma-separated {allowed}") from None
    return parse


def cmd_study(args: argparse.Namespace) -> None:
    import json

    import jax

    from symmgrid_mjx.study import StudyConfig, load_study, run_study, train_config
    from symmgrid_mjx.training import config as tc

    if args.report:  # a study cut short (or finished): the results of its finished programs, no training
        if args.resume or args.K or args.width or args.seeds or tc.overrides_from_args(args):
            raise CliError(f"--report {args.report!r} only reads the study; allowed with it: nothing else")
        from symmgrid_mjx.study import report

        try:
            load_study(args.report, flag="--report")
        except ValueError as e:
            raise CliError(str(e)) from None
        res = report.write_results(args.report)
        print(f"{res['runs']} of {res['runs_planned']} runs finished; results in {args.report}", flush=True)
        return
    _quiet_warp()
    if args.num_processes > 1:  # before anything starts a JAX backend
        if not args.coordinator or not 0 <= args.process_id < args.num_processes:
            raise CliError(f"--num-processes {args.num_processes} needs --coordinator HOST:PORT and --process-id in "
                           f"0..{args.num_processes - 1} (got {args.coordinator!r}, {args.process_id})")
        jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU hosts; GPUs use NCCL
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
        jax.config.update("jax_default_device", jax.local_devices()[0])  # each host trains on its own devices
    platform = "gpu" if jax.default_backend() == "gpu" else "cpu"
    over = tc.overrides_from_args(args)
    try:
        if args.resume:
            if over or args.K or args.width or args.seeds:
                raise CliError(f"{args.resume!r} is resumed as it was started; allowed with --resume: --compile-cache "
                               "and --no-progress")
            study, base, _ = load_study(args.resume)
            study_dir = args.resume
        else:
            task, seed = over.pop("env.task", "peg_insert"), over.pop("run.seed", 0)
            grid = {k: v for k, v in (("K", args.K), ("width", args.width), ("seeds", args.seeds)) if v is not None}
            study = StudyConfig(task=task, seed=seed, regime=args.regime, parallel_runs=args.parallel_runs,
                                threshold=args.threshold, **grid)
            from symmgrid_mjx.envs import get_task

            get_task(study.task)  # unknown task: a clear error before any compile
            base = train_config(study, over, platform)
            study_dir = args.study_dir or _fresh_dir(f"studies/{study.task}_{study.regime}")
    except ValueError as e:
        raise CliError(str(e)) from None
    cache = compile_cache(args.compile_cache)
    if cache:
        print(f"compilation cache: {cache} (--compile-cache off to disable)", flush=True)
    result = run_study(study, base, study_dir, resume=bool(args.resume), progress=args.progress)
    if args.num_processes > 1:
        jax.distributed.shutdown()
    print(json.dumps({k: result[k] for k in ("study_dir", "runs", "wallclock_s") if k in result}), flush=True)


def _platform_default_size() -> int:
    """The training profile's image size on this backend (128 on a GPU, 32 on a CPU)."""
    import jax

    from symmgrid_mjx.training.config import PROFILES

    return PROFILES["gpu" if jax.default_backend() == "gpu" else "cpu"]["env.image_size"]


def cmd_classifier(args: argparse.Namespace) -> None:
    """`classifier collect|train|eval`: the learned reward (see `training/classifier.py`)."""
    import json

    from symmgrid_mjx import reward as rw

    _quiet_warp()
    if args.action == "collect" and args.robot:
        from symmgrid_mjx.hardware.client import FrankaClient
        from symmgrid_mjx.hardware.collect import record_frames
        from symmgrid_mjx.hardware.real_env import RealFrankaEnv
        from symmgrid_mjx.training.classifier import classifier_cameras

        if args.label is None:
            raise CliError("--robot needs --label success|failure (the label of every frame this command records)")
        size = args.image_size or 128
        env = RealFrankaEnv(FrankaClient(args.robot, token=args.token), args.task, image_size=size,
                            max_episode_steps=args.frames + 1, reward_fn=lambda _obs: 0.0)  # never ends early
        res = record_frames(env, args.frames, args.label, classifier_cameras(args.task), args.out)
    elif args.action == "collect":
        from symmgrid_mjx.training import classifier as tcl

        cfg = tcl.CollectConfig(task=args.task, image_size=args.image_size or _platform_default_size(),
                                per_class=args.per_class, num_worlds=args.worlds, seed=args.seed)
        from symmgrid_mjx.envs import get_task

        get_task(cfg.task)  # unknown task: one line before any compile
        res = tcl.collect(cfg, args.out)
    elif args.action == "train":
        import dataclasses

        from symmgrid_mjx.agents.classifier import ClassifierConfig
        from symmgrid_mjx.training import classifier as tcl

        base = ClassifierConfig()
        net = dataclasses.replace(base.network, encoder=args.encoder, conv_trunk=args.conv_trunk)
        cfg = tcl.TrainClassifierConfig(classifier=dataclasses.replace(base, network=net), steps=args.steps,
                                        batch_size=args.batch_size, val_fraction=args.val_fraction, seed=args.seed)
        res = tcl.train(cfg, args.data, args.out)
    else:
        from symmgrid_mjx.training import classifier as tcl

        clf = rw.load_classifier(args.classifier)
        res = tcl.evaluate(clf, episodes=args.episodes, num_worlds=args.worlds, seed=args.seed, out=args.out)
        if args.out:
            from symmgrid_mjx.fileio import atomic_write

            atomic_write(Path(args.out) / "eval.json", lambda tmp: Path(tmp).write_text(json.dumps(res, indent=1)))
    print(json.dumps(res, default=str), flush=True)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="python -m symmgrid_mjx", description="SymmGrid RLPD on MJX FR3 tasks")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser, image_size: int = 128) -> None:
        sp.add_argument("--task", default="peg_insert", help="task name (see envs.registry)")
        sp.add_argument("--image-size", type=_positive_int("--image-size"), default=image_size)
        sp.add_argument("--seed", type=int, default=0)

    r = sub.add_parser("rollout", help="scripted expert in N worlds -> contact sheet PNG + GIF")
    common(r, 64)
    r.add_argument("--worlds", type=_positive_int("--worlds"), default=8)
    r.add_argument("--steps", type=_positive_int("--steps"), default=60)
    r.add_argument("--out", default="runs/rollout")
    r.set_defaults(fn=cmd_rollout)

    d = sub.add_parser("demos", help="collect scripted demos into a versioned .npz")
    common(d)
    d.add_argument("--episodes", type=_positive_int("--episodes"), default=None, help="default: the task's")
    d.add_argument("--worlds", type=_positive_int("--worlds"), default=8)
    d.add_argument("--out", default=None, help="default: demos/<task>.npz")
    d.set_defaults(fn=cmd_demos)

    t = sub.add_parser("train", help="train RLPD (+SymmGrid) from pixels in the batched sim")
    from symmgrid_mjx.training.config import add_config_args

    add_config_args(t)
    t.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue a run from its last checkpoint")
    t.add_argument("--compile-cache", default="auto", metavar="DIR|auto|off",
                   help=f"JAX persistent compilation cache (auto: {DEFAULT_COMPILE_CACHE} on CPU, off on GPU)")
    t.set_defaults(fn=cmd_train)

    st = sub.add_parser("study", help="the K x width pre-study: a grid of runs in one program, a table and a heatmap")
    st.add_argument("--K", type=_number_list("--K", int, "integers"), default=None, metavar="K1,K2,...",
                    help="default 1,3,9,27")
    st.add_argument("--width", type=_number_list("--width", float, "numbers"), default=None, metavar="W1,W2,...",
                    help="workspace widths in m, default 0.1,0.175,0.3")
    st.add_argument("--seeds", type=int, default=None, help="seeds per (K, W), default 5")
    st.add_argument("--regime", default="robot", choices=["robot", "throughput"],
                    help="robot: one world per run, the authors' updates per transition and buffer (default)")
    st.add_argument("--parallel-runs", type=int, default=0, metavar="N",
                    help="runs per program call (0: the whole grid at once; fewer if it does not fit in memory)")
    st.add_argument("--threshold", type=float, default=0.9, help="success rate for steps-to-threshold")
    st.add_argument("--study-dir", default=None, help="default studies/<task>_<regime> (a free name)")
    st.add_argument("--resume", default=None, metavar="STUDY_DIR", help="continue a killed study")
    st.add_argument("--report", default=None, metavar="STUDY_DIR",
                    help="write the results of a study's finished programs (table, JSON, plots), training nothing")
    st.add_argument("--progress", default=True, action=argparse.BooleanOptionalAction, help="show the progress bar")
    st.add_argument("--compile-cache", default="auto", metavar="DIR|auto|off",
                    help=f"JAX persistent compilation cache (auto: {DEFAULT_COMPILE_CACHE} on CPU, off on GPU)")
    st.add_argument("--num-processes", type=_positive_int("--num-processes"), default=1,
                    help="hosts sharing the grid (jax.distributed; one command per host, one shared study dir)")
    st.add_argument("--process-id", type=int, default=0, help="this host's index in 0..num_processes-1")
    st.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address (jax.distributed)")
    add_config_args(st, exclude=STUDY_OWNED)
    st.set_defaults(fn=cmd_study)

    cl = sub.add_parser("classifier", help="the learned reward: collect labelled frames, train, evaluate")
    csub = cl.add_subparsers(dest="action", required=True)
    cc = csub.add_parser("collect", help="labelled frames of the task's classifier cameras (sim, or --robot)")
    cc.add_argument("--task", default="peg_insert", help="task name (see envs.registry)")
    cc.add_argument("--out", required=True, help="dataset folder (appended to if it exists)")
    cc.add_argument("--per-class", type=_positive_int("--per-class"), default=1000,
                    help="sim: positives, and as many negatives (half near misses)")
    cc.add_argument("--worlds", type=_positive_int("--worlds"), default=32, help="sim: batched worlds")
    cc.add_argument("--image-size", type=_positive_int("--image-size"), default=None,
                    help="default: the training profile's (128 on a GPU, 32 on a CPU; 128 on the robot)")
    cc.add_argument("--seed", type=int, default=0)
    cc.add_argument("--robot", default=None, metavar="URL", help="record from a SERL robot server instead")
    cc.add_argument("--label", default=None, choices=["success", "failure"], help="robot: every frame's label")
    cc.add_argument("--frames", type=_positive_int("--frames"), default=200, help="robot: frames to record (10 Hz)")
    cc.add_argument("--token", default=os.environ.get("SYMMGRID_ROBOT_TOKEN") or None,
                    help="robot: X-Symmgrid-Token (default: $SYMMGRID_ROBOT_TOKEN)")
    ct = csub.add_parser("train", help="train the binary classifier on a collected dataset")
    ct.add_argument("--data", required=True, help="dataset folder from `classifier collect`")
    ct.add_argument("--out", required=True, help="classifier folder to write")
    ct.add_argument("--steps", type=_positive_int("--steps"), default=2000)
    ct.add_argument("--batch-size", type=_positive_int("--batch-size"), default=64)
    ct.add_argument("--val-fraction", type=float, default=0.2, help="held-out share of each class")
    ct.add_argument("--encoder", default="conv", choices=["conv", "resnet10"])
    ct.add_argument("--conv-trunk", default="default", choices=["default", "patch4"])
    ct.add_argument("--seed", type=int, default=0)
    ce = csub.add_parser("eval", help="precision, recall and confusion against the privileged success")
    ce.add_argument("--classifier", required=True, help="classifier folder from `classifier train`")
    ce.add_argument("--episodes", type=_positive_int("--episodes"), default=1000)
    ce.add_argument("--worlds", type=_positive_int("--worlds"), default=50)
    ce.add_argument("--seed", type=int, default=1)
    ce.add_argument("--out", default=None, help="folder for eval.json and errors.png (false positives/negatives)")
    cl.set_defaults(fn=cmd_classifier)

    fr = sub.add_parser("fake-robot", help="serve SERL's robot HTTP API from a CPU MuJoCo twin", add_help=False)
    fr.set_defaults(fn=None, hw="fake_robot")
    dp = sub.add_parser("deploy", help="run a trained policy on a robot (or fake-robot) at 10 Hz", add_help=False)
    dp.set_defaults(fn=None, hw="deploy")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("fake-robot", "deploy"):
        if argv[0] == "fake-robot":
            from symmgrid_mjx.fake_robot import main as hw_main
        else:
            from symmgrid_mjx.hardware.deploy import main_deploy as hw_main
        return int(hw_main(argv[1:]) or 0)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0) or a bad argument (2, one line already printed)
        return int(e.code or 0)
    try:
        args.fn(args)
    except CliError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as e:
        if os.environ.get("SYMMGRID_DEBUG"):
            raise
        print(f"error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0

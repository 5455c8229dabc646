"""`deploy`: run a trained policy at 10 Hz on a robot (or the fake robot) and record every episode.

Owns the deployment loop: load the checkpoint through `symmgrid_mjx.policy.load_policies`, refuse one
whose observation/action spec differs from the robot env's (exit 2, one line), run `RealFrankaEnv`
episodes, and record each (observations, actions, rewards, success) as it goes: one `.npz` per episode
written atomically next to a JSONL index that is flushed and fsynced per episode. Ctrl-C (SIGINT) stops
safely: the current step finishes, the measured pose is commanded (the arm holds) and the gripper is
not touched; a second Ctrl-C aborts at once (after the same hold attempt). Everything runs in the
main thread; the policy is jitted (and compiled before the first episode). Arguments, the robot URL
included, are checked before anything heavy loads. Exit codes: 0 done, 1 robot/policy fault (safe hold
attempted), 2 bad arguments or checkpoint, 130 interrupted.

A reset-free relocation checkpoint holds a forward and a backward policy: `--direction cycle` (its
default) runs them as SERL's reset-free loop does, each episode with the policy of its tray (`task_id`),
starting forward and switching to the other direction after a success; `forward`/`backward` runs one.

    python -m symmgrid_mjx deploy --checkpoint RUN_DIR --robot URL --episodes N
        [--out FILE.jsonl] [--token T] [--max-steps K] [--task NAME] [--camera-ids wrist_1=0,wrist_2=2]
        [--direction cycle|forward|backward]
"""

from __future__ import annotations

import datetime
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

from symmgrid_mjx.argparsing import OneLineParser, exit_code
from symmgrid_mjx.fileio import atomic_write_npz
from symmgrid_mjx.hardware.client import TOKEN_ENV, URL_FORM, parse_robot_url
from symmgrid_mjx.robot import serl


def _parse_camera_ids(text: str) -> dict[str, int | str]:
    out: dict[str, int | str] = {}
    for item in filter(None, text.split(",")):
        name, sep, dev = item.partition("=")
        if not sep or not name or not dev:
            raise ValueError(f"--camera-ids item {item!r}; expected NAME=DEVICE")
        out[name.strip()] = int(dev) if dev.strip().isdigit() else dev.strip()
    return out


class EpisodeRecorder:
    """Per-episode `.npz` files (`<stem>_ep0000.npz`) next to the JSONL index `out`."""

    def __init__(self, out: Path) -> None:
        self.out = out
        out.parent.mkdir(parents=True, exist_ok=True)
        self._index = open(out, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()
        self.count = self.successes = 0
        self.new_episode({}, {})

    def new_episode(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> None:
        self.obs: list[dict[str, np.ndarray]] = [obs] if obs else []
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.step_info: list[dict[str, Any]] = []
        self.reset_info = info

    def add(self, action: np.ndarray, obs: dict[str, np.ndarray], reward: float,
            info: dict[str, Any]) -> None:
        self.actions.append(np.asarray(action, np.float32))
        self.obs.append(obs)
        self.rewards.append(float(reward))
        self.step_info.append(info)

    def finish(self, end: str, meta: dict[str, Any]) -> dict[str, Any]:
        """Write the episode (atomically) and append its index line; returns the index record."""
        name = f"{self.out.stem}_ep{self.count:04d}.npz"
        arrays: dict[str, np.ndarray] = {}
        for k in (self.obs[0] if self.obs else {}):
            arrays[f"obs/{k}"] = np.stack([o[k] for o in self.obs])
        t = len(self.actions)
        arrays["actions"] = np.stack(self.actions) if t else np.zeros((0,), np.float32)
        arrays["rewards"] = np.asarray(self.rewards, np.float32)
        arrays["success"] = np.asarray(any(i["success"] for i in self.step_info))
        arrays["commanded_pose"] = np.asarray([i["commanded_pose"] for i in self.step_info], np.float64)
        arrays["step_s"] = np.asarray([i["step_s"] for i in self.step_info], np.float64)
        arrays["overrun"] = np.asarray([i["overrun"] for i in self.step_info], bool)
        if "reset_pose" in self.reset_info:
            arrays["reset_pose"] = np.asarray(self.reset_info["reset_pose"], np.float64)
        atomic_write_npz(self.out.parent / name, arrays)
        steps_s = arrays["step_s"]
        rec = {
            "episode": self.count, "file": name, "steps": t, "return": float(np.sum(arrays["rewards"])),
            "success": bool(arrays["success"]), "end": end, "overruns": int(arrays["overrun"].sum()),
            "mean_step_s": float(steps_s.mean()) if t else None,
            "max_step_s": float(steps_s.max()) if t else None,
            "reset_converged": self.reset_info.get("reset_converged"),
            "time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), **meta,
        }
        self._index.write(json.dumps(rec) + "\n")
        self._index.flush()
        os.fsync(self._index.fileno())
        self.count += 1
        self.successes += int(rec["success"])
        self.new_episode({}, {})
        return rec

    def close(self) -> None:
        self._index.close()


def _default_out(checkpoint: Path) -> Path:
    run_dir = checkpoint.parent.parent if (checkpoint / "meta.json").is_file() else checkpoint
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    return run_dir / "deploy" / f"{stamp}.jsonl"


def main_deploy(argv: list[str] | None = None) -> int:
    """Run `deploy`; returns the exit code (see the module doc)."""
    return exit_code(_main_deploy, argv)


def _main_deploy(argv: list[str] | None) -> int:
    ap = OneLineParser(prog="deploy", description="Run a trained policy on an FR3 robot server at 10 Hz.")
    ap.add_argument("--checkpoint", required=True, help="run dir (latest checkpoint) or a ckpt_* dir")
    ap.add_argument("--robot", required=True, help="robot server URL, e.g. http://127.0.0.1:5000/")
    ap.add_argument("--episodes", type=int, required=True, help="number of episodes (>= 1)")
    ap.add_argument("--out", default=None, help="JSONL index path (episodes go next to it as .npz)")
    ap.add_argument("--token", default=os.environ.get(TOKEN_ENV) or None,
                    help=f"X-Symmgrid-Token (default: ${TOKEN_ENV})")
    ap.add_argument("--task", default=None, help="robot env task (default: the checkpoint's)")
    ap.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the task's)")
    ap.add_argument("--camera-ids", default=None, help="OpenCV devices NAME=ID,...; default: server images")
    ap.add_argument("--image-size", type=int, default=None,
                    help="camera image size the robot env produces (default: the checkpoint's)")
    ap.add_argument("--timeout", type=float, default=1.0, help="per-request timeout, s")
    ap.add_argument("--seed", type=int, default=0, help="reset randomisation seed")
    ap.add_argument("--no-randomize-reset", action="store_true")
    ap.add_argument("--classifier", default=None, metavar="DIR",
                    help="reward classifier folder (`classifier train`): SERL's image reward on the robot's images")
    ap.add_argument("--direction", default=None, choices=("cycle", *serl.DIRECTIONS),
                    help="relocation: which policy runs (default cycle: forward, then the other after each success)")
    ap.add_argument("--task-params", default=None, metavar="JSON",
                    help="task parameters file (serl.load_task_params: a preset plus your target/reset poses)")
    args = ap.parse_args(argv)
    try:
        parse_robot_url(args.robot)
    except ValueError as e:
        ap.error(f"--robot {args.robot!r} is invalid ({e}); allowed: {URL_FORM}")
    if args.episodes < 1:
        ap.error(f"--episodes {args.episodes} invalid; allowed: >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        ap.error(f"--max-steps {args.max_steps} invalid; allowed: >= 1")
    if not 0 < args.timeout <= 60:
        ap.error(f"--timeout {args.timeout} invalid; allowed: (0, 60] s")
    if args.task is not None and args.task not in serl.TASK_PARAMS:
        ap.error(f"--task {args.task!r} invalid; allowed: {', '.join(sorted(serl.TASK_PARAMS))}")
    try:
        camera_ids = _parse_camera_ids(args.camera_ids) if args.camera_ids else None
    except ValueError as e:
        ap.error(str(e))

    # Heavy imports after argument checks (the policy's networks, checkpoint I/O).
    from symmgrid_mjx.hardware.client import FrankaClient, RobotError
    from symmgrid_mjx.hardware.real_env import POSE_REWARD_TASKS, NonFiniteActionError, RealFrankaEnv, env_spec_dict
    from symmgrid_mjx.policy import check_spec_compatible, load_policies

    ckpt = Path(args.checkpoint)
    try:
        policies = load_policies(ckpt)  # by direction (task_id); one for a task that is not reset-free
        policy = policies[0]
    except (OSError, ValueError, KeyError) as e:
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"deploy: error: cannot load checkpoint {str(ckpt)!r}: {reason}", file=sys.stderr)
        return 2
    if args.direction is not None and len(policies) == 1:
        print(f"deploy: error: --direction {args.direction} is invalid for {str(ckpt)!r}: it holds one policy; "
              "allowed: a reset-free (forward/backward) checkpoint", file=sys.stderr)
        return 2
    direction = args.direction or ("cycle" if len(policies) > 1 else None)
    task = args.task or policy.spec.task
    if task not in serl.TASK_PARAMS:
        print(f"deploy: error: checkpoint task {task!r} unknown; pass --task", file=sys.stderr)
        return 2
    if args.classifier is None and task not in POSE_REWARD_TASKS:
        print(f"deploy: error: --classifier is required for task {task!r}: SERL rewards it with a learned image "
              "classifier; allowed: a `classifier train` folder", file=sys.stderr)
        return 2
    if args.image_size is None:  # the size the policy was trained at (its spec's first camera)
        sizes = [shape[0] for key, (shape, _) in policy.spec.obs_dict().items() if key != "state"]
        args.image_size = sizes[0] if sizes else 128
    try:
        check_spec_compatible(policy.spec, env_spec_dict(task, args.image_size))
    except ValueError as e:
        print(f"deploy: refusing checkpoint {str(ckpt)!r} for the {task} robot env: {e} "
              f"(checkpoint first, robot env second)", file=sys.stderr)
        return 2

    # Compile the policies now: a first-step compile would stall the 10 Hz loop.
    for p in policies:
        p({k: np.zeros(s, d) for k, (s, d) in p.spec.obs_dict().items()})

    stop = {"requested": False}

    def _on_sigint(_sig: int, _frame: Any) -> None:
        stop["requested"] = True
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C aborts at once
        print("deploy: Ctrl-C: stopping after this step (the arm will hold its pose)",
              file=sys.stderr, flush=True)

    reward_fn = None
    if args.classifier is not None:
        from symmgrid_mjx.reward import RewardClassifier, load_classifier

        try:
            clf = load_classifier(args.classifier)
            clf.spec.check_compatible(task, args.image_size, tuple(serl.get_task_params(task).cameras),
                                      repr(args.classifier))
        except (OSError, ValueError) as e:
            print(f"deploy: error: {str(e).splitlines()[0]}", file=sys.stderr)
            return 2
        reward_fn = RewardClassifier(clf)
    signal.signal(signal.SIGINT, _on_sigint)
    client = FrankaClient(args.robot, token=args.token, timeout=args.timeout)
    try:
        env = RealFrankaEnv(client, task, camera_ids=camera_ids, image_size=args.image_size,
                            max_episode_steps=args.max_steps, randomize_reset=not args.no_randomize_reset,
                            reward_fn=reward_fn, params_file=args.task_params)
    except (RobotError, ValueError, RuntimeError) as e:
        print(f"deploy: error: {e}", file=sys.stderr)
        return 1

    out = Path(args.out) if args.out else _default_out(ckpt)
    rec = EpisodeRecorder(out)
    meta = {"checkpoint": str(ckpt), "task": task, "robot": client.url}
    print(f"deploy: task={task} robot={client.url} episodes={args.episodes} out={out}"
          + (f" direction={direction}" if direction else ""), flush=True)
    code, end = 0, "limit"
    tray = 0 if direction in (None, "cycle") else serl.DIRECTIONS.index(direction)
    try:
        for ep in range(args.episodes):
            if stop["requested"]:
                end, code = "interrupted", 130
                break
            opts = {"task_id": tray} if direction else None
            obs, info = env.reset(seed=args.seed + ep, options=opts)
            policy = policies[tray] if direction else policies[0]
            if direction:
                meta = {**meta, "direction": serl.DIRECTIONS[tray]}
            rec.new_episode(obs, info)
            end = "limit"
            while True:
                if stop["requested"]:
                    end, code = "interrupted", 130
                    break
                action = policy(obs)
                obs, reward, terminated, truncated, info = env.step(action)
                rec.add(action, obs, reward, info)
                if terminated or truncated:
                    end = "success" if info["success"] else "limit"
                    break
            if end == "interrupted":
                break
            r = rec.finish(end, meta)
            print(f"deploy: episode {r['episode']}: steps={r['steps']} return={r['return']:g} "
                  f"success={r['success']} overruns={r['overruns']}"
                  + (f" direction={meta['direction']}" if direction else ""), flush=True)
            if direction == "cycle" and end == "success":  # SERL's reset-free loop: the other tray next
                tray = (tray + 1) % len(policies)
    except NonFiniteActionError as e:  # the env already held the pose and sent nothing
        end, code = "nonfinite_action", 1
        print(f"deploy: error: {e}", file=sys.stderr)
    except RobotError as e:
        end, code = "robot_error", 1
        print(f"deploy: error: {e}", file=sys.stderr)
    except KeyboardInterrupt:
        end, code = "interrupted", 130
    except (ValueError, RuntimeError) as e:  # e.g. the policy refused an observation
        end, code = "error", 1
        print(f"deploy: error: {type(e).__name__}: {str(e).splitlines()[0]}", file=sys.stderr)
    finally:
        if code != 0:
            try:
                env.hold()  # the arm stays where it is; the gripper is not commanded
                print("deploy: holding the measured pose", file=sys.stderr)
            except (RobotError, OSError) as e:
                print(f"deploy: could not command a hold: {e}", file=sys.stderr)
            if rec.actions or rec.obs:
                r = rec.finish(end, meta)
                print(f"deploy: partial episode {r['episode']} recorded ({r['steps']} steps, end={end})",
                      file=sys.stderr)
        rec.close()
        env.close()
    print(f"deploy: done: {rec.count} episode(s) recorded, {rec.successes} success(es); index {out}",
          flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main_deploy())

"""`main(argv)`: the `fake-robot` command, a simulated FR3 behind SERL's franka_server HTTP API.

    python -m symmgrid_mjx fake-robot --task peg_insert [--host 127.0.0.1] [--port 5000]
        [--token T] [--image-size 128] [--gripper franka|robotiq] [--lockstep] [--debug]

`--gripper` (default: the task's `TaskParams.gripper`) sets what `gripper_pos` reads and what
`/move_gripper` means, as SERL's server with that gripper (`serl.gripper_reading`). `--lockstep`: no
real-time loop, each `/pose` runs one policy period (deterministic; `FakeRobot`).

The token may instead come from the environment variable SYMMGRID_ROBOT_TOKEN (not visible in `ps`);
`--token` wins, and an empty value means no token.

Checks the arguments first (a bad one: one line, exit 2; the simulator is imported only after), builds
the `FakeRobot`, compiles its cameras at `--image-size` (`mjx.render`: no OpenGL library needed) and
serves it until SIGINT/SIGTERM (exit 0). The ready line `fake-robot ready on http://HOST:PORT/ ...` goes
to stdout once requests are served; the HTTP server runs in the main thread.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
from typing import Any

from symmgrid_mjx.argparsing import OneLineParser, exit_code
from symmgrid_mjx.hardware.client import TOKEN_ENV, TOKEN_HEADER


def main(argv: list[str] | None = None) -> int:
    """Run the fake robot server; returns the exit code (0 after SIGINT/SIGTERM, 1 bind/start failure,
    2 bad arguments)."""
    return exit_code(_main, argv)


def _main(argv: list[str] | None) -> int:
    ap = OneLineParser(prog="fake-robot", description="Simulated FR3 behind SERL's franka_server HTTP API.")
    ap.add_argument("--task", default="peg_insert", help="a simulated task of envs.registry")
    ap.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    ap.add_argument("--port", type=int, default=5000, help="TCP port (0: pick a free one)")
    ap.add_argument("--token", default=None,
                    help=f"require this {TOKEN_HEADER} header (default: ${TOKEN_ENV} if set and non-empty)")
    ap.add_argument("--image-size", type=int, default=128, help="default /getimage size (square)")
    ap.add_argument("--gripper", default=None, help="franka or robotiq (default: the task's TaskParams.gripper)")
    ap.add_argument("--lockstep", action="store_true", help="each /pose runs one policy period; no real-time loop")
    ap.add_argument("--debug", action="store_true", help="enable /debug_fault (fault injection, tests)")
    args = ap.parse_args(argv)
    if not 0 <= args.port <= 65535:
        ap.error(f"--port {args.port} invalid; allowed: 0..65535")
    if not 8 <= args.image_size <= 480:
        ap.error(f"--image-size {args.image_size} invalid; allowed: 8..480")
    token_src = "--token"
    if args.token is None:
        args.token, token_src = os.environ.get(TOKEN_ENV) or None, f"${TOKEN_ENV}"
    if args.token is not None and (not args.token.isprintable() or not args.token.strip()):
        ap.error(f"{token_src} must be printable and not blank")

    from symmgrid_mjx.robot import serl

    if args.gripper is not None and args.gripper not in serl.GRIPPERS:
        ap.error(f"--gripper {args.gripper!r} invalid; allowed: {', '.join(serl.GRIPPERS)}")
    from symmgrid_mjx.envs import registry

    try:
        rec = registry.get_task(args.task)
    except ValueError as e:
        ap.error(f"--task: {str(e).splitlines()[0]}")
    params = rec.params if args.gripper is None else dataclasses.replace(rec.params, gripper=args.gripper)

    from symmgrid_mjx.fake_robot.server import serve
    from symmgrid_mjx.fake_robot.sim import FakeRobot

    try:
        robot = FakeRobot(args.task, image_size=args.image_size, params=params, lockstep=args.lockstep)
        robot.warm_cameras()  # a first /getimage then answers within a client's timeout
    except (OSError, ValueError) as e:  # e.g. a scene file missing from the assets
        print(f"fake-robot: error: cannot build the {args.task} simulation: {str(e).splitlines()[0]}",
              file=sys.stderr)
        return 1
    try:
        server = serve(robot, args.host, args.port, args.token, args.debug)
    except OSError as e:
        print(f"fake-robot: error: cannot bind {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr)
        return 1
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"fake-robot: warning: listening on {args.host}, not loopback only", file=sys.stderr)

    def _term(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    robot.start()
    robot.warm_in_background()
    host, port = server.server_address[:2]
    print(f"fake-robot ready on http://{host}:{port}/ task={args.task} gripper={params.gripper} "
          f"token={'on' if args.token else 'off'} lockstep={'on' if args.lockstep else 'off'} "
          f"debug={'on' if args.debug else 'off'}", flush=True)
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        robot.stop()
    return 0

"""`FakeRobot`: a CPU MuJoCo simulation of the FR3 in a registered task's scene, as the robot server sees it.

Owns the simulated arm, gripper, impedance controller and cameras. The scene, held tool, reset finger
opening and controller parameter sets come from the task registry (`envs.registry.get_task`) and the
task's SERL parameters, so every simulated task is served as the MJX env simulates it: the controller
starts with the task's COMPLIANCE set (`envs.base.controller_params`), the reset joints are the IK of the
reset pose SERL's reset commands (`serl.serl_reset_pose6`). Threads: "physics" steps `mj_step` in real
time at `physics_dt` (5 ms) and runs the jitted JAX impedance law (`robot.controller.control`, one
compile per distinct `ImpedanceParams`) on every substep; "warm" compiles the other SERL parameter sets
at start. Callers (the HTTP request threads) use the public methods; the
physics is serialised by one `RLock`. `state()` is one jitted readout (Jacobian, `J dq`, the wrench as
SERL sends it through `envs.wrench.external_wrench` and the gripper reading in the task's gripper units
through `serl.gripper_reading`, as the MJX env computes them) plus the TCP quaternion as SERL's server
computes it (`quat_as_serl_server`).

With `lockstep=True` the fake robot steps as the env (`impl="c"`) does: no physics thread; each accepted
`/pose` runs exactly one policy period (`1 / serl.CONTROL_HZ`, the env's substeps) before it is answered,
nothing else advances the simulation (a joint reset runs its whole move inside the request), and the
integration state is rounded to float32 around every substep, as `envs.host_physics` rounds it. The
real-time loop advances by the wall clock, so how many substeps fall between a `/pose` and the next
`/getstate` depends on scheduling; and with float64 states the two agree to ~1e-7 m but the wrench only
to ~1e-4 N (a pose's float32 rounding times 2000 N/m). Lockstep makes a request sequence give the
observations `Env.step` gives (the sim-to-fake parity test).

As on the real stack, the controller holds the last commanded pose for as long as no new one comes
(SERL's franka_server only publishes equilibrium poses; the C++ controller keeps the last one). The
gripper cannot close through a held tool: a finger target below the tool's grasp opening stops there.

Cameras render with the simulation's own renderer, `mjx.render` (MJX-Warp, CPU or GPU; no OpenGL): one
render context per (camera, width, height), with the shading terms `envs.render.render_features` keeps
for the scene at the reset pose, every geom of `envs.render.RENDER_GEOM_GROUPS`, no shadows, as the env's
`render.Cameras`. At the env's image size a square `/getimage` is the training image at the same state
(SERL's crop and resize leave it unchanged, cropped camera or not). A squashed camera (the relocation's front,
`envs.assets.squashed_cameras`) shows its whole frame at every size (`envs.cameras.stretch_sensor`): at 640x480
the true 4:3 camera (square pixels), which SERL's uncropped resize turns into about the training image, at the
square the training image itself; a fovy camera at 640x480 is the 4:3 frame whose centred crop is the training
image. The kinematics it draws are those the last `mj_step` computed, as in the env. Contexts are built and
compiled on first use (seconds on a CPU; `warm_cameras` does it ahead for the default size), the oldest dropped
beyond `MAX_RENDER_CONTEXTS`.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from symmgrid_mjx.envs import assets, host_physics, registry, render, wrench
from symmgrid_mjx.envs import cameras as env_cameras
from symmgrid_mjx.envs.base import controller_params
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import fr3, serl
from symmgrid_mjx.robot.update_param import impedance_from_serl, impedance_to_serl, json_float, show_value

WORKSPACE_LOW = (-1.0, -1.0, -0.2)  # set_pose targets outside this box (m, base frame) are refused
WORKSPACE_HIGH = (1.0, 1.0, 1.3)
JOINT_RESET_S = 1.0
REALSENSE_SIZE = (640, 480)  # SERL's camera frames (width, height): the largest /getimage
MAX_RENDER_CONTEXTS = 8
_RENDER_FIELDS = ("geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat")  # what mjx.refit_bvh / mjx.render read
_RENDER_IMPL_FIELDS = ("light_xpos", "light_xdir")  # under the Warp impl these live in `Data._impl`

# One compile per distinct ImpedanceParams; args (params, cs, target pos, target quat, q, dq, qfrc_bias, dt, gravity).
_control = jax.jit(ctl.control, static_argnums=(0, 7))


class BadRequest(ValueError):
    """A refused command: one-line reason, and the HTTP status `code` the server answers with."""

    def __init__(self, reason: str, code: int = 400) -> None:
        super().__init__(reason)
        self.code = code


def finite_number(v: Any, what: str) -> float:
    """`v` as a float if it is a finite JSON number (not a bool; huge integers included), else BadRequest
    naming `what`, the value and what is allowed."""
    f = json_float(v)
    if f is None:
        raise BadRequest(f"{what}={show_value(v)} is not a finite number; allowed: finite JSON numbers")
    return f


def quat_as_serl_server(rot: np.ndarray) -> np.ndarray:
    """Unit xyzw quaternion of a rotation matrix as SERL's franka_server reports it.

    franka_server.py `_set_currpos`: `R.from_matrix(O_T_EE[:3, :3]).as_quat()` (SciPy, not canonical):
    the pivot is the largest of the diagonal entries and the trace, which makes the largest-magnitude
    component positive. No w >= 0 rule, so with the tool pointing down (rx near pi) x stays the largest
    positive component and the sign does not flip from one reading to the next.
    """
    m = np.asarray(rot, np.float64).reshape(3, 3)
    diag = np.diag(m)
    trace = float(diag.sum())
    q = np.empty(4)
    choice = int(np.argmax([diag[0], diag[1], diag[2], trace]))
    if choice != 3:
        i = choice
        j, k = (i + 1) % 3, (i + 2) % 3
        q[i] = 1.0 - trace + 2.0 * m[i, i]
        q[j] = m[j, i] + m[i, j]
        q[k] = m[k, i] + m[i, k]
        q[3] = m[k, j] - m[j, k]
    else:
        q[:3] = m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]
        q[3] = 1.0 + trace
    return q / np.linalg.norm(q)


def _make_readout(ids: assets.ModelIds, gravity: np.ndarray, gripper: str) -> Any:
    mass, com_local = ids.hand_subtree_mass, np.asarray(ids.hand_subtree_com_local, np.float32)

    @jax.jit
    def readout(q, dq, flange_rot, flange_pos, tcp_rot, tcp_pos, f_sensor, t_sensor, finger_sum):
        """As envs/base.py: J, vel = J dq, the wrench as SERL sends it (TCP frame) and the gripper reading."""
        jac = fr3.tcp_jacobian(q)
        force, torque = wrench.external_wrench(f_sensor, t_sensor, flange_rot, flange_pos, tcp_rot, tcp_pos,
                                               mass, com_local, gravity)
        return jac, jac @ dq, force, torque, serl.gripper_reading(finger_sum, gripper, 2 * fr3.FINGER_MAX)

    return readout


def _like(old: Any, new: np.ndarray) -> Any:
    """`new` as an mjx.Model field like `old` (a static NumPy field or a JAX array), of its dtype."""
    return np.asarray(new, old.dtype) if isinstance(old, np.ndarray) else jnp.asarray(new, old.dtype)


class _RenderContext:
    """One camera at one size: its MJX-Warp render context and the jitted draw (refit the BVH, render)."""

    def __init__(self, m: mujoco.MjModel, mx: Any, template: Any, camera: str, width: int, height: int,
                 features: dict[str, bool], warp_lock: threading.Lock) -> None:
        with warp_lock:  # builds the BVHs with Warp kernels
            self.rc = mjx.create_render_context(
                m, nworld=1, cam_res=(width, height), render_rgb=True, render_depth=False, cam_active=[camera],
                use_shadows=False, enabled_geom_groups=list(render.RENDER_GEOM_GROUPS), **features)
        ctx = self.rc.pytree()

        def draw(d: Any, fields: dict[str, jax.Array]) -> jax.Array:
            impl = {k: fields[k] for k in _RENDER_IMPL_FIELDS if k in fields}
            d = d.replace(**{k: fields[k] for k in _RENDER_FIELDS}, _impl=d._impl.replace(**impl))
            rgb, _, _ = mjx.render(mx, mjx.refit_bvh(mx, d, ctx), ctx)
            return rgb

        self.shape = (height, width)
        self.template = template
        self.draw: Any = None
        self._draw = jax.jit(draw)

    def __call__(self, fields: dict[str, np.ndarray], warp_lock: threading.Lock) -> np.ndarray:
        if self.draw is None:  # compile (XLA only) outside the Warp lock
            self.draw = self._draw.lower(self.template, fields).compile()
        with warp_lock:
            packed = np.asarray(self.draw(self.template, fields))[0, : self.shape[0] * self.shape[1]]
        chans = [(packed >> s) & 0xFF for s in (16, 8, 0)]  # packed ABGR -> R, G, B (as envs/render.py)
        return np.stack(chans, -1).astype(np.uint8).reshape(self.shape + (3,))


class FakeRobot:
    """The simulated arm, controller, gripper and cameras of `task` (see the module doc).

    ValueError (one line, naming the simulated tasks) for a task the registry does not simulate. `params`
    replaces the task's SERL parameters (same name; e.g. another `gripper`, which sets the units of
    `gripper_pos` and of `/move_gripper`). `lockstep`: no real-time loop; each `/pose` runs one policy
    period (module doc). `physics_dt` must divide the 0.1 s policy period.
    """

    def __init__(self, task: str = "peg_insert", image_size: int = 128, physics_dt: float = 0.005,
                 params: serl.TaskParams | None = None, lockstep: bool = False) -> None:
        rec = registry.get_task(task)
        if params is not None and params.name != rec.name:
            raise ValueError(f"params.name={params.name!r} is invalid; allowed: the task {rec.name!r}")
        period = 1.0 / serl.CONTROL_HZ
        steps = round(period / physics_dt) if physics_dt > 0 else 0
        if steps < 1 or abs(steps * physics_dt - period) > 1e-9:
            raise ValueError(f"physics_dt={physics_dt!r} is invalid; allowed: the {period:g} s policy period "
                             "divided by a positive integer (e.g. 0.005, 0.001)")
        self.task = rec.params if params is None else params
        m = assets.compile_scene(rec.task_cls.scene, rec.task_cls.tool)
        self.finger_reset = float(rec.task_cls(m, rec.params).finger_opening())
        # A held tool (welded to the hand in the scene) stops the fingers at its grasp opening, as the
        # real object does; without one the fingers close fully.
        self.finger_min = self.finger_reset if rec.task_cls.tool is not None else 0.0
        m.opt.timestep = physics_dt
        self.m, self.d = m, mujoco.MjData(m)
        self.ids = assets.ModelIds.from_model(m)
        self.dt, self.image_size = physics_dt, image_size
        self.lockstep, self.steps_per_pose = bool(lockstep), steps
        self.cameras = tuple(m.camera(i).name for i in range(m.ncam))
        self.squashed_cameras = assets.squashed_cameras(m)
        self._readout = _make_readout(self.ids, np.array(m.opt.gravity), self.task.gripper)

        # The reset pose as SERL's reset commands it (euler_2_quat's ry flip), as the env's `q_reset`.
        reset6 = serl.serl_reset_pose6(jnp.asarray(self.task.reset_pose, jnp.float32))
        self.q_reset = fr3.ik_pose7(np.asarray(serl.pose6_to_pose7(reset6)))

        self.lock = threading.RLock()
        self.params = controller_params("compliance", self.task)  # what RealFrankaEnv's reset sends first
        self.mode = "impedance"  # | "off" (stopimp) | "joint" (jointreset motion)
        self.finger_target = self.finger_reset
        qpos = self.m.qpos0.copy()
        qpos[self.ids.arm_qpos] = self.q_reset
        qpos[self.ids.finger_qpos] = self.finger_target
        self._place(qpos, np.zeros(m.nv), np.zeros(m.nv))
        self._hold_here()
        self._warm(self.params)  # compile the controller before the physics thread starts
        # Cameras: the shading terms the scene needs at the reset pose (as the env's render.Cameras).
        self._render_features = render.render_features(m, self.d)
        self._render_contexts: OrderedDict[tuple[str, int, int], _RenderContext] = OrderedDict()
        self._render_build_lock = threading.Lock()  # one context built at a time
        self._warp_lock = threading.Lock()  # Warp work on the render contexts (their buffers are shared)
        self._render_model: tuple[Any, Any] | None = None  # (mx, batched template Data), built on first use

        # Counters (under self.lock).
        self.last_pose_t = 0.0
        self.lag_resets = 0
        self.sim_steps = 0
        self._joint_path: tuple[np.ndarray, np.ndarray, int, int] | None = None

        self._stop = threading.Event()
        self._threads = [] if self.lockstep else [threading.Thread(target=self._physics_loop, name="physics",
                                                                   daemon=True)]
        self.state()  # compile the readout before serving

    # ------------------------------------------------------------------ physics (hold self.lock)
    def _place(self, qpos: np.ndarray, qvel: np.ndarray, qacc_warmstart: np.ndarray) -> None:
        """The simulation at (qpos, qvel), held still under bias compensation as the env's reset holds it
        (so the wrench reads ~0 at rest), the gripper at its target."""
        i, d = self.ids, self.d
        d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = qpos, qvel, qacc_warmstart
        d.ctrl[:] = 0.0
        d.ctrl[i.gripper_actuator] = self.finger_target
        mujoco.mj_forward(self.m, d)
        d.ctrl[:7] = d.qfrc_bias[i.arm_dof]
        mujoco.mj_forward(self.m, d)

    def measured_pose(self) -> np.ndarray:
        """TCP [xyz, xyzw] from the simulated site (NumPy; used for holds)."""
        i = self.ids
        wxyz = np.zeros(4)
        mujoco.mju_mat2Quat(wxyz, self.d.site_xmat[i.tcp_site])
        return np.concatenate([self.d.site_xpos[i.tcp_site], wxyz[1:], wxyz[:1]])

    def _hold_here(self) -> None:
        """Target = measured pose and a fresh controller state (as starting SERL's controller does)."""
        p = self.measured_pose().astype(np.float32)
        self.target = p
        self._pose_seen = p  # the equilibrium pose the controller's error sum belongs to
        q = self.d.qpos[self.ids.arm_qpos].astype(np.float32)  # SERL's nullspace target: the joints at start
        self.cs = ctl.init_state(p[:3], p[3:], q, self.params)

    def _warm(self, params: ctl.ImpedanceParams) -> None:
        z7 = np.zeros(7, np.float32)
        t = self.target
        tau, _ = _control(params, self.cs, t[:3], t[3:], self.q_reset, z7, z7, self.dt, z7)
        jax.block_until_ready(tau)

    def _substep(self) -> None:
        i, d = self.ids, self.d
        q = d.qpos[i.arm_qpos].astype(np.float32)
        dq = d.qvel[i.arm_dof].astype(np.float32)
        bias = d.qfrc_bias[i.arm_dof]
        if self.mode == "joint" and self._joint_path is not None:  # kinematic joint-space move
            q0, q1, k, n = self._joint_path
            s = min(1.0, (k + 1) / n)
            s = s * s * (3 - 2 * s)
            d.qpos[i.arm_qpos] = q0 + s * (q1 - q0)
            d.qvel[:] = 0.0
            mujoco.mj_forward(self.m, d)
            self._joint_path = (q0, q1, k + 1, n) if k + 1 < n else None
            self.sim_steps += 1
            return
        if self.mode == "impedance":
            t = self.target
            if t is not self._pose_seen:  # a new /pose message: SERL zeroes the error sum (cpp:278)
                self.cs, self._pose_seen = ctl.new_pose(self.cs), t
            jnt = self.m.dof_jntid[i.arm_dof]
            body = self.m.jnt_bodyid[jnt]
            grav = ctl.subtree_gravity(d.xaxis[jnt], d.xanchor[jnt], d.subtree_com[body],
                                       self.m.body_subtreemass[body], self.m.opt.gravity)  # qfrc_bias's gravity part
            tau, self.cs = _control(self.params, self.cs, t[:3], t[3:], q, dq, bias.astype(np.float32),
                                    self.dt, grav.astype(np.float32))
            d.ctrl[:7] = np.asarray(tau)
        else:  # impedance stopped: gravity-compensated and lightly damped, like the robot's own mode
            d.ctrl[:7] = bias - 2.0 * dq
        d.ctrl[i.gripper_actuator] = self.finger_target
        self._round_state()
        mujoco.mj_step(self.m, d)
        self._round_state()
        self.sim_steps += 1

    def _round_state(self) -> None:
        """Lockstep: the integration state in float32, as the env keeps it between substeps."""
        for f in host_physics.STATE_FIELDS if self.lockstep else ():
            v = getattr(self.d, f)
            if np.ndim(v):
                v[...] = v.astype(np.float32)
            elif f == "time":
                self.d.time = float(np.float32(v))

    def _physics_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_t:
                time.sleep(min(next_t - now, 0.01))
                continue
            with self.lock:
                self._substep()
            next_t += self.dt
            if time.monotonic() - next_t > 0.1:  # fell behind (CPU contention): drop the backlog
                next_t = time.monotonic()
                self.lag_resets += 1

    # ------------------------------------------------------------------ cameras
    def _context(self, camera: str, width: int, height: int) -> _RenderContext:
        key = (camera, width, height)
        with self._render_build_lock:
            ctx = self._render_contexts.get(key)
            if ctx is None:
                if self._render_model is None:
                    mx = mjx.put_model(self.m, impl="warp")
                    d0 = mjx.make_data(self.m, impl="warp")
                    self._render_model = mx, jax.vmap(lambda _: d0)(jnp.zeros(1))  # one world
                m, (mx, template) = self.m, self._render_model
                if camera in self.squashed_cameras:  # its whole frame at any size (module doc)
                    m = env_cameras.stretch_sensor(m, m.camera(camera).id, width, height)
                    mx = mx.replace(**{k: _like(getattr(mx, k), getattr(m, k)) for k in ("cam_sensorsize",
                                                                                         "cam_intrinsic")})
                ctx = _RenderContext(m, mx, template, camera, width, height, self._render_features, self._warp_lock)
                self._render_contexts[key] = ctx
                if len(self._render_contexts) > MAX_RENDER_CONTEXTS:
                    self._render_contexts.popitem(last=False)
            return ctx

    def render(self, camera: str, width: int, height: int) -> np.ndarray:
        """(height, width, 3) uint8 RGB of `camera` now, drawn by `mjx.render` (module doc). ValueError
        (one line) for an unknown camera or a size outside 8..640 x 8..480."""
        if camera not in self.cameras:
            raise ValueError(f"camera={camera[:40]!r} is invalid; allowed: {', '.join(self.cameras)}")
        for v, hi, name in ((width, REALSENSE_SIZE[0], "width"), (height, REALSENSE_SIZE[1], "height")):
            if isinstance(v, bool) or not isinstance(v, int) or not 8 <= v <= hi:
                raise ValueError(f"{name}={show_value(v)} is invalid; allowed: an integer in [8, {hi}]")
        ctx = self._context(camera, width, height)
        tmpl, d = ctx.template, self.d
        with self.lock:  # a snapshot of what the renderer reads, in the template's shapes
            fields = {k: np.asarray(getattr(d, k), np.float32).reshape(np.shape(getattr(tmpl, k)))
                      for k in _RENDER_FIELDS}
            fields |= {k: np.asarray(getattr(d, k), np.float32).reshape(np.shape(getattr(tmpl._impl, k)))
                       for k in _RENDER_IMPL_FIELDS if hasattr(tmpl._impl, k)}
        return ctx(fields, self._warp_lock)

    def warm_cameras(self, sizes: tuple[tuple[int, int], ...] | None = None) -> None:
        """Build and compile the task's cameras at each (width, height) of `sizes` (default: the square
        `image_size`), so a first `/getimage` answers within a client's timeout."""
        for w, h in sizes or ((self.image_size, self.image_size),):
            for cam in self.task.cameras:
                self.render(cam, w, h)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the real-time physics thread (none in lockstep)."""
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:  # incl. a running compile: killing it at exit aborts the process
            if t.ident is not None:  # started
                t.join(timeout=30.0 if t.name == "warm" else 2.0)

    def warm_in_background(self) -> None:
        """Compile the task's other SERL parameter sets off the request path."""
        def work() -> None:
            for p in (controller_params("precision", self.task), ctl.ImpedanceParams()):
                if self._stop.is_set():
                    return
                with self.lock:
                    cs, target = self.cs, self.target
                z7 = np.zeros(7, np.float32)
                _control(p, cs, target[:3], target[3:], self.q_reset, z7, z7, self.dt, z7)  # gravity: zeros
        t = threading.Thread(target=work, name="warm", daemon=True)
        self._threads.append(t)
        t.start()

    # ------------------------------------------------------------------ state
    def state(self) -> dict[str, Any]:
        """SERL's `/getstate` reading (JSON-ready lists; base frame, quaternion xyzw as SERL's server)."""
        i = self.ids
        with self.lock:
            d = self.d
            q = d.qpos[i.arm_qpos].astype(np.float32)
            dq = d.qvel[i.arm_dof].astype(np.float32)
            tcp_pos = d.site_xpos[i.tcp_site].copy()
            tcp_rot = d.site_xmat[i.tcp_site].copy()
            fl_rot = d.site_xmat[i.flange_site].reshape(3, 3).astype(np.float32)
            fl_pos = d.site_xpos[i.flange_site].astype(np.float32)
            f_s = d.sensordata[i.force_adr : i.force_adr + 3].astype(np.float32)
            t_s = d.sensordata[i.torque_adr : i.torque_adr + 3].astype(np.float32)
            finger_sum = np.float32(d.qpos[i.finger_qpos].sum())
        jac, vel, force, torque, grip = self._readout(q, dq, fl_rot, fl_pos, tcp_rot.reshape(3, 3).astype(np.float32),
                                                      tcp_pos.astype(np.float32), f_s, t_s, finger_sum)
        # As the real servers: a Robotiq's gPO is an integer, the Franka hand's sum a float.
        grip = int(grip) if self.task.gripper == "robotiq" else float(grip)
        return {
            "pose": [float(x) for x in tcp_pos.astype(np.float32)] + quat_as_serl_server(tcp_rot).tolist(),
            "vel": np.asarray(vel).tolist(),
            "force": np.asarray(force).tolist(),
            "torque": np.asarray(torque).tolist(),
            "q": q.tolist(),
            "dq": dq.tolist(),
            "jacobian": np.asarray(jac).tolist(),
            "gripper_pos": grip,
        }

    def status(self) -> dict[str, Any]:
        """Controller mode and parameters (SERL names), target, gripper target, simulated time, cameras."""
        with self.lock:
            age = time.monotonic() - self.last_pose_t if self.last_pose_t else None
            return {
                "task": self.task.name,
                "mode": self.mode,
                "params": impedance_to_serl(self.params),
                "target": [float(x) for x in self.target],
                "last_pose_age_s": age,
                "finger_target": self.finger_target,
                "finger_min": self.finger_min,
                "sim_time_s": self.sim_steps * self.dt,
                "lag_resets": self.lag_resets,
                "cameras": list(self.cameras),
                "lockstep": self.lockstep,
            }

    # ------------------------------------------------------------------ commands
    def set_pose(self, arr: Any) -> None:
        """New equilibrium pose [x, y, z, qx, qy, qz, qw] (a JSON list), held until the next one; in
        lockstep, one policy period of physics runs before this returns."""
        if not isinstance(arr, list) or len(arr) != 7:
            raise BadRequest('body must be {"arr": [x, y, z, qx, qy, qz, qw]} (7 numbers)')
        v = np.array([finite_number(x, f"arr[{k}]") for k, x in enumerate(arr)])
        if np.any(v[:3] < WORKSPACE_LOW) or np.any(v[:3] > WORKSPACE_HIGH):
            raise BadRequest(f"position {np.round(v[:3], 4).tolist()} outside the workspace; allowed: "
                             f"{list(WORKSPACE_LOW)}..{list(WORKSPACE_HIGH)} m", 422)
        n = float(np.linalg.norm(v[3:]))
        if not 0.5 < n < 2.0:
            raise BadRequest(f"quaternion norm {n:.3g} is not ~1; allowed: 0.5 < norm < 2", 422)
        v[3:] /= n
        with self.lock:
            self.target = v.astype(np.float32)
            self.last_pose_t = time.monotonic()
            for _ in range(self.steps_per_pose if self.lockstep else 0):
                self._substep()

    def clear_error(self) -> None:
        """SERL's `/clearerr` (libfranka error recovery). The simulation has no reflex errors to clear."""

    def set_gripper(self, opening: float) -> None:
        """Per-finger opening target (m), clipped to [finger_min, FINGER_MAX] (a held tool stops the
        fingers at its grasp opening)."""
        with self.lock:
            self.finger_target = float(np.clip(opening, self.finger_min, fr3.FINGER_MAX))

    def update_params(self, body: Any) -> None:
        """Apply SERL `/update_param` names (a partial update, each value within the real controller's
        range, `robot.update_param.SERL_PARAM_RANGES`); compiles a new parameter set first."""
        if not isinstance(body, dict) or not body:
            raise BadRequest("body must be a non-empty JSON object of SERL controller parameters")
        with self.lock:
            base = self.params
        try:
            new = impedance_from_serl(body, base)
        except ValueError as e:
            raise BadRequest(str(e)) from None
        self._warm(new)  # compile outside the physics lock, then switch
        with self.lock:
            self.params = new

    def joint_reset(self, timeout: float = 10.0) -> None:
        """Move (kinematically, JOINT_RESET_S) to the task's reset joints; blocks until there.

        The controller restarts holding the pose reached; its parameters persist, as on SERL's stack
        (the relaunched controller's dynamic_reconfigure server reads them back from the ROS parameter
        server, which outlives it), and the gripper is not touched (franka_server.py `reset_joint`)."""
        with self.lock:
            q0 = self.d.qpos[self.ids.arm_qpos].copy()
            self._joint_path = (q0, self.q_reset.astype(np.float64), 0, int(JOINT_RESET_S / self.dt))
            self.mode = "joint"
            while self.lockstep and self._joint_path is not None:  # the whole move, in this request
                self._substep()
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.lock:
                if self._joint_path is None:
                    break
            time.sleep(0.01)
        with self.lock:
            if self._joint_path is not None:  # physics fell behind: finish the move at once
                self._joint_path = None
                self.d.qpos[self.ids.arm_qpos] = self.q_reset
                self.d.qvel[:] = 0.0
                mujoco.mj_forward(self.m, self.d)
            self._hold_here()
            self.mode = "impedance"

    def set_state(self, qpos: Any, qvel: Any, qacc_warmstart: Any = None) -> None:
        """Place the simulation at a physics state, e.g. an `envs` Env's (`pipeline_state.qpos` / `qvel` /
        `qacc_warmstart`; None: zeros, as a fresh MjData), held still under bias compensation as the env's
        reset holds it. The controller restarts there as SERL's `starting()` does (equilibrium = the measured
        pose, nullspace target = these joints; parameters and gripper target kept), in impedance mode.
        ValueError (one line) for a wrong size or a non-finite value."""
        m = self.m
        arrs = []
        for name, v, n in (("qpos", qpos, m.nq), ("qvel", qvel, m.nv), ("qacc_warmstart", qacc_warmstart, m.nv)):
            a = np.zeros(n) if v is None else np.asarray(v, np.float64).reshape(-1)
            if a.shape != (n,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{name} of shape {list(np.shape(v))} is invalid; allowed: {n} finite numbers")
            arrs.append(a)
        with self.lock:
            self._joint_path = None
            self._place(*arrs)
            self._hold_here()
            self.mode = "impedance"

    def set_impedance(self, on: bool) -> None:
        """SERL's `/startimp` (hold the measured pose) and `/stopimp` (gravity-compensated, damped)."""
        with self.lock:
            if on and self.mode != "impedance":
                self._hold_here()
            self.mode = "impedance" if on else "off"

"""The FR3 env: brax-style pure single-world `reset`/`step`, and `BatchedEnv` for N worlds.

Owns `EnvConfig` (frozen, validated), `Task` (the hooks a task in `envs/tasks/` overrides: scene,
reward, privileged info, object resets), the shared arm/controller/gripper machinery, and the
observation exactly as SERL's policy sees it (`state` (19,) + uint8 images).

Pure and jittable: `Env.reset`, `Env.step` (one world; physics through `mjx.step`, or MuJoCo C via a
host callback for `impl="c"`; `state` obs), and `Env.render_batch`, every world's cameras in one
`mjx.render` call (`envs/render.py`). `BatchedEnv.reset`/`BatchedEnv.step` are jitted: vmapped
physics, then the batched render, in one XLA program. brax's wrappers and trainers work on `Env`
(state observations, `obs["state"]`); `Env.step` keeps every `info`/`metrics` entry a wrapper adds and
leaves brax's `info["steps"]` to brax (its own count is `info["step_count"]`); a state at time 0 starts
the controller afresh, so brax's auto-reset, which restores only `pipeline_state` and `obs`, is exact.
Pixels come via `BatchedEnv`.

Reset-free episodes (the relocation): `Env.reset_keep_objects` resets the robot and keeps the objects
(`Task.carry_objects`), on the tray `Env.next_task_id` picks (`info["task_id"]`, the direction, flipped after
a success); `info["gripper_toggled"]` marks a step whose gripper command took effect (SERL's penalty).

Auto-reset is delayed by one step: the step that ends an episode returns its true final observation;
the next `BatchedEnv.step` resets that world instead of stepping it (one render per step, never
two) and marks the transition it returns with `info["reset_step"] = 1`; learners must skip those.

Importing this module registers `wait_for_device_work` with `atexit`, so a script that ends (normally
or by an exception) while a dispatched step is still running waits for it instead of hanging.
"""

from __future__ import annotations

import atexit
import copy
import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env as BraxEnv
from brax.envs.base import State
from mujoco import mjx

from symmgrid_mjx.envs import assets, host_physics, render, wrench
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import fr3, serl, update_param

IMPLS = ("warp", "jax", "c")
CAMERAS = ("wrist_1", "wrist_2", "front")
CONTROLLERS = ("compliance", "precision", "default")


def controller_params(name: str, task: serl.TaskParams) -> ctl.ImpedanceParams:
    """`EnvConfig.controller` `name`'s impedance parameters for `task`: "compliance" / "precision" are the
    task's own `/update_param` bodies (`TaskParams.compliance_param` / `precision_param`, as RealFrankaEnv
    sends them) over the controller's defaults, "default" the defaults (cfg/compliance_param.cfg). The
    names and ranges are the robot's (`robot.update_param`); ValueError (one line) for any it refuses."""
    if name not in CONTROLLERS:
        raise _invalid("controller", name, ", ".join(CONTROLLERS))
    body = {"compliance": task.compliance_param, "precision": task.precision_param, "default": ()}[name]
    try:
        return update_param.impedance_from_serl(dict(body), ctl.ImpedanceParams())
    except ValueError as e:
        raise ValueError(f"{task.name} {name}_param: {e}") from None


def wait_for_device_work() -> None:
    """Block until every live JAX array is computed (errors ignored).

    Registered with `atexit` when `symmgrid_mjx.envs` is imported. Python runs atexit hooks in reverse
    order of registration, so this runs before JAX's own `clean_up` (registered when jax is imported),
    which destroys the CPU client and joins its worker threads: one still waiting on a dispatched
    MJX-Warp step would otherwise never finish, and the process would not exit.
    """
    try:
        from jax._src import xla_bridge

        if not xla_bridge.backends_are_initialized():  # nothing ran: do not start a backend at exit
            return
        arrays = jax.live_arrays()
    except Exception:  # noqa: BLE001 - never turn an exit into a failure
        return
    for a in arrays:
        try:
            a.block_until_ready()
        except Exception:  # noqa: BLE001 - deleted or failed arrays: nothing to wait for
            pass


atexit.register(wait_for_device_work)


def _mute_solver_limit_prints(mx: Any) -> Any:
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    opt = mx.opt._impl
    mask = int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    return mx.replace(opt=mx.opt.replace(_impl=opt.replace(warn_overflow=int(opt.warn_overflow) & ~mask)))


def _invalid(name: str, value: Any, allowed: str) -> ValueError:
    return ValueError(f"{name}={value!r} is invalid; allowed: {allowed}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Simulation settings. `cameras=None` renders the task's SERL cameras; `()` is state only."""

    task: str = "peg_insert"
    image_size: int = 128
    cameras: tuple[str, ...] | None = None
    # Physics: "warp" (MJX-Warp, the default; GPU or CPU), "jax" (MJX-JAX, state only), or "c" (MuJoCo C on
    # the host through one callback per substep, `envs/host_physics.py`; cameras still render with
    # Warp). "c" is for CPU hosts, where MJX-Warp pays Python kernel launches on every substep.
    impl: str = "warp"
    physics_dt: float = 0.005
    substeps: int = 20
    controller: str = "compliance"
    max_contacts_per_world: int = 24
    max_constraints_per_world: int = 128
    randomize_reset: bool = True
    # MJWarp prints one line per world and substep when the solver or its line search hits its iteration
    # limit (iterations=20, ls_iterations=10 here; accuracy checked by benchmarks/physics_stability.py).
    # At thousands of worlds that floods the log, so those two prints are off unless this is True.
    # Buffer overflows (contacts, constraints) always print.
    warn_solver_limits: bool = False

    def __post_init__(self) -> None:
        serl.get_task_params(self.task)  # unknown task: one-line error naming the allowed ones
        if not isinstance(self.image_size, int) or not 8 <= self.image_size <= 1024:
            raise _invalid("image_size", self.image_size, "an integer in [8, 1024]")
        if self.impl not in IMPLS:
            raise _invalid("impl", self.impl, ", ".join(IMPLS))
        if not (isinstance(self.physics_dt, float) and 0.0 < self.physics_dt <= 0.02):
            raise _invalid("physics_dt", self.physics_dt, "a float in (0, 0.02] s")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise _invalid("substeps", self.substeps, "a positive integer")
        if abs(self.physics_dt * self.substeps - 1.0 / serl.CONTROL_HZ) > 1e-9:
            raise ValueError(
                f"physics_dt * substeps = {self.physics_dt * self.substeps:g} s; allowed: exactly the "
                f"{1 / serl.CONTROL_HZ:g} s policy period (10 Hz)"
            )
        if self.controller not in CONTROLLERS:
            raise _invalid("controller", self.controller, ", ".join(CONTROLLERS))
        for name in ("max_contacts_per_world", "max_constraints_per_world"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise _invalid(name, v, "a positive integer")
        for name in ("randomize_reset", "warn_solver_limits"):
            if not isinstance(getattr(self, name), bool):
                raise _invalid(name, getattr(self, name), "True, False")
        if self.cameras is not None and not isinstance(self.cameras, tuple):
            raise _invalid("cameras", self.cameras, f"None or a tuple of {', '.join(CAMERAS)}")
        for c in self.cameras or ():
            if c not in CAMERAS:
                raise ValueError(f"camera {c!r} is invalid; allowed: {', '.join(CAMERAS)}")
        if self.impl == "jax" and self.cameras != ():
            raise ValueError("impl='jax' cannot render cameras (mjx.render is Warp only); allowed: cameras=()")

    @property
    def params(self) -> serl.TaskParams:
        return serl.get_task_params(self.task)

    @property
    def camera_names(self) -> tuple[str, ...]:
        return self.params.cameras if self.cameras is None else tuple(self.cameras)


class Task:
    """What a task adds to the shared FR3 env. Subclasses override the hooks; all are pure."""

    scene: str = ""
    tool: str | None = None
    # Reset-free (SERL's bin relocation): an ended episode's world restarts with the objects where they are
    # (`carry_objects`), on `Env.next_task_id`'s tray; one policy per tray (`num_policies`) learns its direction.
    reset_free: bool = False
    # Per-step indicators in {0, 1} (`peaks`) that move before the sparse success does; evaluation records each
    # one's maximum over the episode (`eval_<name>`: the share of episodes that reached it).
    PEAK_METRICS: tuple[str, ...] = ()
    # Whether the success has an orientation condition (`goal_angle` says how far off it ended); without one the
    # angle metric is still recorded (0) but eval's log line and learning_curve.png leave it out.
    GOAL_ANGLE: bool = True
    # Privileged points (keys of `privileged`, base-frame xyz) a pretrained camera encoder learns to locate, in the
    # base frame and relative to the TCP (`training.encoder`); with none it learns the TCP's position alone.
    ENCODER_POINTS: tuple[str, ...] = ()

    def __init__(self, m: mujoco.MjModel, params: serl.TaskParams) -> None:
        self.params = params
        robot = [m.joint(n) for n in (*fr3.ARM_JOINTS, "fr3_finger_joint1", "fr3_finger_joint2")]
        self.robot_qpos = np.array([int(j.qposadr[0]) for j in robot])
        self.robot_dof = np.array([int(j.dofadr[0]) for j in robot])

    def reset_objects(self, rng: jax.Array, qpos: jnp.ndarray) -> jnp.ndarray:
        return qpos

    def carry_objects(self, rng: jax.Array, qpos: jnp.ndarray, qvel: jnp.ndarray,
                      d: mjx.Data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """A reset-free start (`Env.reset_keep_objects`): the reset's `qpos`/`qvel` (robot at its reset pose,
        objects placed) with the objects taken from `d` instead; default: every non-robot entry of `d`."""
        keep_q = np.setdiff1d(np.arange(qpos.shape[0]), self.robot_qpos)
        keep_v = np.setdiff1d(np.arange(qvel.shape[0]), self.robot_dof)
        return qpos.at[keep_q].set(d.qpos[keep_q]), qvel.at[keep_v].set(d.qvel[keep_v])

    def finger_opening(self) -> float:
        """Per-finger opening (m) at reset."""
        return fr3.FINGER_MAX

    def reward(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> dict[str, jnp.ndarray]:
        """Reward terms; `success` in {0, 1} is required, the reward is the sum of the terms."""
        raise NotImplementedError

    def privileged(self, d: mjx.Data) -> dict[str, jnp.ndarray]:
        return {}

    def goal_distance(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> jnp.ndarray:
        """() m: how far the TCP is from where success needs it (default: SERL's target position), a
        progress measure that moves before the sparse success does (the env's `goal_distance` metric)."""
        return jnp.linalg.norm(tcp_pose7[:3] - jnp.asarray(self.params.target_pose[:3], jnp.float32))

    def peaks(self, d: mjx.Data, info: dict[str, Any]) -> dict[str, jnp.ndarray]:
        """{name: () float32 in {0, 1}} for each name of `PEAK_METRICS` (the env's metrics of the same names)."""
        return {}

    def goal_angle(self, d: mjx.Data, tcp_pose7: jnp.ndarray, info: dict[str, Any]) -> jnp.ndarray:
        """() rad: the largest of the three angle errors SERL's pose reward thresholds at 0.2 rad
        (|euler| against the target's; the env's `goal_angle` metric). With `goal_distance` it says which
        condition an episode that ends near the goal but without success missed."""
        return jnp.max(serl.pose_error(tcp_pose7, self.params)[3:])


class Env(BraxEnv):
    """A single FR3 world with SERL's observation/action interface (see module docstring)."""

    def __init__(
        self,
        config: EnvConfig,
        task_cls: type[Task],
        num_worlds: int = 1,
        render_devices: list[str] | None = None,
        params: serl.TaskParams | None = None,
    ) -> None:
        """`num_worlds` worlds (per device); `render_devices` (Warp names, e.g. ["cuda:0", "cuda:1"]) makes
        one render context per device for a world batch sharded over devices. Under MJX-Warp the worlds
        share one contact buffer sized for `num_worlds`: vmapping the env over N worlds yourself (brax's
        wrappers), pass `num_worlds=N`. `params` replaces the task's SERL parameters (same task name; e.g.
        another `gripper`)."""
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise _invalid("num_worlds", num_worlds, "a positive integer")
        if params is not None and params.name != config.task:
            raise _invalid("params.name", params.name, f"the config's task {config.task!r}")
        self.config = config
        self.params = config.params if params is None else params
        self.num_worlds = num_worlds
        m = assets.compile_scene(task_cls.scene, task_cls.tool)
        names = [m.camera(i).name for i in range(m.ncam)]
        for c in config.camera_names:
            if c not in names:
                raise ValueError(f"camera {c!r} is invalid for {config.task}; allowed: {', '.join(names)}")
        m.opt.timestep = config.physics_dt
        self.mj_model = m
        self.task = task_cls(m, self.params)
        self.ids = assets.ModelIds.from_model(m)
        self.impedance = controller_params(config.controller, self.params)  # the task's own SERL parameter set
        # "c" keeps Warp's Data layout where cameras render (mjx.render reads it); state only, it uses MJX-JAX's,
        # a plain per-world pytree (Warp's shares contact buffers across worlds, which brax's pmap rejects).
        mjx_impl = config.impl if config.impl != "c" else ("warp" if config.camera_names else "jax")

        def put(mm: mujoco.MjModel) -> Any:
            # On this process's first device (MJX's default is the first global one, another host's under
            # jax.distributed).
            mx = mjx.put_model(mm, impl=mjx_impl, device=jax.local_devices()[0])
            return _mute_solver_limit_prints(mx) if mjx_impl == "warp" and not config.warn_solver_limits else mx

        self.mx = put(m)
        # Sensors (the flange F/T) feed nothing back into the dynamics and the observation reads them after
        # the last substep only, so every other substep runs this copy with sensors disabled.
        m_substep = copy.deepcopy(m)
        m_substep.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
        self.mx_substep = put(m_substep)
        # The physics of every substep but the last, and of the last: MJX's, or MuJoCo C's for "c".
        self._physics_substep = host_physics.physics_fns(config.impl, self.mx_substep, m_substep)
        self._physics_last = host_physics.physics_fns(config.impl, self.mx, m)
        kw: dict[str, Any] = {}
        if mjx_impl == "warp":
            kw = dict(
                naconmax=num_worlds * config.max_contacts_per_world,
                njmax=config.max_constraints_per_world,
            )
        self._data0 = mjx.make_data(m, impl=mjx_impl, device=jax.local_devices()[0], **kw)
        self.cameras = config.camera_names
        # Nominal reset joint configuration (host, once): IK seed and nullspace target, at the orientation
        # SERL's reset commands (`serl.serl_reset_pose6`: euler_2_quat's ry flip), as `_sample_reset_pose6`.
        p = self.params
        reset6 = serl.serl_reset_pose6(jnp.asarray(p.reset_pose, jnp.float32))
        self._reset_pose7 = np.asarray(serl.pose6_to_pose7(reset6))
        self.q_reset = fr3.ik_pose7(self._reset_pose7)
        self.renderer: render.Cameras | None = None  # None: state only
        if self.cameras:
            self.renderer = render.Cameras(m, self.mx, self.cameras, config.image_size, num_worlds,
                                           self.nominal_reset_data(), render_devices)

    # ---------------------------------------------------------------- brax Env properties
    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        out = {"state": (serl.STATE_DIM,)}
        for c in self.cameras:
            out[c] = (self.config.image_size, self.config.image_size, 3)
        return out

    @property
    def action_size(self) -> int:
        return self.params.action_dim

    @property
    def num_policies(self) -> int:
        """Policies a learner trains here: one per tray (direction) of a reset-free task, else 1."""
        return max(self.params.num_trays, 1) if self.task.reset_free else 1

    @property
    def backend(self) -> str:
        return "mujoco-c" if self.config.impl == "c" else f"mjx-{self.config.impl}"

    @property
    def dt(self) -> float:
        return self.config.physics_dt * self.config.substeps

    @property
    def culled_geoms(self) -> np.ndarray:
        """Geom ids the cameras' culled render context leaves out (`envs/render.py`); empty without cameras."""
        return np.zeros(0, np.int32) if self.renderer is None else self.renderer.culled_geoms

    @property
    def render_features(self) -> dict[str, bool]:
        """The render kernel's compile-time switches (`render.render_features`); {} without cameras."""
        return {} if self.renderer is None else self.renderer.features

    # ---------------------------------------------------------------- physics pieces
    def _arm(self, d: mjx.Data) -> tuple[jnp.ndarray, jnp.ndarray]:
        return d.qpos[self.ids.arm_qpos], d.qvel[self.ids.arm_dof]

    def tcp_pose7(self, d: mjx.Data) -> jnp.ndarray:
        """TCP pose [xyz, xyzw] in the base frame, from the simulated site."""
        rot = d.site_xmat[self.ids.tcp_site].reshape(3, 3)
        return jnp.concatenate([d.site_xpos[self.ids.tcp_site], serl.mat_to_quat_xyzw(rot)])

    def _sample_reset_pose6(self, rng: jax.Array, tray: jax.Array | None = None) -> tuple[jnp.ndarray, jnp.ndarray]:
        """The reset goal as the robot gets it (RealFrankaEnv.reset draws the same): SERL's goal
        (`serl.reset_pose6`: tray `tray`, else `params.task_id`, a random one when None; xy +-random_xy and the
        target's Euler angles with rz +-random_rz when randomised) with the Euler angles of the orientation SERL's
        `euler_2_quat` commands (`serl.serl_reset_pose6`: ry's sign flipped), so `pose6_to_pose7` of it is
        the rotation of `serl.serl_reset_pose7`. And () int32 the tray (0 for a task without trays)."""
        p = self.params
        k1, k2, k3 = jax.random.split(rng, 3)
        randomize = self.config.randomize_reset
        if tray is None:
            random_tray = p.task_id is None and randomize and p.num_trays
            tray = jax.random.randint(k3, (), 0, p.num_trays) if random_tray else jnp.asarray(p.task_id or 0)
        tray = jnp.asarray(tray, jnp.int32)
        if not (randomize and p.random_reset):
            return serl.serl_reset_pose6(serl.reset_pose6(p, tray)), tray
        dxy = jax.random.uniform(k1, (2,), minval=-p.random_xy, maxval=p.random_xy)
        drz = jax.random.uniform(k2, (), minval=-p.random_rz, maxval=p.random_rz)
        return serl.serl_reset_pose6(serl.reset_pose6(p, tray, dxy, drz)), tray

    def nominal_reset_data(self) -> mujoco.MjData:
        """Host MjData at the nominal reset: the arm at `q_reset`, fingers and objects as a reset sets them."""
        d = mujoco.MjData(self.mj_model)
        d.qpos[:] = np.asarray(self._reset_qpos(jnp.asarray(self.q_reset), jax.random.PRNGKey(0)))
        mujoco.mj_forward(self.mj_model, d)
        return d

    def _reset_qpos(self, q: jnp.ndarray, rng: jax.Array) -> jnp.ndarray:
        """qpos of a reset: the arm at `q`, the fingers at the task's opening, the objects placed by `rng`."""
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32).at[self.ids.arm_qpos].set(q)
        qpos = qpos.at[self.ids.finger_qpos].set(self.task.finger_opening())
        return self.task.reset_objects(rng, qpos)

    def physics_reset(self, rng: jax.Array, tray: jax.Array | None = None,
                      keep: mjx.Data | None = None) -> tuple[mjx.Data, dict[str, Any]]:
        """Pure, one world: the reset physics state and the info entries the physics carries (no
        observation): a TCP pose drawn by `rng` (on tray `tray`, default as `_sample_reset_pose6` draws it),
        reached by IK, held still under bias compensation. `keep`: a reset-free start, the objects as the task
        carries them over from this state (`Task.carry_objects`) instead of placed afresh."""
        k_pose, k_obj = jax.random.split(rng)
        pose6, tray = self._sample_reset_pose6(k_pose, tray)
        pose7 = serl.pose6_to_pose7(pose6)
        q = fr3.ik(pose7[:3], serl.quat_xyzw_to_mat(pose7[3:]), jnp.asarray(self.q_reset), iters=15)
        qpos = self._reset_qpos(q, k_obj)
        ctrl = jnp.zeros(self.mj_model.nu, jnp.float32).at[self.ids.gripper_actuator].set(
            self.task.finger_opening()
        )
        qvel = jnp.zeros_like(self._data0.qvel)
        if keep is not None:
            qpos, qvel = self.task.carry_objects(k_obj, qpos, qvel, keep)
        d = self._data0.replace(qpos=qpos, qvel=qvel, ctrl=ctrl)
        d = self._physics_substep.forward(d)  # for qfrc_bias only
        # Hold still under bias compensation, so the reset wrench reads ~0 as on the robot.
        d = self._physics_last.forward(d.replace(ctrl=ctrl.at[:7].set(d.qfrc_bias[self.ids.arm_dof])))
        tcp = self.tcp_pose7(d)
        info = {
            "reset_pose": tcp,  # RelativeFrame origin: the pose measured at reset
            # Started here: equilibrium = this pose, nullspace target = these joints (SERL's starting()).
            "controller": ctl.init_state(tcp[:3], tcp[3:], self._arm(d)[0], self.impedance),
            "step_count": jnp.zeros((), jnp.int32),  # policy steps since the reset ("steps" is brax's)
            "gripper_cmd": jnp.ones((), jnp.float32) * self.task.finger_opening(),
            "reset_step": jnp.ones((), jnp.float32),
            "truncation": jnp.zeros((), jnp.float32),
            "gripper_toggled": jnp.zeros((), jnp.float32),  # 1: this step's gripper command took effect
        }
        if self.params.num_trays:
            info["task_id"] = tray  # the tray reset on: SERL's task_id (the relocation's direction)
        return d, info

    def physics_step(self, d: mjx.Data, info: dict[str, Any], action: jnp.ndarray) -> tuple[mjx.Data, dict]:
        """Pure, one world: one policy step's substeps (the controller on each), no observation. Returns
        the new state and `info` with the physics' entries updated and every other entry kept."""
        p = self.params
        action = jnp.clip(jnp.nan_to_num(action), -1.0, 1.0)
        tcp = self.tcp_pose7(d)
        # A state at time 0 comes straight from a reset: start the controller, gripper and step count as a
        # reset does, also where a wrapper restored the reset state but not the info (brax's AutoResetWrapper).
        fresh = d.time == 0
        cs_start = ctl.init_state(tcp[:3], tcp[3:], self._arm(d)[0], self.impedance)
        cs0 = jax.tree.map(lambda a, b: jnp.where(fresh, a, b), cs_start, info["controller"])
        cs0 = ctl.new_pose(cs0)  # each policy step publishes a new equilibrium pose: SERL zeroes the error sum
        grip0 = jnp.where(fresh, jnp.asarray(self.task.finger_opening(), jnp.float32), info["gripper_cmd"])
        target = serl.commanded_pose(action, tcp, p)
        grip = serl.gripper_command(action, p)
        opening = jnp.where(grip < 0, 0.0, jnp.where(grip > 0, fr3.FINGER_MAX, grip0))
        dt = self.config.physics_dt
        gi = self.ids.gripper_actuator
        m = self.mj_model
        jnt = m.dof_jntid[self.ids.arm_dof]
        body = m.jnt_bodyid[jnt]
        jnt_axis, jnt_pos = jnp.asarray(m.jnt_axis[jnt], jnp.float32), jnp.asarray(m.jnt_pos[jnt], jnp.float32)
        sub_mass, g_vec = jnp.asarray(m.body_subtreemass[body], jnp.float32), jnp.asarray(m.opt.gravity, jnp.float32)

        def gravity(d):
            # qfrc_bias's gravity part (the robot compensates it; the controller adds the rest, Coriolis), from
            # the same forward pass as qfrc_bias: joint axes and anchors from their bodies' frames.
            xmat = d.xmat[body].reshape(-1, 3, 3)
            axis = (xmat * jnt_axis[:, None, :]).sum(-1)
            anchor = d.xpos[body] + (xmat * jnt_pos[:, None, :]).sum(-1)
            return ctl.subtree_gravity(axis, anchor, d.subtree_com[body], sub_mass, g_vec)

        def substep(step, carry):
            d, cs = carry
            q, dq = self._arm(d)
            tau, cs = ctl.control(
                self.impedance, cs, target[:3], target[3:], q, dq, d.qfrc_bias[self.ids.arm_dof], dt, gravity(d)
            )
            ctrl = d.ctrl.at[:7].set(tau).at[gi].set(opening)
            return step(d.replace(ctrl=ctrl)), cs

        carry = (d, cs0)
        if self.config.substeps > 1:
            carry, _ = jax.lax.scan(
                lambda c, _: (substep(self._physics_substep.step, c), None), carry, None,
                length=self.config.substeps - 1,
            )
        d, cs = substep(self._physics_last.step, carry)  # the last substep computes the sensors the observation reads
        count = jnp.where(fresh, 0, info["step_count"]) + 1
        info = dict(info, controller=cs, gripper_cmd=opening, step_count=count,
                    gripper_toggled=(opening != grip0).astype(jnp.float32))  # SERL's `gripper_action_effective`
        info["reset_step"] = jnp.zeros((), jnp.float32)
        return d, info

    def _wrench(self, d: mjx.Data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """SERL's `force`/`torque` (`K_F_ext_hat_K`: TCP frame, about the TCP; `wrench.external_wrench`)."""
        i = self.ids
        return wrench.external_wrench(
            d.sensordata[i.force_adr : i.force_adr + 3], d.sensordata[i.torque_adr : i.torque_adr + 3],
            d.site_xmat[i.flange_site].reshape(3, 3), d.site_xpos[i.flange_site],
            d.site_xmat[i.tcp_site].reshape(3, 3), d.site_xpos[i.tcp_site],
            i.hand_subtree_mass, i.hand_subtree_com_local, self.mj_model.opt.gravity,
        )

    def _gripper_reading(self, d: mjx.Data) -> jnp.ndarray:
        """`gripper_pose` in the units of the task's gripper (`serl.gripper_reading`)."""
        return serl.gripper_reading(d.qpos[self.ids.finger_qpos].sum(), self.params.gripper, 2 * fr3.FINGER_MAX)

    def _tcp_vel(self, d: mjx.Data) -> jnp.ndarray:
        q, dq = self._arm(d)
        return fr3.tcp_jacobian(q) @ dq

    def render_batch(self, d: mjx.Data) -> tuple[mjx.Data, dict[str, jnp.ndarray]]:
        """All worlds' cameras in one `mjx.render` call: {camera: (N, H, W, 3) uint8}.

        `d` carries a leading world axis of exactly `num_worlds` (the render context's size; call it
        outside any further vmap: batch more worlds instead).
        """
        d, images, _ = self.render_batch_culled(d)
        return d, images

    def render_batch_culled(self, d: mjx.Data) -> tuple[mjx.Data, dict[str, jnp.ndarray], jnp.ndarray]:
        """`render_batch`, plus () bool: whether the culled BVH drew it (`render.Cameras.render`)."""
        if self.renderer is None:
            return d, {}, jnp.zeros((), bool)
        return self.renderer.render(d)

    def _observe(self, d: mjx.Data, info: dict[str, Any]) -> tuple[mjx.Data, dict, jnp.ndarray, jnp.ndarray, dict]:
        p = self.params
        tcp = self.tcp_pose7(d)
        force, torque = self._wrench(d)
        state = serl.flat_state(tcp, self._tcp_vel(d), force, torque, self._gripper_reading(d), info["reset_pose"])
        obs = {"state": state}
        terms = self.task.reward(d, tcp, info)
        success = terms["success"]
        reward = sum(terms.values())
        fresh = info["reset_step"] > 0
        truncated = (info["step_count"] >= p.max_episode_steps) & (success < 1)
        done = jnp.where(fresh, 0.0, jnp.maximum(success, truncated.astype(jnp.float32)))
        reward = jnp.where(fresh, 0.0, reward)
        info = dict(info, truncation=jnp.where(fresh, 0.0, truncated.astype(jnp.float32)))
        info["tcp_pose"] = tcp
        info.update(self.task.privileged(d))
        metrics = {"success": jnp.where(fresh, 0.0, success),
                   "goal_distance": self.task.goal_distance(d, tcp, info).astype(jnp.float32),
                   "goal_angle": self.task.goal_angle(d, tcp, info).astype(jnp.float32),
                   **{k: v.astype(jnp.float32) for k, v in self.task.peaks(d, info).items()}}
        return d, obs, reward, done, dict(info, metrics=metrics)

    def _state(self, d: mjx.Data, info: dict[str, Any], metrics: dict[str, Any] | None = None) -> State:
        """The observed State; `metrics` entries this env does not compute (a wrapper's) are kept."""
        d, obs, reward, done, info = self._observe(d, info)
        metrics = {**(metrics or {}), **info.pop("metrics")}
        return State(pipeline_state=d, obs=obs, reward=reward, done=done, metrics=metrics, info=info)

    # ---------------------------------------------------------------- brax Env API
    # Robot math runs at full float32: GPUs would otherwise take TF32 for f32 matmuls (mm-level FK error).
    def reset(self, rng: jax.Array, tray: jax.Array | None = None) -> State:
        """A fresh episode; `tray` (a task with trays) sets `info["task_id"]` instead of the task's own."""
        with jax.default_matmul_precision("float32"):
            d, info = self.physics_reset(rng, tray)
            return self._state(d, info)

    def next_task_id(self, state: State) -> jnp.ndarray:
        """() int32: the tray (`task_id`) the episode after `state`'s starts on, as SERL's reset-free loop
        picks it (SERL's async_drq_randomized.py:265-272: the next task after a success, else the same): the
        next tray if `state` ended by the reward's success (done, not truncated: the privileged success, or
        `BatchedEnv`'s image reward), else the same. 0 for a task without trays."""
        if not self.params.num_trays:
            return jnp.zeros((), jnp.int32)
        won = ((state.done > 0) & (state.info["truncation"] == 0)).astype(jnp.int32)
        return (state.info["task_id"] + won) % self.params.num_trays

    def reset_keep_objects(self, rng: jax.Array, state: State) -> State:
        """Pure, one world: a reset-free episode start after `state` (SERL's bin relocation): the robot
        resets as `reset` does, on tray `next_task_id(state)`, and the objects stay as they are in `state`
        (`Task.carry_objects`: position and velocity; no teleport). Info and metrics are a reset's."""
        with jax.default_matmul_precision("float32"):
            d, info = self.physics_reset(rng, self.next_task_id(state), keep=state.pipeline_state)
            return self._state(d, info)

    def step(self, state: State, action: jax.Array) -> State:
        """One policy step; `state.info`/`state.metrics` entries a wrapper added pass through unchanged."""
        with jax.default_matmul_precision("float32"):
            d, info = self.physics_step(state.pipeline_state, state.info, action)
            return self._state(d, info, state.metrics)

    def step_or_reset(self, state: State, action: jax.Array, rng: jax.Array) -> State:
        """Steps the world, or resets it if its previous step ended an episode (one render): a reset-free
        task (`Task.reset_free`) as `reset_keep_objects` (the objects stay, the direction flips after a
        success), any other as `reset`."""
        with jax.default_matmul_precision("float32"):
            d1, i1 = self.physics_step(state.pipeline_state, state.info, action)
            if self.task.reset_free:
                d0, i0 = self.physics_reset(rng, self.next_task_id(state), keep=state.pipeline_state)
            else:
                d0, i0 = self.physics_reset(rng)
            redo = state.done > 0
            d = d1.where(redo, d0)  # mjx's merge: contact buffers are shared across worlds under Warp
            info = dict(i1)
            info.update(jax.tree.map(lambda a, b: jnp.where(redo, a, b), i0, {k: i1[k] for k in i0}))
            return self._state(d, info, state.metrics)


RewardFn = Callable[[dict[str, jax.Array]], jax.Array]  # {camera: (N, H, W, 3) uint8} -> (N,) success in {0, 1}


class BatchedEnv:
    """N worlds in lockstep with delayed auto-reset; `reset`/`step` are jitted, donated, pure.

    `reward_fn` (e.g. a learned image classifier, `symmgrid_mjx.reward.classifier_success`) replaces the
    task's privileged success in the reward and the termination, as SERL's classifier wrapper does on the
    robot: it sees each world's rendered images after the step, inside the same jitted program. The
    privileged success stays in `metrics["success"]`, so evaluation and logs can tell a reward hack."""

    def __init__(self, env: Env, reward_fn: RewardFn | None = None) -> None:
        if reward_fn is not None and not env.cameras:
            raise ValueError("reward_fn (an image reward) is invalid for an env without cameras; allowed: cameras "
                             "the classifier reads")
        self.env = env
        self.reward_fn = reward_fn
        self.num_worlds = env.num_worlds
        self.trace_count = 0
        self.reset = jax.jit(self._reset)
        self.step = jax.jit(self._step, donate_argnums=(0,))

    def _with_images(self, state: State) -> State:
        d, images, culled = self.env.render_batch_culled(state.pipeline_state)
        metrics = {**state.metrics, "render_culled": jnp.broadcast_to(culled.astype(jnp.float32), state.reward.shape)}
        state = state.replace(pipeline_state=d, obs={**state.obs, **images}, metrics=metrics)
        return state if self.reward_fn is None else self._image_reward(state, images)

    def _image_reward(self, state: State, images: dict[str, jax.Array]) -> State:
        """The reward's success term and the termination from `reward_fn(images)` instead of the privileged
        success (the task's other reward terms are kept); the time limit truncates as before."""
        hit = self.reward_fn(images).astype(jnp.float32)
        fresh = state.info["reset_step"] > 0
        timeout = state.info["step_count"] >= self.env.params.max_episode_steps
        truncated = jnp.where(fresh, 0.0, (timeout & (hit < 1)).astype(jnp.float32))
        reward = jnp.where(fresh, 0.0, state.reward - state.metrics["success"] + hit)
        done = jnp.where(fresh, 0.0, jnp.maximum(hit, truncated))
        return state.replace(reward=reward, done=done, info={**state.info, "truncation": truncated})

    def reset_worlds(self, keys: jax.Array, trays: jax.Array | None = None) -> State:
        """Pure: reset every world with its own key (num_worlds keys); `trays` (num_worlds,) each world's
        `task_id` (a task with trays; default the task's)."""
        if trays is None:
            return self._with_images(jax.vmap(self.env.reset)(keys))
        return self._with_images(jax.vmap(self.env.reset)(keys, trays))

    def step_worlds(self, state: State, action: jax.Array, keys: jax.Array) -> State:
        """Pure: step (or reset, if its episode ended) every world with its own key."""
        state = state.replace(obs={"state": state.obs["state"]})
        return self._with_images(jax.vmap(self.env.step_or_reset)(state, action, keys))

    def _reset(self, rng: jax.Array) -> State:
        self.trace_count += 1
        return self.reset_worlds(jax.random.split(rng, self.num_worlds))

    def _step(self, state: State, action: jax.Array, rng: jax.Array) -> State:
        self.trace_count += 1  # Python side effect: runs once per trace, so tests can count them
        return self.step_worlds(state, action, jax.random.split(rng, self.num_worlds))

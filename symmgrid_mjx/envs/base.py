"""The FR3 env: brax-style pure single-world `reset`/`step`, and `BatchedEnv` for N worlds.

Owns: `EnvConfig` (frozen, validated), the shared arm/controller/camera/gripper machinery every task
uses, and the observation exactly as SERL's policy sees it (`state` (19,) + uint8 images). A task
(`envs/tasks/`) adds its scene, reward, privileged info and object resets.

Pure and jittable: `Env.reset`, `Env.step` (single world, physics through `mjx.step`, or MuJoCo C via a
host callback for `impl="c"`, `state` obs);
`Env.render_batch` renders every world's cameras in one `mjx.render` call (the render context is
built for exactly `num_worlds` worlds; shading terms that cannot change a pixel of the scene are
compiled out, see `render_features`; geoms no camera ray can reach leave the BVH while a per-world
guard proves it, see `envs/culling.py` and `EnvConfig.cull_hidden_geoms`). `BatchedEnv.reset` and
`BatchedEnv.step` are jitted: vmapped physics, then the batched render, in one XLA program. Model ids
are cached as NumPy in the constructor. brax's own wrappers work on `Env` (state observations); pixels
come via `BatchedEnv`.

Auto-reset is delayed by one step: the step that ends an episode returns its true final observation;
the next `BatchedEnv.step` resets that world instead of stepping it (one render per step, never
two) and marks the transition it returns with `info["reset_step"] = 1`; learners must skip those.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env as BraxEnv
from brax.envs.base import State
from mujoco import mjx

from symmgrid_mjx.envs import assets, culling, host_physics
from symmgrid_mjx.robot import controller as ctl
from symmgrid_mjx.robot import fr3, serl

IMPLS = ("warp", "jax", "c")
GRAPH_MODES = ("auto", "warp", "warp_staged", "warp_staged_ex", "jax", "none")
CUDA_GRAPH_MODES = ("warp", "warp_staged", "warp_staged_ex")  # Warp captures a CUDA graph: GPU only
# Info entries carried from step to step; the others are recomputed by `_observe`.
_PHYSICS_INFO = ("reset_pose", "controller", "steps", "gripper_cmd", "reset_step", "truncation")
CONTROLLERS = {"compliance": ctl.COMPLIANCE, "precision": ctl.PRECISION, "default": ctl.ImpedanceParams()}


def check_graph_mode(mode: str, on_this_host: bool = True, sharded: bool = False) -> None:
    """One-line ValueError unless `mode` is a graph mode (with `on_this_host`, usable here; with `sharded`,
    usable with the env sharded over several GPUs)."""
    if mode not in GRAPH_MODES:
        raise ValueError(f"graph_mode={mode!r} is invalid; allowed: {', '.join(GRAPH_MODES)}")
    if sharded and mode == "warp_staged":
        raise ValueError("graph_mode='warp_staged' fails when sharded over GPUs (google-deepmind/mujoco#3191); "
                         "allowed with num_devices > 1: auto, warp, warp_staged_ex, jax, none")
    if on_this_host and mode in CUDA_GRAPH_MODES and jax.default_backend() != "gpu":
        raise ValueError(f"graph_mode={mode!r} needs a CUDA device (JAX's backend here is "
                         f"{jax.default_backend()!r}); allowed here: auto, jax, none")


def _graph_mode_kw(config: EnvConfig) -> dict[str, Any]:
    """`mjx.put_model`'s graph_mode for `config.graph_mode` ({} = MJX's default; Warp models only: "warp",
    and "c", whose Warp model renders)."""
    if config.impl == "jax" or config.graph_mode == "auto":
        return {}
    check_graph_mode(config.graph_mode)
    import warp as wp

    return {"graph_mode": getattr(wp.JaxCallableGraphMode, config.graph_mode.upper())}


def _mute_solver_limit_prints(mx: Any) -> Any:
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    opt = mx.opt._impl
    mask = int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    return mx.replace(opt=mx.opt.replace(_impl=opt.replace(warn_overflow=int(opt.warn_overflow) & ~mask)))


RENDER_GEOM_GROUPS = (0, 1, 2)  # the geom groups the cameras render (MuJoCo's visible default)
CULLED_GROUP = 5  # culled geoms move here in the culled render context's model copy
CAMERA_CLEARANCE_M = 0.01  # backface culling is compiled out only if every camera is this far outside every geom


def camera_clearance(m: mujoco.MjModel, d: mujoco.MjData) -> float:
    """Smallest signed distance (m) from any camera to any geom surface at `d`'s pose (negative: inside).

    Exact for planes (height above), spheres, capsules, cylinders and boxes; -inf if the model has a geom
    of another type (mesh, ellipsoid, ...), so callers stay conservative.
    """
    best = np.inf
    for c in range(m.ncam):
        for g in range(m.ngeom):
            p = d.geom_xmat[g].reshape(3, 3).T @ (d.cam_xpos[c] - d.geom_xpos[g])
            t, sz = int(m.geom_type[g]), m.geom_size[g]
            if t == mujoco.mjtGeom.mjGEOM_PLANE:
                dist = p[2]
            elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
                dist = np.linalg.norm(p) - sz[0]
            elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
                dist = np.linalg.norm([p[0], p[1], max(abs(p[2]) - sz[1], 0.0)]) - sz[0]
            elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
                r, z = np.hypot(p[0], p[1]) - sz[0], abs(p[2]) - sz[1]
                dist = np.hypot(max(r, 0.0), max(z, 0.0)) + min(max(r, z), 0.0)
            elif t == mujoco.mjtGeom.mjGEOM_BOX:
                q = np.abs(p) - sz
                dist = np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0)
            else:
                return -np.inf
            best = min(best, float(dist))
    return best


def render_features(m: mujoco.MjModel, d: mujoco.MjData | None = None) -> dict[str, bool]:
    """The switches of Warp's render kernel that can change a pixel of `m`.

    Each is a compile-time switch of the megakernel; one that cannot change a pixel here is compiled
    out, so the images are bit-identical and the kernel is cheaper: textures (none), emission (no
    emissive material), specular (all lights' and the headlight's zero), per-light ambient (all zero),
    and backface culling, which drops hits of rays that start inside a geom. Rays start only at cameras
    (no shadows), so culling is compiled out where every camera is at least `CAMERA_CLEARANCE_M` outside
    every geom at pose `d` (the env passes its reset pose). A camera could only enter a geom there by
    penetrating it with its own body; without `d`, culling stays on.
    """
    hl = m.vis.headlight
    specular = bool(np.any(m.light_specular > 0)) or bool(hl.active and np.any(np.asarray(hl.specular) > 0))
    return {
        "use_textures": m.ntex > 0,
        "enable_emission": bool(m.nmat and np.any(m.mat_emission > 0)),
        "enable_specular": specular,
        "enable_per_light_ambient": bool(np.any(m.light_ambient > 0)),
        "enable_backface_culling": d is None or camera_clearance(m, d) < CAMERA_CLEARANCE_M,
    }


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Simulation settings. `cameras=None` renders the task's SERL cameras; `()` is state only."""

    task: str = "peg_insert"
    image_size: int = 128
    cameras: tuple[str, ...] | None = None
    # Physics: "warp" (MJX-Warp, the default; GPU or CPU), "jax" (MJX-JAX, state only), or "c" (MuJoCo C on
    # the host through one callback per substep, `envs/host_physics.py`; cameras still render with
    # Warp). "c" is for CPU hosts, where MJX-Warp pays ~50 ms of kernel launches per substep.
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
    # Compile out the render kernel's shading terms that cannot change a pixel (`render_features`):
    # bit-identical images, cheaper kernel. False keeps every term (the benchmarks' baseline).
    prune_render: bool = True
    # Drop from the render's BVH the geoms on the cameras' own kinematic chain (the FR3's links, for the
    # wrist cameras) that no camera ray can reach (`envs/culling.py`). Every render re-proves it per
    # world; a step where it fails in any world renders with every geom. Bit-identical images either way.
    # False renders every geom always (the benchmarks' baseline).
    cull_hidden_geoms: bool = True
    # Sensors (the flange force/torque) feed nothing back into the dynamics and the observation reads
    # them after the last substep only, so by default the other substeps run a copy of the model with
    # sensors disabled (no rne_postconstraint there): the same trajectory and observation. True computes
    # them on every substep (the benchmarks' baseline).
    sensors_every_substep: bool = False
    # Unroll the substep loop in the XLA program (no while loop: no per-iteration predicate read-back,
    # controller fusions across substeps; a longer compile). Same trajectory.
    unroll_substeps: bool = False
    # The controller's small linear algebra on every substep: "unrolled" (elementwise ops XLA fuses, no
    # cuBLAS/LAPACK solve; `envs/controller.py`) or "lapack" (the earlier `@` and `jnp.linalg.solve`
    # formulation, the benchmarks' same-run baseline). The same torques to float32 rounding.
    controller_solve: str = "unrolled"
    # How Warp's kernels inside the jitted step are launched on a GPU (`warp.JaxCallableGraphMode`; no
    # effect on CPU): "auto" is MJX's choice ("warp" on a GPU): Warp captures a CUDA graph per call site
    # and replays it only while JAX passes the same buffer addresses, so a loop whose state buffers move
    # (donated, evolving) may recapture. "warp_staged"/"warp_staged_ex" capture against fixed staging
    # buffers and copy in and out; "jax" launches into JAX's stream (XLA may capture it); "none" launches
    # each kernel from the host. The same results either way; only launch cost differs. (Upstream:
    # NVIDIA/warp#1039; "warp_staged" fails when sharded over GPUs, google-deepmind/mujoco#3191.)
    graph_mode: str = "auto"

    def __post_init__(self) -> None:
        serl.get_task_params(self.task)  # unknown task: one-line error naming the allowed ones
        if not isinstance(self.image_size, int) or not 8 <= self.image_size <= 1024:
            raise ValueError(f"image_size={self.image_size!r} is invalid; allowed: an integer in [8, 1024]")
        if self.impl not in IMPLS:
            raise ValueError(f"impl={self.impl!r} is invalid; allowed: {', '.join(IMPLS)}")
        if not (isinstance(self.physics_dt, float) and 0.0 < self.physics_dt <= 0.02):
            raise ValueError(f"physics_dt={self.physics_dt!r} is invalid; allowed: a float in (0, 0.02] s")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"substeps={self.substeps!r} is invalid; allowed: a positive integer")
        if abs(self.physics_dt * self.substeps - 1.0 / serl.CONTROL_HZ) > 1e-9:
            raise ValueError(
                f"physics_dt * substeps = {self.physics_dt * self.substeps:g} s; allowed: exactly the "
                f"{1 / serl.CONTROL_HZ:g} s policy period (10 Hz)"
            )
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller={self.controller!r} is invalid; allowed: {', '.join(CONTROLLERS)}")
        if self.controller_solve not in ctl.SOLVES:
            raise ValueError(
                f"controller_solve={self.controller_solve!r} is invalid; allowed: {', '.join(ctl.SOLVES)}"
            )
        check_graph_mode(self.graph_mode, on_this_host=False)  # the host is checked when an Env is built
        allowed = ("wrist_1", "wrist_2", "front")
        for c in self.cameras or ():
            if c not in allowed:
                raise ValueError(f"camera {c!r} is invalid; allowed: {', '.join(allowed)}")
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

    def __init__(self, m: mujoco.MjModel, params: serl.TaskParams) -> None:
        self.params = params

    def reset_objects(self, rng: jax.Array, qpos: jnp.ndarray) -> jnp.ndarray:
        return qpos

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
    ) -> None:
        """`num_worlds` worlds (per device); `render_devices` (Warp names, e.g. ["cuda:0", "cuda:1"]) makes
        one render context per device for a world batch sharded over devices."""
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds={num_worlds!r} is invalid; allowed: a positive integer")
        self.config = config
        self.params = config.params
        self.num_worlds = num_worlds
        m = assets.compile_scene(task_cls.scene, task_cls.tool)
        m.opt.timestep = config.physics_dt
        self.mj_model = m
        self.task = task_cls(m, self.params)
        self.ids = assets.ModelIds.from_model(m)
        self.impedance = CONTROLLERS[config.controller]
        mjx_impl = "warp" if config.impl == "c" else config.impl  # "c": Warp's Data layout and renderer

        def put(mm: mujoco.MjModel) -> Any:
            mx = mjx.put_model(mm, impl=mjx_impl, **_graph_mode_kw(config))
            return _mute_solver_limit_prints(mx) if mjx_impl == "warp" and not config.warn_solver_limits else mx

        self.mx = put(m)
        self.mx_substep = self.mx  # the model of every substep but the last (see sensors_every_substep)
        m_substep = m
        if not config.sensors_every_substep and m.nsensor:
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
        self._data0 = mjx.make_data(m, impl=mjx_impl, **kw)
        self.cameras = config.camera_names
        self._cam_ids = [m.camera(c).id for c in self.cameras]
        self._rc = self._rc_culled = None
        self.culled_geoms = np.zeros(0, np.int32)
        # Nominal reset joint configuration (host, once): IK seed and nullspace target.
        p = self.params
        self._reset_pose7 = np.asarray(serl.pose6_to_pose7(jnp.asarray(p.reset_pose, jnp.float32)))
        self.q_reset = fr3.ik_pose7(self._reset_pose7)
        self.render_features = render_features(m, self._reset_data()) if config.prune_render else {}
        if self.cameras:
            res = config.image_size
            def context(mm: mujoco.MjModel) -> Any:
                return mjx.create_render_context(
                    mm,
                    nworld=num_worlds,
                    cam_res=(res, res),
                    render_rgb=True,
                    render_depth=False,
                    cam_active=list(self.cameras),
                    use_shadows=False,  # an unseen geom casts no shadow: culling relies on this
                    enabled_geom_groups=list(RENDER_GEOM_GROUPS),
                    devices=render_devices,
                    **self.render_features,
                )

            from mujoco.mjx.warp import render_context as _wrc

            def rgb_adr(rc: Any) -> list[int]:
                # The context packs the active cameras in `cam_active` order (checked against mujoco.Renderer).
                return [int(a) for a in _wrc.get(rc.pytree()).rgb_adr.numpy()[: len(self.cameras)]]

            self._rc = context(m)
            self._rgb_adr = rgb_adr(self._rc)
            if config.cull_hidden_geoms:
                self.culled_geoms = culling.cull_candidates(m, self._reset_data(), self._cam_ids)
            if self.culled_geoms.size:
                m_culled = copy.deepcopy(m)
                m_culled.geom_group[self.culled_geoms] = CULLED_GROUP
                self._rc_culled = context(m_culled)
                assert rgb_adr(self._rc_culled) == self._rgb_adr
                self._cull_normals = jnp.asarray(culling.camera_normals(m, self._cam_ids), jnp.float32)
        self._g = float(np.linalg.norm(m.opt.gravity))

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
    def backend(self) -> str:
        return "mujoco-c" if self.config.impl == "c" else f"mjx-{self.config.impl}"

    @property
    def dt(self) -> float:
        return self.config.physics_dt * self.config.substeps

    # ---------------------------------------------------------------- physics pieces
    def _arm(self, d: mjx.Data) -> tuple[jnp.ndarray, jnp.ndarray]:
        return d.qpos[self.ids.arm_qpos], d.qvel[self.ids.arm_dof]

    def tcp_pose7(self, d: mjx.Data) -> jnp.ndarray:
        """TCP pose [xyz, xyzw] in the base frame, from the simulated site."""
        rot = d.site_xmat[self.ids.tcp_site].reshape(3, 3)
        return jnp.concatenate([d.site_xpos[self.ids.tcp_site], serl.mat_to_quat_xyzw(rot)])

    def _sample_reset_pose6(self, rng: jax.Array) -> jnp.ndarray:
        p = self.params
        pose = jnp.asarray(p.reset_pose, jnp.float32)
        if not self.config.randomize_reset:
            return pose
        k1, k2, k3 = jax.random.split(rng, 3)
        dxy = jax.random.uniform(k1, (2,), minval=-p.random_xy, maxval=p.random_xy)
        drz = jax.random.uniform(k2, (), minval=-p.random_rz, maxval=p.random_rz)
        if len(p.reset_y_offsets) > 1:  # relocation: forward or backward tray
            offs = jnp.asarray(p.reset_y_offsets)
            dy = offs[jax.random.randint(k3, (), 0, len(offs))] - offs[0]
            dxy = dxy.at[1].add(dy)
        return pose.at[:2].add(dxy).at[5].add(drz)

    def _reset_data(self) -> mujoco.MjData:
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

    def _physics_reset(self, rng: jax.Array) -> tuple[mjx.Data, dict[str, Any]]:
        k_pose, k_obj = jax.random.split(rng)
        pose6 = self._sample_reset_pose6(k_pose)
        pose7 = serl.pose6_to_pose7(pose6)
        q = fr3.ik(pose7[:3], serl.quat_xyzw_to_mat(pose7[3:]), jnp.asarray(self.q_reset), iters=15)
        qpos = self._reset_qpos(q, k_obj)
        ctrl = jnp.zeros(self.mj_model.nu, jnp.float32).at[self.ids.gripper_actuator].set(
            self.task.finger_opening()
        )
        d = self._data0.replace(qpos=qpos, qvel=jnp.zeros_like(self._data0.qvel), ctrl=ctrl)
        d = self._physics_substep.forward(d)  # for qfrc_bias only
        # Hold still under bias compensation, so the reset wrench reads ~0 as on the robot.
        d = self._physics_last.forward(d.replace(ctrl=ctrl.at[:7].set(d.qfrc_bias[self.ids.arm_dof])))
        tcp = self.tcp_pose7(d)
        info = {
            "reset_pose": tcp,  # RelativeFrame origin: the pose measured at reset
            "controller": ctl.init_state(tcp[:3], tcp[3:]),
            "steps": jnp.zeros((), jnp.int32),
            "gripper_cmd": jnp.ones((), jnp.float32) * self.task.finger_opening(),
            "reset_step": jnp.ones((), jnp.float32),
            "truncation": jnp.zeros((), jnp.float32),
        }
        return d, info

    def _physics_step(self, d: mjx.Data, info: dict[str, Any], action: jnp.ndarray):
        p = self.params
        action = jnp.clip(jnp.nan_to_num(action), -1.0, 1.0)
        tcp = self.tcp_pose7(d)
        target = serl.commanded_pose(action, tcp, p)
        grip = serl.gripper_command(action, p)
        opening = jnp.where(grip < 0, 0.0, jnp.where(grip > 0, fr3.FINGER_MAX, info["gripper_cmd"]))
        q_ns = jnp.asarray(self.q_reset)
        dt = self.config.physics_dt
        gi = self.ids.gripper_actuator

        def substep(step, carry):
            d, cs = carry
            q, dq = self._arm(d)
            tau, cs = ctl.control(
                self.impedance, cs, target[:3], target[3:], q, dq, d.qfrc_bias[self.ids.arm_dof], dt, q_ns,
                solve=self.config.controller_solve,
            )
            ctrl = d.ctrl.at[:7].set(tau).at[gi].set(opening)
            return step(d.replace(ctrl=ctrl)), cs

        carry = (d, info["controller"])
        if self.config.substeps > 1:
            carry, _ = jax.lax.scan(
                lambda c, _: (substep(self._physics_substep.step, c), None), carry, None,
                length=self.config.substeps - 1, unroll=self.config.unroll_substeps,
            )
        d, cs = substep(self._physics_last.step, carry)  # the last substep computes the sensors the observation reads
        info = {k: info[k] for k in _PHYSICS_INFO}
        info.update(controller=cs, gripper_cmd=opening, steps=info["steps"] + 1)
        info["reset_step"] = jnp.zeros((), jnp.float32)
        return d, info

    def _wrench(self, d: mjx.Data) -> tuple[jnp.ndarray, jnp.ndarray]:
        """External wrench on the hand in the base frame (gravity of the hand subtree removed)."""
        i = self.ids
        rot = d.site_xmat[i.flange_site].reshape(3, 3)
        f_s = d.sensordata[i.force_adr : i.force_adr + 3]
        t_s = d.sensordata[i.torque_adr : i.torque_adr + 3]
        mg = jnp.array([0.0, 0.0, -i.hand_subtree_mass * self._g])
        com = rot @ jnp.asarray(i.hand_subtree_com_local, jnp.float32)
        force = -(rot @ f_s) - mg
        torque = -(rot @ t_s) - jnp.cross(com, mg)
        return force, torque

    def _tcp_vel(self, d: mjx.Data) -> jnp.ndarray:
        q, dq = self._arm(d)
        return fr3.tcp_jacobian(q) @ dq

    def render_batch(self, d: mjx.Data) -> tuple[mjx.Data, dict[str, jnp.ndarray]]:
        """All worlds' cameras in one `mjx.render` call: {camera: (N, H, W, 3) uint8}.

        `d` carries a leading world axis of exactly `num_worlds` (the render context's size; call it
        outside any further vmap: batch more worlds instead).
        """
        d, images, _ = self._render(d)
        return d, images

    def _render(self, d: mjx.Data) -> tuple[mjx.Data, dict[str, jnp.ndarray], jnp.ndarray]:
        """`render_batch`, plus () bool: whether the culled BVH drew it."""
        if not self.cameras:
            return d, {}, jnp.zeros((), bool)

        def draw(rc: Any, d: mjx.Data) -> tuple[jnp.ndarray, mjx.Data]:
            d = mjx.refit_bvh(self.mx, d, rc.pytree())
            rgb, _, d = mjx.render(self.mx, d, rc.pytree())
            return rgb, d

        if self._rc_culled is None:
            culled = jnp.zeros((), bool)
            rgb, d = draw(self._rc, d)
        else:
            culled = self.culling_holds(d)
            rgb, d = jax.lax.cond(culled, lambda d: draw(self._rc_culled, d), lambda d: draw(self._rc, d), d)
        res = self.config.image_size
        images = {}
        for name, adr in zip(self.cameras, self._rgb_adr, strict=True):
            packed = jax.lax.dynamic_slice_in_dim(rgb, adr, res * res, axis=rgb.ndim - 1)
            chans = [(packed >> s) & 0xFF for s in (16, 8, 0)]  # packed ABGR -> R, G, B
            images[name] = jnp.stack(chans, -1).astype(jnp.uint8).reshape(rgb.shape[:-1] + (res, res, 3))
        return d, images, culled

    def culling_holds(self, d: mjx.Data) -> jnp.ndarray:
        """() bool: every culled geom is out of every camera's reach in every world of `d` (leading world
        axis), so the culled render is exact. True when nothing is culled."""
        if not self.culled_geoms.size:
            return jnp.ones((), bool)
        g, c = self.culled_geoms, np.asarray(self._cam_ids)
        m = self.mj_model
        per_world = jax.vmap(
            lambda gp, gm, cp, cm: culling.hidden(
                m.geom_type[g], jnp.asarray(m.geom_size[g]), self._cull_normals, gp, gm, cp, cm
            )
        )(d.geom_xpos[:, g], d.geom_xmat[:, g], d.cam_xpos[:, c], d.cam_xmat[:, c])
        return jnp.all(per_world)

    def _observe(self, d: mjx.Data, info: dict[str, Any]) -> tuple[mjx.Data, dict, jnp.ndarray, jnp.ndarray, dict]:
        p = self.params
        tcp = self.tcp_pose7(d)
        force, torque = self._wrench(d)
        opening = d.qpos[self.ids.finger_qpos].sum() / (2 * fr3.FINGER_MAX)
        state = serl.flat_state(tcp, self._tcp_vel(d), force, torque, opening, info["reset_pose"])
        obs = {"state": state}
        terms = self.task.reward(d, tcp, info)
        success = terms["success"]
        reward = sum(terms.values())
        fresh = info["reset_step"] > 0
        truncated = (info["steps"] >= p.max_episode_steps) & (success < 1)
        done = jnp.where(fresh, 0.0, jnp.maximum(success, truncated.astype(jnp.float32)))
        reward = jnp.where(fresh, 0.0, reward)
        info = dict(info, truncation=jnp.where(fresh, 0.0, truncated.astype(jnp.float32)))
        info["tcp_pose"] = tcp
        info.update(self.task.privileged(d))
        metrics = {"success": jnp.where(fresh, 0.0, success),
                   "goal_distance": self.task.goal_distance(d, tcp, info).astype(jnp.float32),
                   "goal_angle": self.task.goal_angle(d, tcp, info).astype(jnp.float32)}
        return d, obs, reward, done, dict(info, metrics=metrics)

    def _state(self, d: mjx.Data, info: dict[str, Any]) -> State:
        d, obs, reward, done, info = self._observe(d, info)
        metrics = info.pop("metrics")
        return State(pipeline_state=d, obs=obs, reward=reward, done=done, metrics=metrics, info=info)

    # ---------------------------------------------------------------- brax Env API
    # Robot math runs at full float32: GPUs would otherwise take TF32 for f32 matmuls (mm-level FK error).
    def reset(self, rng: jax.Array) -> State:
        with jax.default_matmul_precision("float32"):
            d, info = self._physics_reset(rng)
            return self._state(d, info)

    def step(self, state: State, action: jax.Array) -> State:
        with jax.default_matmul_precision("float32"):
            d, info = self._physics_step(state.pipeline_state, state.info, action)
            return self._state(d, info)

    def step_or_reset(self, state: State, action: jax.Array, rng: jax.Array) -> State:
        """Steps the world, or resets it if its previous step ended an episode (one render)."""
        with jax.default_matmul_precision("float32"):
            d1, i1 = self._physics_step(state.pipeline_state, state.info, action)
            d0, i0 = self._physics_reset(rng)
            redo = state.done > 0
            d = d1.where(redo, d0)  # mjx's merge: contact buffers are shared across worlds under Warp
            info = jax.tree.map(lambda a, b: jnp.where(redo, a, b), i0, i1)
            return self._state(d, info)


class BatchedEnv:
    """N worlds in lockstep with delayed auto-reset; `reset`/`step` are jitted, donated, pure."""

    def __init__(self, env: Env) -> None:
        self.env = env
        self.num_worlds = env.num_worlds
        self.trace_count = 0
        self.reset = jax.jit(self._reset)
        self.step = jax.jit(self._step, donate_argnums=(0,))

    def _with_images(self, state: State) -> State:
        d, images, culled = self.env._render(state.pipeline_state)
        metrics = {**state.metrics, "render_culled": jnp.broadcast_to(culled.astype(jnp.float32), state.reward.shape)}
        return state.replace(pipeline_state=d, obs={**state.obs, **images}, metrics=metrics)

    def reset_worlds(self, keys: jax.Array) -> State:
        """Pure: reset every world with its own key (num_worlds keys)."""
        return self._with_images(jax.vmap(self.env.reset)(keys))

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


"""The Shadow Hand in MJX, shared by ``blind_cube`` and ``blind_pen`` (docs/tasks.md §5.4,
"Shadow Hand tasks: what they share", and §5.5-§5.6) and by ``visual_cube`` and ``visual_pen``
(§5.11-§5.13, :mod:`envs_mjx.tasks.visual_hand`). §5.4 lists the streams, the reward and every
edit of Gymnasium-Robotics' touch-sensor hand scene.

``build_spec`` makes those edits in code with ``mujoco.MjSpec``. Touch is computed once per
control step: the physics steps with sensors disabled and ``mjx.sensor_acc`` then runs on the
final data, which gives the ``sensordata`` a plain ``mj_step`` loop leaves behind (MuJoCo
evaluates sensors before integrating). ``cached_reset_bank`` builds the settled start states with
C MuJoCo (``mujoco.rollout``) and caches them on disk.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import io
import os
import pathlib
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

from envs_mjx import assets
from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, initial_state, next_state, vector

ROBOT_JOINTS = 24
ACTUATORS = 20
SUBSTEPS = 20  # 0.002 s x 20 = 25 Hz control
SETTLE_STEPS = 10  # zero-action control steps after a reset
POSITION_NOISE = 0.005  # std (m) of the object's start position, per axis
ON_PALM_HEIGHT = 0.04  # a settled start with the object lower than this is discarded
DROP_HEIGHT = 0.05  # the object below this ends the episode
SUCCESS_ANGLE = 0.1  # rad
SUCCESS_BONUS = 10.0
DROP_REWARD = -1000.0
GOAL_OFFSET = np.array([0.1, 0.0, 0.0])  # the goal copy is drawn beside the object
MAX_SPEED = 1e3  # |qvel| above this is an exploding world
TOUCH_VARIANTS = (92, 20)
HAND_GEOM_PREFIX = "robot0:C_"
TOUCH_SENSOR_PREFIX = "robot0:TS_"
THUMB_FILLERS = ("robot0:V_thbase", "robot0:V_thhub")
CAMERA = "hand_camera"
# The convex hull of forearm_electric_cvx.stl, bounding box in the forearm body frame (m).
FOREARM_BOX_POS = (0.0000659, 0.00994, 0.15409)
FOREARM_BOX_SIZE = (0.06759, 0.06758, 0.11405)

# touch_regions=20: one box per region around these sites (names without "robot0:T_"), in the
# order of the touch vector. The palm's 8 sites pair up into heel (the two proximal strips) and
# three columns from the little-finger side to the index side.
_DIGIT_SEGMENTS = [(digit, segment) for digit in ("ff", "mf", "rf", "lf", "th")
                   for segment in ("proximal", "middle", "tip")]
TOUCH_REGIONS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("palm_heel", ("palm_b0", "palm_b1")),
    ("palm_little_side", ("palm_bl", "palm_fl")),
    ("palm_centre", ("palm_bm", "palm_fm")),
    ("palm_index_side", ("palm_br", "palm_fr")),
    ("lfmetacarpal", ("lfmetacarpal_front",)),
    *((f"{d}{s}", (f"{d}{s}_*",)) for d, s in _DIGIT_SEGMENTS),
)


@dataclasses.dataclass(frozen=True)
class HandConfig:
    """Settings shared by the hand tasks (each task's ``Config`` subclasses this)."""

    # 92 native sensors | 20 coarse regions (docs/tasks.md §5.4). The 92 stay: they add well
    # under the 25% of the step that would switch to the regions (benchmarks/results/LEARNED.md).
    touch_regions: int = 92
    episode_length: int = 100
    solver_iterations: int = 10  # docs/tasks.md §5.4 decision (original: 20; tests compare the two)
    ls_iterations: int = 10
    max_contact_points: int = 40  # per condim group; 40 hand-object + 20 hand-hand slots
    reset_bank_size: int = 4096
    reset_bank_seed: int = 0


# --------------------------------------------------------------------------------------------
# Model editing (MjSpec)
# --------------------------------------------------------------------------------------------


def _drop_visual_assets(spec: mujoco.MjSpec) -> None:
    for geom in list(spec.geoms):
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.name != "robot0:C_forearm":
            spec.delete(geom)
    for hidden in ("object_hidden",):  # a massless visual inner box of the cube
        if spec.geom(hidden) is not None:
            spec.delete(spec.geom(hidden))
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    for texture in list(spec.textures):
        spec.delete(texture)
    for material in spec.materials:
        material.textures = [""] * len(material.textures)


def _box_forearm(spec: mujoco.MjSpec) -> None:
    forearm = spec.geom("robot0:C_forearm")
    forearm.type = mujoco.mjtGeom.mjGEOM_BOX
    forearm.meshname = ""
    forearm.pos = FOREARM_BOX_POS
    forearm.quat = [1.0, 0.0, 0.0, 0.0]
    forearm.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
    forearm.size = FOREARM_BOX_SIZE


def _mixed_contact(model: mujoco.MjModel, g1: int, g2: int) -> dict:
    """The contact parameters MuJoCo would mix for a dynamic g1-g2 contact (mj_contactParam)."""
    p1, p2 = model.geom_priority[g1], model.geom_priority[g2]
    if p1 != p2:
        top = g1 if p1 > p2 else g2
        condim, friction = model.geom_condim[top], model.geom_friction[top]
        solref, solimp = model.geom_solref[top], model.geom_solimp[top]
    else:
        condim = max(model.geom_condim[g1], model.geom_condim[g2])
        friction = np.maximum(model.geom_friction[g1], model.geom_friction[g2])
        s1, s2 = model.geom_solmix[g1], model.geom_solmix[g2]
        mix = 0.5 if s1 + s2 < mujoco.mjMINVAL else s1 / (s1 + s2)
        r1, r2 = model.geom_solref[g1], model.geom_solref[g2]
        standard = r1[0] > 0 and r2[0] > 0
        solref = mix * r1 + (1 - mix) * r2 if standard else np.minimum(r1, r2)
        solimp = mix * model.geom_solimp[g1] + (1 - mix) * model.geom_solimp[g2]
    return dict(condim=int(condim), friction=list(friction[[0, 0, 1, 2, 2]]),
                solref=list(solref), solimp=list(solimp),
                margin=float(max(model.geom_margin[g1], model.geom_margin[g2])),
                gap=float(max(model.geom_gap[g1], model.geom_gap[g2])))


def _explicit_pairs(spec: mujoco.MjSpec) -> None:
    """Object-hand and object-floor contacts become pairs; nothing collides dynamically."""
    model = spec.compile()
    hand = [model.geom(i).name for i in range(model.ngeom)
            if model.geom(i).name.startswith(HAND_GEOM_PREFIX)]
    if len(hand) != 20:
        raise RuntimeError(f"expected 20 hand collision geoms, found {len(hand)}: {hand}")
    for partner in hand + ["floor0"]:
        params = _mixed_contact(model, model.geom("object").id, model.geom(partner).id)
        spec.add_pair(name=f"object-{partner}", geomname1="object", geomname2=partner, **params)
    for name in THUMB_FILLERS:
        spec.geom(name).margin = 0.0
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = 0, 0


def _mocap_target(spec: mujoco.MjSpec) -> None:
    target = spec.body("target")
    for joint in list(target.joints):
        spec.delete(joint)
    target.mocap = True


def _region_box(spec: mujoco.MjSpec, patterns: tuple[str, ...]) -> tuple[Any, np.ndarray,
                                                                      np.ndarray]:
    """(body, centre, half-size) of the body-frame bounding box of the matching touch sites."""
    names = [s.name for s in spec.sites
             if any(fnmatch.fnmatchcase(s.name, "robot0:T_" + p) for p in patterns)]
    if not names:
        raise RuntimeError(f"no touch site matches {patterns}")
    lows, highs, bodies = [], [], set()
    for name in names:
        site = spec.site(name)
        if not np.allclose(site.quat, [1, 0, 0, 0]):
            raise RuntimeError(f"touch site {name} is rotated; region boxes assume it is not")
        half = site.size if site.type == mujoco.mjtGeom.mjGEOM_BOX else np.full(3, site.size[0])
        lows.append(site.pos - half)
        highs.append(site.pos + half)
        bodies.add(site.parent.name)
    if len(bodies) != 1:
        raise RuntimeError(f"region {patterns} spans several bodies: {sorted(bodies)}")
    low, high = np.min(lows, axis=0), np.max(highs, axis=0)
    return spec.body(bodies.pop()), (low + high) / 2, (high - low) / 2


def _touch_sensors(spec: mujoco.MjSpec, touch_regions: int) -> None:
    """Keep the 92 native touch sensors, or replace them by the 20 region sensors, or none (0)."""
    for sensor in list(spec.sensors):
        if touch_regions != 92 or not sensor.name.startswith(TOUCH_SENSOR_PREFIX):
            spec.delete(sensor)
    if touch_regions != 20:
        return
    for name, patterns in TOUCH_REGIONS:
        body, centre, half = _region_box(spec, patterns)
        body.add_site(name=f"region:{name}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=centre,
                      size=half, group=4)
        spec.add_sensor(name=f"region_touch:{name}", type=mujoco.mjtSensor.mjSENS_TOUCH,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=f"region:{name}")


def look_at_quat(position, target) -> np.ndarray:
    """A camera orientation looking from ``position`` at ``target`` (the image's up ~ world +y
    when looking straight down, else world +z); MuJoCo cameras look along their -z axis."""
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    up_hint = np.array([0.0, 1.0, 0.0]) if abs(forward[2]) > 0.99 else np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up_hint)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([right, up, -forward], axis=1).ravel())
    return quat


def build_spec(scene_file: str, touch_regions: int, config: HandConfig,
               camera: tuple[tuple[float, ...], tuple[float, ...]],
               edit: Callable[[mujoco.MjSpec], None] | None = None) -> mujoco.MjSpec:
    """The edited MJX scene. ``touch_regions`` 0 gives the sensor-free model used to settle.
    ``edit`` (optional) changes the spec further after the shared edits, before the camera and
    solver options are set: the visual tasks add their colouring there. It must add no
    collision or mass, so the physics (and the reset bank) stay those of the unedited scene."""
    spec = mujoco.MjSpec.from_file(str(assets.path(scene_file)))
    _drop_visual_assets(spec)
    _box_forearm(spec)
    _explicit_pairs(spec)
    _mocap_target(spec)
    _touch_sensors(spec, touch_regions)
    if edit is not None:
        edit(spec)
    position, target = camera
    spec.worldbody.add_camera(name=CAMERA, pos=position, quat=look_at_quat(position, target),
                              fovy=90.0)
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.ls_iterations
    if config.max_contact_points > 0:
        spec.add_numeric(name="max_contact_points", data=[config.max_contact_points])
    return spec


# --------------------------------------------------------------------------------------------
# Rotations (quaternions w, x, y, z; Euler angles in Gymnasium-Robotics' convention)
# --------------------------------------------------------------------------------------------


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz,
                      aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx,
                      aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_from_axis_angle(axis: jax.Array, angle: jax.Array) -> jax.Array:
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    half = angle[..., None] / 2
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * axis], axis=-1)


def rotation_angle(q_object: jax.Array, q_goal: jax.Array) -> jax.Array:
    """d_rot = 2 acos(min(1, |w|)) with w the real part of q_object ⊗ q_goal⁻¹ (radians, in
    [0, π]); |w| makes q and -q (the same rotation) equally far from the goal."""
    q_object = q_object / jnp.linalg.norm(q_object, axis=-1, keepdims=True)
    q_goal = q_goal / jnp.linalg.norm(q_goal, axis=-1, keepdims=True)
    w = quat_mul(q_object, quat_conj(q_goal))[..., 0]
    return 2.0 * jnp.arccos(jnp.clip(jnp.abs(w), 0.0, 1.0))


def quat_to_euler(q: jax.Array) -> jax.Array:
    """Gymnasium-Robotics' ``rotations.quat2euler`` (via the rotation matrix), for unit q."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m00, m01, m02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    m10, m11, m12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    m22 = 1 - 2 * (x * x + y * y)
    cy = jnp.sqrt(m22 * m22 + m12 * m12)
    regular = cy > 4 * np.finfo(np.float64).eps
    ez = jnp.where(regular, -jnp.arctan2(m01, m00), -jnp.arctan2(-m10, m11))
    ey = -jnp.arctan2(-m02, cy)
    ex = jnp.where(regular, -jnp.arctan2(m12, m22), 0.0)
    return jnp.stack([ex, ey, ez], axis=-1)


def euler_to_quat(euler: jax.Array) -> jax.Array:
    """Gymnasium-Robotics' ``rotations.euler2quat``."""
    ai, aj, ak = euler[..., 2] / 2, -euler[..., 1] / 2, euler[..., 0] / 2
    si, sj, sk = jnp.sin(ai), jnp.sin(aj), jnp.sin(ak)
    ci, cj, ck = jnp.cos(ai), jnp.cos(aj), jnp.cos(ak)
    cc, cs, sc, ss = ci * ck, ci * sk, si * ck, si * sk
    return jnp.stack([cj * cc + sj * ss, cj * cs - sj * sc, -(cj * ss + sj * cc),
                      cj * sc - sj * cs], axis=-1)


def rotation_angle_ignoring_z(q_object: jax.Array, q_goal: jax.Array) -> jax.Array:
    """The pen's d_rot: the goal's z Euler angle is first set to the object's, so a spin about the
    pen's own axis is free. (The original sets the object's to the goal's; z is the innermost
    rotation of the convention, R = R_xy R_z, so the two z factors cancel either way and both
    give the same angle.)"""
    euler_goal = quat_to_euler(q_goal)
    euler_goal = euler_goal.at[..., 2].set(quat_to_euler(q_object)[..., 2])
    return rotation_angle(q_object, euler_to_quat(euler_goal))


# --------------------------------------------------------------------------------------------
# Reset bank (C MuJoCo, built once, cached on disk)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ResetBank:
    qpos: np.ndarray  # (N, nq) settled start states
    qvel: np.ndarray  # (N, nv)


def _cache_dir() -> pathlib.Path:
    return pathlib.Path(os.environ.get("SCAFFOLDER_CACHE", "~/.cache/scaffolder_jax")).expanduser()


def _settle(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """Run SETTLE_STEPS zero-action control steps from each start qpos (rest velocity);
    returns the final states (mjSTATE_FULLPHYSICS rows)."""
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(model)
    starts = np.empty((len(qpos), mujoco.mj_stateSize(model, spec)))
    for i, q in enumerate(qpos):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = q
        mujoco.mj_getState(model, data, starts[i], spec)
    centre = model.actuator_ctrlrange.mean(axis=1)
    threads = [mujoco.MjData(model) for _ in range(max(1, min(16, os.cpu_count() or 1)))]
    finals = []
    for chunk in np.array_split(np.arange(len(qpos)), max(1, len(qpos) // 256)):
        states, _ = rollout.rollout(
            model, threads, starts[chunk], np.broadcast_to(centre, (1, 1, model.nu)),
            nstep=SETTLE_STEPS * SUBSTEPS)
        finals.append(states[:, -1])
    return np.concatenate(finals)


def build_reset_bank(model: mujoco.MjModel, start_rotation, size: int, seed: int) -> ResetBank:
    """``size`` settled starts: qpos0, object position + N(0, POSITION_NOISE), object rotation
    ``start_rotation(rng, quat0)``, SETTLE_STEPS zero-action steps, object z > ON_PALM_HEIGHT."""
    rng = np.random.default_rng(seed)
    obj = model.joint("object:joint")
    pos_adr = obj.qposadr[0]
    kept_qpos, kept_qvel, drawn = [], [], 0
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(model)
    while sum(len(q) for q in kept_qpos) < size:
        count = size - sum(len(q) for q in kept_qpos) + 16
        starts = np.tile(model.qpos0, (count, 1))
        starts[:, pos_adr:pos_adr + 3] += rng.normal(0.0, POSITION_NOISE, (count, 3))
        for row in starts:
            quat = start_rotation(rng, row[pos_adr + 3:pos_adr + 7].copy())
            row[pos_adr + 3:pos_adr + 7] = quat / np.linalg.norm(quat)
        for state in _settle(model, starts):
            mujoco.mj_setState(model, data, state, spec)
            if np.all(np.isfinite(data.qpos)) and data.qpos[pos_adr + 2] > ON_PALM_HEIGHT:
                kept_qpos.append(data.qpos[None].copy())
                kept_qvel.append(data.qvel[None].copy())
        drawn += count
        if drawn > 4 * size + 64:
            raise RuntimeError(f"only {len(kept_qpos)} of {drawn} settled starts kept the object "
                               f"above z={ON_PALM_HEIGHT}")
    return ResetBank(qpos=np.concatenate(kept_qpos)[:size], qvel=np.concatenate(kept_qvel)[:size])


def cached_reset_bank(model: mujoco.MjModel, model_xml: str, start_rotation, size: int,
                      seed: int, tag: str) -> ResetBank:
    """:func:`build_reset_bank`, memoised on disk by the model's XML, size, seed, tag (the task)
    and MuJoCo version; the bank is deterministic, so the cache only saves time."""
    text = f"{model_xml}|{size}|{seed}|{tag}|{mujoco.__version__}|{SETTLE_STEPS}|{POSITION_NOISE}"
    digest = hashlib.sha256(text.encode()).hexdigest()[:24]
    file = _cache_dir() / "reset_banks" / f"{tag}-{digest}.npz"
    if file.is_file():
        with np.load(file) as saved:
            return ResetBank(qpos=saved["qpos"], qvel=saved["qvel"])
    bank = build_reset_bank(model, start_rotation, size, seed)
    file.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez(buffer, qpos=bank.qpos, qvel=bank.qvel)
    partial = file.with_name(f"{file.name}.{os.getpid()}.tmp")
    partial.write_bytes(buffer.getvalue())
    partial.replace(file)  # atomic: concurrent builders never see a half-written bank
    return bank


def bank_touch(model: mujoco.MjModel, bank: ResetBank) -> np.ndarray:
    """Boolean touch readings (float32) of each banked state, from one ``mj_forward`` each (what
    the original reads at reset)."""
    data = mujoco.MjData(model)
    data.ctrl[:] = model.actuator_ctrlrange.mean(axis=1)
    touch = np.empty((len(bank.qpos), model.nsensordata), np.float32)
    for i, (qpos, qvel) in enumerate(zip(bank.qpos, bank.qvel)):
        data.qpos[:], data.qvel[:] = qpos, qvel
        mujoco.mj_forward(model, data)
        touch[i] = data.sensordata > 0
    return touch


# --------------------------------------------------------------------------------------------
# The task
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where things live in qpos / qvel (static numpy indices)."""

    robot_qpos: np.ndarray  # (24,)
    robot_qvel: np.ndarray  # (24,)
    object_qpos: int  # start of the object's free joint: position (3) then quaternion (4)
    object_qvel: int  # start of its 6 velocities


def _layout(model: mujoco.MjModel) -> Layout:
    robot = [j for j in range(model.njnt) if model.joint(j).name.startswith("robot0:")]
    if len(robot) != ROBOT_JOINTS or model.nu != ACTUATORS:
        raise RuntimeError(f"expected {ROBOT_JOINTS} robot joints and {ACTUATORS} actuators, "
                           f"found {len(robot)} and {model.nu}")
    obj = model.joint("object:joint")
    return Layout(robot_qpos=np.asarray(model.jnt_qposadr[robot]),
                  robot_qvel=np.asarray(model.jnt_dofadr[robot]),
                  object_qpos=int(obj.qposadr[0]), object_qvel=int(obj.dofadr[0]))


def object_state(layout: Layout, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    """The 13-d object state: velocity (6), position (3), quaternion (4)."""
    p, v = layout.object_qpos, layout.object_qvel
    return jnp.concatenate([qvel[v:v + 6], qpos[p:p + 3], qpos[p + 3:p + 7]])


def observe(layout: Layout, qpos, qvel, touch, initial_object, goal) -> dict:
    """Target: proprioception, the episode's initial object state and the goal (never the
    current object pose or touch). Privileged: the current object state and touch."""
    robot = jnp.concatenate([qpos[layout.robot_qpos], qvel[layout.robot_qvel]])
    return {"target": {"observation": jnp.concatenate([robot, initial_object]),
                       "desired_goal": goal},
            "privileged": {"object": object_state(layout, qpos, qvel), "touch": touch}}


def sim_state(layout: Layout, qpos, qvel, goal) -> jax.Array:
    """RMA+'s simulator state: robot qpos and qvel, object qpos and qvel, goal quaternion."""
    p, v = layout.object_qpos, layout.object_qvel
    return jnp.concatenate([qpos[layout.robot_qpos], qvel[layout.robot_qvel],
                            qpos[p:p + 7], qvel[v:v + 6], goal[3:]])


def reward_and_done(rotation_distance: jax.Array, object_z: jax.Array):
    """Dense reward -d_rot, +SUCCESS_BONUS while d_rot < SUCCESS_ANGLE; a drop gives DROP_REWARD
    and terminates."""
    success = rotation_distance < SUCCESS_ANGLE
    dropped = object_z < DROP_HEIGHT
    reward = jnp.where(dropped, DROP_REWARD, -rotation_distance + SUCCESS_BONUS * success)
    metrics = {"is_success": success, "rotation_distance": rotation_distance, "dropped": dropped}
    return reward, dropped, metrics


def is_unstable(qpos: jax.Array, qvel: jax.Array) -> jax.Array:
    finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
    return ~finite | (jnp.max(jnp.abs(jnp.where(finite, qvel, 0.0))) > MAX_SPEED)


class ShadowHandTask(Env):
    """Rotate an object in the Shadow Hand to a goal orientation (docs/tasks.md §5.4).

    Subclasses set ``scene_file``, ``camera`` (position, look-at) and implement
    ``start_rotation`` (numpy, for the reset bank), ``sample_goal_quat`` and
    ``rotation_distance``. The physics state is an ``mjx.Data``; ``info`` carries the goal (7),
    the episode's initial object state (13) and ``sim_state``. Two more hooks serve the visual
    tasks: ``edit_spec`` (further scene edits that leave the physics alone) and ``observe``.
    """

    scene_file: str
    camera: tuple[tuple[float, float, float], tuple[float, float, float]]
    # The reset bank's cache tag; None = the class name. Tasks with the same physics (a visual
    # task and its blind twin) share one bank.
    reset_bank_tag: str | None = None

    def __init__(self, config: HandConfig):
        _check_config(config)
        self.config = config
        self.episode_length = config.episode_length
        spec = build_spec(self.scene_file, config.touch_regions, config, self.camera,
                          edit=self.edit_spec)
        self.mj_model = spec.compile()
        self.mjx_model = mjx.put_model(self.mj_model)
        # Substeps run without sensors; touch is evaluated once on the final data (module doc).
        flags = self.mjx_model.opt.disableflags | mjx.DisableBit.SENSOR
        self._physics_model = self.mjx_model.replace(opt=self.mjx_model.opt.replace(
            disableflags=flags))
        self.layout = _layout(self.mj_model)
        low, high = self.mj_model.actuator_ctrlrange.T
        self._ctrl_centre, self._ctrl_half = (high + low) / 2, (high - low) / 2
        self._build_bank(config)
        self.obs_spec = ObsSpec.from_keys(
            observation=vector(2 * ROBOT_JOINTS + 13, "target"),
            desired_goal=vector(7, "target"),
            object=vector(13, "privileged"),
            touch=vector(config.touch_regions, "privileged"))
        self.action_spec = ActionSpec(size=ACTUATORS)
        self._cameras = {}

    def _build_bank(self, config: HandConfig) -> None:
        # Settled without edit_spec: its additions change no physics, and so a task and its
        # blind twin build (and cache) the same bank.
        settle_spec = build_spec(self.scene_file, 0, config, self.camera)
        bank = cached_reset_bank(settle_spec.compile(), settle_spec.to_xml(),
                                 self.start_rotation, config.reset_bank_size,
                                 config.reset_bank_seed,
                                 tag=self.reset_bank_tag or type(self).__name__.lower())
        self.bank_qpos = jnp.asarray(bank.qpos, jnp.float32)
        self.bank_qvel = jnp.asarray(bank.qvel, jnp.float32)
        self.bank_touch = jnp.asarray(bank_touch(self.mj_model, bank))

    # ---- task hooks ----

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        """Further edits of the task's scene (see :func:`build_spec`); none by default."""

    def observe(self, data: mjx.Data, touch: jax.Array, initial_object: jax.Array,
                goal: jax.Array) -> dict:
        """The observation at ``data``; the blind tasks' streams by default. ``data`` carries
        the kinematics of its state (the visual tasks render from them)."""
        return observe(self.layout, data.qpos, data.qvel, touch, initial_object, goal)

    @staticmethod
    def start_rotation(rng: np.random.Generator, quat0: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def sample_goal_quat(self, key: jax.Array) -> jax.Array:
        raise NotImplementedError

    def rotation_distance(self, q_object: jax.Array, q_goal: jax.Array) -> jax.Array:
        raise NotImplementedError

    # ---- reset and step ----

    def ctrl(self, action: jax.Array) -> jax.Array:
        """Absolute joint targets: centre + a * half-range per actuator."""
        return jnp.asarray(self._ctrl_centre + action * self._ctrl_half, jnp.float32)

    def _reset(self, key):
        bank_key, goal_key = jax.random.split(key)
        index = jax.random.randint(bank_key, (), 0, self.bank_qpos.shape[0])
        qpos, qvel = self.bank_qpos[index], self.bank_qvel[index]
        p = self.layout.object_qpos
        goal = jnp.concatenate([qpos[p:p + 3], self.sample_goal_quat(goal_key)])
        data = mjx.make_data(self.mjx_model).replace(
            qpos=qpos, qvel=qvel, ctrl=self.ctrl(jnp.zeros(ACTUATORS)),
            mocap_pos=(goal[:3] + GOAL_OFFSET)[None].astype(jnp.float32),
            mocap_quat=goal[None, 3:])
        return self.start_from(data, self.bank_touch[index], goal)

    def start_from(self, data: mjx.Data, touch: jax.Array, goal: jax.Array) -> EnvState:
        """The first state of an episode at ``data`` with this touch reading and goal."""
        initial_object = object_state(self.layout, data.qpos, data.qvel)
        obs = self.observe(data, touch, initial_object, goal)
        distance = self.rotation_distance(data.qpos[self.layout.object_qpos + 3:][:4], goal[3:])
        _, _, metrics = reward_and_done(distance, data.qpos[self.layout.object_qpos + 2])
        info = {"goal": goal, "initial_object": initial_object,
                "sim_state": sim_state(self.layout, data.qpos, data.qvel, goal)}
        return initial_state(data, obs, info, {**metrics, "physics_unstable": 0.0})

    def simulate(self, data: mjx.Data, action: jax.Array) -> tuple[mjx.Data, jax.Array]:
        """SUBSTEPS physics steps at the action's targets; returns the data and boolean touch."""
        data = data.replace(ctrl=self.ctrl(action))
        data, _ = jax.lax.scan(lambda d, _: (mjx.step(self._physics_model, d), None), data,
                               None, length=SUBSTEPS)
        return data, self.touch(data)

    def touch(self, data: mjx.Data) -> jax.Array:
        """Boolean readings (float32) of the touch sensors for the contacts and constraint forces
        in ``data`` (after a step: those of its last substep, as ``mj_step`` reports them)."""
        return (mjx.sensor_acc(self.mjx_model, data).sensordata > 0).astype(jnp.float32)

    def _step(self, state, action):
        data, touch = self.simulate(state.physics, action)
        qpos, qvel = data.qpos, data.qvel
        goal = state.info["goal"]
        obs = self.observe(data, touch, state.info["initial_object"], goal)
        distance = self.rotation_distance(qpos[self.layout.object_qpos + 3:][:4], goal[3:])
        reward, dropped, metrics = reward_and_done(distance, qpos[self.layout.object_qpos + 2])
        # An exploding world is reported as non-finite, so the episode wrapper zeroes it,
        # truncates, counts it and the delayed auto-reset restarts its physics from the bank.
        unstable = is_unstable(qpos, qvel)
        # (images stay as they are: the wrapper's finiteness check reads float keys only)
        obs = jax.tree.map(lambda x: jnp.where(unstable, jnp.nan, x)
                           if jnp.issubdtype(x.dtype, jnp.floating) else x, obs)
        metrics = {**metrics, "physics_unstable": unstable}
        info = {"sim_state": sim_state(self.layout, qpos, qvel, goal)}
        return next_state(state, data, obs, reward, dropped & ~unstable, info, metrics)

    score_name = "success rate"

    def score(self, episode):
        """Success: whether any step of the episode reached the goal orientation."""
        return episode["max"]["is_success"]

    # ---- rendering ----

    def render(self, state: EnvState, height: int = 128, width: int = 128) -> jax.Array:
        """uint8 (..., height, width, 3) from the fixed top-down camera; batched states give a
        batch of images."""
        camera = self._camera(height, width)

        def one(data):
            data = mjx.kinematics(self.mjx_model, data)
            data = mjx.camlight(self.mjx_model, data)
            return camera(self.mjx_model, data)

        for _ in range(state.physics.qpos.ndim - 1):
            one = jax.vmap(one)
        return one(state.physics)

    def _camera(self, height: int, width: int):
        if (height, width) not in self._cameras:
            from envs_mjx import render  # imported on first use: most runs never render

            config = render.CameraConfig(name=CAMERA, height=height, width=width)
            self._cameras[height, width] = render.Camera(self.mj_model, config)
        return self._cameras[height, width]


def _check_config(config: HandConfig) -> None:
    if config.touch_regions not in TOUCH_VARIANTS:
        raise ValueError(f"touch_regions must be one of {TOUCH_VARIANTS}, got "
                         f"{config.touch_regions!r}")
    for name in ("episode_length", "solver_iterations", "ls_iterations", "reset_bank_size"):
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")
    if config.max_contact_points == 0 or config.max_contact_points < -1:
        raise ValueError(f"max_contact_points must be >= 1, or -1 for no cap; got "
                         f"{config.max_contact_points}")

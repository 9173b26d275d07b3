"""``noisy_monkey``: docs/tasks.md §5.7, "Noisy Monkey Bars" (original
``AsymSingleTrajGibbon2DCustomEnv-v0``, the brachiation environment of Reda et al. 2022), where
the task, the model authored here and the departures from the original are defined.

A planar gibbon swings hand over hand along eleven handholds, following a fixed torso reference.
Privileged: ``state``, its clean 71-d state; target: ``noisy_state``, the same features computed
from raw quantities that carry N(0, 0.05²) noise.

``build_spec`` authors the gibbon in code; the reference comes from
:mod:`envs_mjx.tasks.make_monkey_reference`. Both streams go through ``state_features``, the
noisy one after noise is added to its ``Raw`` quantities. A grab switches a ``connect`` equality
to the hand's mocap anchor on and off through ``eq_active``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import render
from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, initial_state, next_state, vector
from envs_mjx.tasks import make_monkey_reference as reference_script

# -- physics ---------------------------------------------------------------------------------
TIMESTEP = 1.0 / 480.0
SUBSTEPS = 8                    # 60 Hz control
SOLVER_ITERATIONS = 4
LS_ITERATIONS = 8
DENSITY = 700.0
JOINT_DAMPING = 0.1
JOINT_ARMATURE = 0.01

# -- body (m) --------------------------------------------------------------------------------
LIMB_RADIUS = 0.03
CHEST = 0.10                    # the torso's upper half: root (abdomen joint) to shoulders
PELVIS = 0.10                   # its lower half: abdomen joint to hips
UPPER_ARM = 0.20
FOREARM = 0.20
THIGH = 0.12
SHIN = 0.12
FOOT = 0.06
HEAD_RADIUS = 0.065             # head top 0.26 above the root, feet 0.37 below: 0.63 tall
SHOULDER_Y = 0.16
HIP_Y = 0.06
BAR_RADIUS = 0.02               # the shoulder and hip cross-bars
HAND_RADIUS = 0.02              # 4 cm spheres
HAND_MASS = 0.4
HAND_OFFSET = 0.04              # hand centre beyond the wrist joint, along the forearm
REACH = UPPER_ARM + FOREARM + HAND_OFFSET

# -- joints and PD control ----------------------------------------------------------------------
HANDS = ("left", "right")
JOINTS = ("abdomen_y",
          "left_hip_y", "left_knee", "left_ankle", "right_hip_y", "right_knee", "right_ankle",
          "left_shoulder_y", "left_elbow_y", "left_wrist",
          "right_shoulder_y", "right_elbow_y", "right_wrist")
GAINS = (21.0, 14.0, 14.0, 7.0, 14.0, 14.0, 7.0, 35.0, 28.0, 0.7, 35.0, 28.0, 0.7)
_RANGE_DEG = {"abdomen": (-30, 30), "hip": (-90, 90), "knee": (0, 150), "ankle": (-60, 60),
              "shoulder": None, "elbow": (0, 150), "wrist": (-45, 45)}
PD_DAMPING = 0.1                # s: torque ∝ clip(target − q − 0.1 q̇, −1, 1)
SPEED_SCALE = 0.1
SPEED_CLIP = 5.0
NUM_JOINTS = len(JOINTS)
ROOT_DOFS = 3                   # slide x, slide z, pitch


def joint_kind(name: str) -> str:
    return name.removeprefix("left_").removeprefix("right_").removesuffix("_y")


def joint_range(name: str) -> tuple[float, float] | None:
    degrees = _RANGE_DEG[joint_kind(name)]
    return None if degrees is None else tuple(math.radians(d) for d in degrees)


def half_ranges() -> np.ndarray:
    """h per joint: half its range, π/2 for the unlimited shoulders."""
    spans = [(r[1] - r[0]) / 2 if (r := joint_range(n)) else math.pi / 2 for n in JOINTS]
    return np.asarray(spans, np.float32)


KNEES = (JOINTS.index("left_knee"), JOINTS.index("right_knee"))
SHOULDERS = (JOINTS.index("left_shoulder_y"), JOINTS.index("right_shoulder_y"))

# -- task --------------------------------------------------------------------------------------
GRAB_DISTANCE = 0.05            # m, hand centre to handhold
MIN_HOLD_STEPS = 15
MAX_HOLD_STEPS = 240
FALL_DEPTH = 0.6                # m below the next handhold: unrecoverable when falling free
REFERENCE_AHEAD = (1, 6, 11, 16, 21, 26)
END_BEFORE_REFERENCE_END = 30   # the episode ends at t ≥ L − 30
HOLD_BONUS = 10.0
KNEE_TARGET = math.radians(110)
POSTURE_LIMIT = 0.7
RESET_ROOT = (0.0, 0.6, 0.0)    # x, z, pitch
RESET_ANKLE = math.radians(-55)   # inside the ±60° range, off its edge
HOLDS = reference_script.hold_positions().astype(np.float32)
HOLD_SPACING = reference_script.HOLD_SPACING
HOLD_RADIUS = 0.03                # drawn only
NUM_HOLDS = len(HOLDS)
STATE_SIZE = 71

COLORS = {"body": (0.55, 0.4, 0.3, 1.0), "hand": (0.25, 0.25, 0.25, 1.0),
          "hold": (0.85, 0.75, 0.2, 1.0)}
CAMERA = "side"
CAMERA_OFFSET = (0.0, -1.6, 0.15)   # from the torso, looking along +y
CAMERA_FOVY = 50.0


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------


def _capsule(body, name: str, start, end, radius: float = LIMB_RADIUS, material="body"):
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[*start, *end],
                  size=[radius, 0, 0], material=material, contype=0, conaffinity=0)


def _hinge(body, name: str):
    limits = joint_range(name)
    body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0],
                   damping=JOINT_DAMPING, armature=JOINT_ARMATURE,
                   limited=mujoco.mjtLimited.mjLIMITED_TRUE if limits
                   else mujoco.mjtLimited.mjLIMITED_FALSE,
                   range=list(limits) if limits else [0.0, 0.0])


def _add_leg(pelvis, side: str, y: float):
    thigh = pelvis.add_body(name=f"{side}_thigh", pos=[0, y, -PELVIS])
    _hinge(thigh, f"{side}_hip_y")
    _capsule(thigh, f"{side}_thigh", (0, 0, 0), (0, 0, -THIGH))
    shin = thigh.add_body(name=f"{side}_shin", pos=[0, 0, -THIGH])
    _hinge(shin, f"{side}_knee")
    _capsule(shin, f"{side}_shin", (0, 0, 0), (0, 0, -SHIN))
    foot = shin.add_body(name=f"{side}_foot", pos=[0, 0, -SHIN])
    _hinge(foot, f"{side}_ankle")
    _capsule(foot, f"{side}_foot", (0, 0, 0), (FOOT, 0, 0))


def _add_arm(torso, side: str, y: float):
    """An arm pointing straight up at zero angles; the hand body's origin is the wrist."""
    upper = torso.add_body(name=f"{side}_upper_arm", pos=[0, y, CHEST])
    _hinge(upper, f"{side}_shoulder_y")
    _capsule(upper, f"{side}_upper_arm", (0, 0, 0), (0, 0, UPPER_ARM))
    forearm = upper.add_body(name=f"{side}_forearm", pos=[0, 0, UPPER_ARM])
    _hinge(forearm, f"{side}_elbow_y")
    _capsule(forearm, f"{side}_forearm", (0, 0, 0), (0, 0, FOREARM))
    hand = forearm.add_body(name=f"{side}_hand", pos=[0, 0, FOREARM])
    _hinge(hand, f"{side}_wrist")
    hand.add_geom(name=f"{side}_hand", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                  size=[HAND_RADIUS, 0, 0], pos=[0, 0, HAND_OFFSET], mass=HAND_MASS,
                  material="hand", contype=0, conaffinity=0)


def _add_gibbon(spec: mujoco.MjSpec):
    torso = spec.worldbody.add_body(name="torso")
    torso.add_joint(name="root_x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0])
    torso.add_joint(name="root_z", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1])
    torso.add_joint(name="root_pitch", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0])
    _capsule(torso, "chest", (0, 0, 0), (0, 0, CHEST))
    _capsule(torso, "shoulders", (0, -SHOULDER_Y, CHEST), (0, SHOULDER_Y, CHEST), BAR_RADIUS)
    torso.add_geom(name="head", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[HEAD_RADIUS, 0, 0],
                   pos=[0, 0, CHEST + LIMB_RADIUS + HEAD_RADIUS], material="body",
                   contype=0, conaffinity=0)
    pelvis = torso.add_body(name="pelvis")
    _hinge(pelvis, "abdomen_y")
    _capsule(pelvis, "pelvis", (0, 0, 0), (0, 0, -PELVIS))
    _capsule(pelvis, "hips", (0, -HIP_Y, -PELVIS), (0, HIP_Y, -PELVIS), BAR_RADIUS)
    for side, sign in zip(HANDS, (1.0, -1.0)):
        _add_leg(pelvis, side, sign * HIP_Y)
    for side, sign in zip(HANDS, (1.0, -1.0)):
        _add_arm(torso, side, sign * SHOULDER_Y)


def _add_handholds_and_anchors(spec: mujoco.MjSpec):
    """Handholds are drawn only; the anchors are massless mocap bodies the hands connect to."""
    for k, pos in enumerate(HOLDS):
        spec.worldbody.add_geom(name=f"hold{k}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                                size=[HOLD_RADIUS, 0, 0], pos=pos.tolist(), material="hold",
                                contype=0, conaffinity=0)
    for side in HANDS:
        spec.worldbody.add_body(name=f"{side}_anchor", mocap=True)
        spec.add_equality(name=f"{side}_grab", type=mujoco.mjtEq.mjEQ_CONNECT,
                          objtype=mujoco.mjtObj.mjOBJ_BODY, name1=f"{side}_hand",
                          name2=f"{side}_anchor", data=[0, 0, HAND_OFFSET] + [0] * 9,
                          active=False)


def build_spec() -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = "gibbon"
    spec.option.timestep = TIMESTEP
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.option.iterations = SOLVER_ITERATIONS
    spec.option.ls_iterations = LS_ITERATIONS
    spec.compiler.degree = False
    spec.default.geom.density = DENSITY
    for name, rgba in COLORS.items():
        spec.add_material(name=name, rgba=rgba)
    _add_gibbon(spec)
    _add_handholds_and_anchors(spec)
    for name, gain in zip(JOINTS, GAINS):
        spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                          gear=[gain, 0, 0, 0, 0, 0], ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
                          ctrlrange=[-1.0, 1.0])
    spec.worldbody.add_camera(name=CAMERA, pos=list(CAMERA_OFFSET), fovy=CAMERA_FOVY,
                              xyaxes=render.look_at_xyaxes(CAMERA_OFFSET,
                                                           (0.0, 0.0, CAMERA_OFFSET[2])))
    return spec


@functools.lru_cache(maxsize=1)
def build_model() -> mujoco.MjModel:
    """The compiled gibbon. Each connect pins the hand centre to its anchor body's origin (the
    compiler would instead keep the two at their qpos0 offset)."""
    model = build_spec().compile()
    model.eq_data[:, 3:6] = 0.0
    return model


# --------------------------------------------------------------------------------------------
# Reset pose
# --------------------------------------------------------------------------------------------


def arm_angles_to(offset_x: float, offset_z: float) -> tuple[float, float]:
    """(shoulder, elbow) that put the hand centre at (offset_x, offset_z) from the shoulder in
    the sagittal plane, torso upright and wrist straight (the elbow bent forward, positive)."""
    distance = math.hypot(offset_x, offset_z)
    lower = FOREARM + HAND_OFFSET
    cos_elbow = (distance ** 2 - UPPER_ARM ** 2 - lower ** 2) / (2 * UPPER_ARM * lower)
    elbow = math.acos(max(-1.0, min(1.0, cos_elbow)))
    # rotation about +y by φ takes +z to (sin φ, cos φ): the hand direction's angle from +z
    direction = math.atan2(offset_x, offset_z)
    inner = math.atan2(lower * math.sin(elbow), UPPER_ARM + lower * math.cos(elbow))
    return direction - inner, elbow


def reset_qpos() -> np.ndarray:
    """Torso at (0, 0.6), upright; knees 110°, ankles −55°; both arms bent so that each hand is
    straight above its shoulder at the handholds' height (the left one on handhold 0)."""
    x, z, pitch = RESET_ROOT
    shoulder, elbow = arm_angles_to(0.0, HOLDS[0, 2] - (z + CHEST))
    angles = {"left_knee": KNEE_TARGET, "right_knee": KNEE_TARGET, "left_ankle": RESET_ANKLE,
              "right_ankle": RESET_ANKLE}
    for side in HANDS:
        angles[f"{side}_shoulder_y"], angles[f"{side}_elbow_y"] = shoulder, elbow
    joints = [angles.get(name, 0.0) for name in JOINTS]
    return np.asarray([x, z, pitch, *joints], np.float32)


# --------------------------------------------------------------------------------------------
# Scene: models and indices
# --------------------------------------------------------------------------------------------


class Scene:
    """The static part of the task: C and MJX models, indices, the reference and ``template``
    (MJX data of the reset pose after C ``mj_forward``, no hand holding)."""

    def __init__(self):
        model = self.mj_model = build_model()
        self.mjx_model = mjx.put_model(model)
        self.torso = model.body("torso").id
        self.hand_bodies = tuple(model.body(f"{side}_hand").id for side in HANDS)
        self.anchor_mocap = tuple(int(model.body_mocapid[model.body(f"{side}_anchor").id])
                                  for side in HANDS)
        self.grab_eq = tuple(model.equality(f"{side}_grab").id for side in HANDS)
        self.hand_offset = np.array([0.0, 0.0, HAND_OFFSET], np.float32)
        self.reference = jnp.asarray(reference_script.load_shipped())
        self.holds = jnp.asarray(HOLDS)
        self.half_range = jnp.asarray(half_ranges())
        data = mujoco.MjData(model)
        data.qpos[:] = reset_qpos()
        mujoco.mj_forward(model, data)
        self.template = mjx.put_data(model, data)

    @property
    def reference_length(self) -> int:
        return int(self.reference.shape[0])


def hand_positions(scene: Scene, data: mjx.Data) -> jax.Array:
    """(2, 3) world positions of the hand centres (left, right), from the data's poses."""
    ids = jnp.asarray(scene.hand_bodies)
    xmat = data.xmat[ids].reshape(-1, 3, 3)
    return data.xpos[ids] + xmat @ jnp.asarray(scene.hand_offset)


def holding(scene: Scene, data: mjx.Data) -> jax.Array:
    """bool (2,): whether each hand's grab constraint is on."""
    return data.eq_active[jnp.asarray(scene.grab_eq)]


def set_grab(scene: Scene, data: mjx.Data, hold: jax.Array, anchors: jax.Array) -> mjx.Data:
    """Grab constraints switched to ``hold`` (bool (2,)) with anchors at ``anchors`` (2, 3)."""
    mocap = data.mocap_pos.at[jnp.asarray(scene.anchor_mocap)].set(anchors)
    active = data.eq_active.at[jnp.asarray(scene.grab_eq)].set(hold)
    return data.replace(mocap_pos=mocap, eq_active=active)


def anchor_positions(scene: Scene, data: mjx.Data) -> jax.Array:
    return data.mocap_pos[jnp.asarray(scene.anchor_mocap)]


# --------------------------------------------------------------------------------------------
# Low-level control
# --------------------------------------------------------------------------------------------


def joint_targets(scene: Scene, data: mjx.Data, offsets: jax.Array) -> jax.Array:
    """q + a·h, fixed for the control step."""
    return data.qpos[ROOT_DOFS:] + offsets * scene.half_range


def pd_error(data: mjx.Data, targets: jax.Array) -> jax.Array:
    """clip(target − q − 0.1 q̇, −1, 1): the motor command (gear = gain gives the torque)."""
    q, qd = data.qpos[ROOT_DOFS:], data.qvel[ROOT_DOFS:]
    return jnp.clip(targets - q - PD_DAMPING * qd, -1.0, 1.0)


def physics_step(scene: Scene, data: mjx.Data, offsets: jax.Array) -> tuple[mjx.Data, jax.Array]:
    """Eight substeps with the PD recomputed on each; poses are then brought up to the new qpos.
    Returns the data and the last substep's PD error."""
    targets = joint_targets(scene, data, offsets)

    def substep(_, carry):
        data, _ = carry
        error = pd_error(data, targets)
        return mjx.step(scene.mjx_model, data.replace(ctrl=error)), error

    data, error = jax.lax.fori_loop(0, SUBSTEPS, substep, (data, jnp.zeros(NUM_JOINTS)))
    return mjx.kinematics(scene.mjx_model, data), error


# --------------------------------------------------------------------------------------------
# Observations
# --------------------------------------------------------------------------------------------


class Raw(NamedTuple):
    """The quantities the state features are computed from; noise is added to all but
    ``grab``."""

    torso: jax.Array           # (3,) position
    hands: jax.Array           # (2, 3) hand centres
    velocity: jax.Array        # (3,) torso world velocity
    roll_pitch: jax.Array      # (2,)
    angles: jax.Array          # (13,) joint angles
    speeds: jax.Array          # (13,) clip(0.1 q̇, −5, 5)
    holds: jax.Array           # (2, 3) handholds k−1 and k
    reference: jax.Array       # (6, 3) reference at t + 1, 6, …, 26
    grab: jax.Array            # (2,) 1.0 where a hand holds


def roll_pitch(xmat: jax.Array) -> jax.Array:
    """Roll and pitch of a rotation matrix (roll-pitch-yaw convention)."""
    xmat = xmat.reshape(3, 3)
    roll = jnp.arctan2(xmat[2, 1], xmat[2, 2])
    pitch = jnp.arcsin(jnp.clip(-xmat[2, 0], -1.0, 1.0))
    return jnp.stack([roll, pitch])


def scaled_speeds(qvel: jax.Array) -> jax.Array:
    return jnp.clip(SPEED_SCALE * qvel[ROOT_DOFS:], -SPEED_CLIP, SPEED_CLIP)


def current_holds(scene: Scene, next_hold: jax.Array) -> jax.Array:
    """Handholds k−1 and k for next handhold k (the last one repeated once all are reached)."""
    k = jnp.minimum(next_hold, NUM_HOLDS - 1)
    return scene.holds[jnp.stack([k - 1, k])]


def raw_quantities(scene: Scene, data: mjx.Data, t: jax.Array, next_hold: jax.Array) -> Raw:
    ahead = jnp.minimum(t + jnp.asarray(REFERENCE_AHEAD), scene.reference_length - 1)
    return Raw(torso=data.xpos[scene.torso], hands=hand_positions(scene, data),
               velocity=jnp.stack([data.qvel[0], 0.0, data.qvel[1]]),
               roll_pitch=roll_pitch(data.xmat[scene.torso]),
               angles=data.qpos[ROOT_DOFS:], speeds=scaled_speeds(data.qvel),
               holds=current_holds(scene, next_hold), reference=scene.reference[ahead],
               grab=holding(scene, data).astype(jnp.float32))


def noise_draw(key: jax.Array, raw: Raw, std: float) -> Raw:
    """N(0, std²) for every raw component but the grab flags (zero there)."""
    leaves, tree = jax.tree.flatten(raw)
    keys = jax.random.split(key, len(leaves))
    noise = [std * jax.random.normal(k, x.shape, jnp.float32) for k, x in zip(keys, leaves)]
    return jax.tree.unflatten(tree, noise)._replace(grab=jnp.zeros_like(raw.grab))


def add(raw: Raw, noise: Raw) -> Raw:
    return jax.tree.map(jnp.add, raw, noise)


def rotate_by_minus_pitch(vectors: jax.Array, pitch: jax.Array) -> jax.Array:
    """(..., 3) vectors turned about y by −pitch (into the torso's heading frame)."""
    c, s = jnp.cos(pitch), jnp.sin(pitch)
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return jnp.stack([c * x - s * z, y, s * x + c * z], axis=-1)


def state_features(raw: Raw) -> jax.Array:
    """The 71-d state (docs/tasks.md §5.7) from raw quantities."""
    pitch = raw.roll_pitch[1]
    holds = rotate_by_minus_pitch(raw.holds - raw.torso, pitch)
    reference = rotate_by_minus_pitch(raw.reference - raw.torso, pitch)
    return jnp.concatenate([
        (jnp.max(raw.hands[:, 2]) - raw.torso[2])[None], raw.velocity, raw.roll_pitch,
        jnp.sin(raw.angles), jnp.cos(raw.angles), raw.speeds, raw.grab,
        holds.reshape(-1), reference.reshape(-1)]).astype(jnp.float32)


def observe(raw: Raw, key: jax.Array, noise_std: float) -> dict:
    noisy = state_features(add(raw, noise_draw(key, raw, noise_std)))
    return {"target": {"noisy_state": noisy}, "privileged": {"state": state_features(raw)}}


# --------------------------------------------------------------------------------------------
# Grabs, progress, reward, endings
# --------------------------------------------------------------------------------------------


class Grip(NamedTuple):
    """The grab state after a control step."""

    hold: jax.Array            # bool (2,)
    steps: jax.Array           # int32 (2,): control steps each hand has held (0 when free)
    anchors: jax.Array         # (2, 3)
    next_hold: jax.Array       # int32: index of the next handhold to reach
    reached: jax.Array         # bool: a free hand came within 5 cm of the next handhold


def update_grip(hands: jax.Array, hold: jax.Array, steps: jax.Array, anchors: jax.Array,
                next_hold: jax.Array, signals: jax.Array, holds: jax.Array) -> Grip:
    """A free hand within 5 cm of the next handhold grabs if its signal is positive (the anchor
    goes to the hand); a holding hand lets go on a negative signal once it has held 15 steps,
    and always at 240. Coming within 5 cm counts as progress whether or not the hand grabs."""
    target = holds[jnp.minimum(next_hold, NUM_HOLDS - 1)]
    near = (jnp.linalg.norm(hands - target, axis=-1) < GRAB_DISTANCE) & ~hold
    near = near & (next_hold < NUM_HOLDS)
    grab = near & (signals > 0)
    held = jnp.where(hold, steps + 1, 0)
    release = hold & (((signals < 0) & (held >= MIN_HOLD_STEPS)) | (held >= MAX_HOLD_STEPS))
    new_hold = (hold & ~release) | grab
    reached = jnp.any(near)
    return Grip(hold=new_hold, steps=jnp.where(new_hold & ~grab, held, 0).astype(jnp.int32),
                anchors=jnp.where(grab[:, None], hands, anchors),
                next_hold=(next_hold + reached).astype(jnp.int32), reached=reached)


def reward_terms(raw: Raw, qvel: jax.Array, hold: jax.Array, next_hold: jax.Array,
                 reference_now: jax.Array, error: jax.Array) -> dict:
    """The exponent's terms (docs/tasks.md §5.7), on the clean state after the step."""
    flying = next_hold % 2                       # the hand that takes handhold k
    in_flight = ~hold[flying] & (next_hold < NUM_HOLDS)
    target = raw.holds[1]
    reach = -0.1 * jnp.sum(jnp.square(raw.hands[flying] - target))
    pitch = jnp.abs(raw.roll_pitch[1])
    shoulder_speed = qvel[ROOT_DOFS + jnp.asarray(SHOULDERS)][flying]
    knees = raw.angles[jnp.asarray(KNEES)]
    return {
        "tracking": -4.0 * jnp.sum(jnp.square(raw.torso - reference_now)),
        "reaching": jnp.where(in_flight, reach, 0.0),
        "posture": jnp.where(pitch >= POSTURE_LIMIT, POSTURE_LIMIT - pitch, 0.0),
        "arm_speed": jnp.where(in_flight, -0.1 * jnp.abs(shoulder_speed), 0.0),
        "knee": -0.1 * jnp.sum(jnp.abs(knees - KNEE_TARGET)),
        "action": -0.01 * (jnp.sum(jnp.square(error)) + jnp.sum(jnp.abs(raw.speeds))),
    }


def endings(scene: Scene, data: mjx.Data, grip: Grip, t: jax.Array) -> dict:
    """The three terminal events: out of reference, every handhold reached, falling free more
    than 0.6 m below the next handhold."""
    target = scene.holds[jnp.minimum(grip.next_hold, NUM_HOLDS - 1)]
    falling = (~jnp.any(grip.hold) & (data.qvel[1] < 0)
               & (data.xpos[scene.torso, 2] < target[2] - FALL_DEPTH))
    return {"out_of_reference": t >= scene.reference_length - END_BEFORE_REFERENCE_END,
            "all_reached": grip.next_hold >= NUM_HOLDS, "fell": falling}


# --------------------------------------------------------------------------------------------
# The task
# --------------------------------------------------------------------------------------------


class NoisyMonkey(Env):
    """A planar gibbon brachiates along eleven handholds seeing only a noisy copy of its
    state; the privileged stream is the clean state."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 1000   # the reference ends every episode first (t ≥ L − 30)
        noise_std: float = 0.05      # σ of the target stream's noise on every raw quantity

    def __init__(self, config: Config):
        if not isinstance(config.episode_length, int) or config.episode_length < 1:
            raise ValueError(f"episode_length must be a positive int, "
                             f"got {config.episode_length!r}")
        if not (isinstance(config.noise_std, (int, float)) and math.isfinite(config.noise_std)
                and config.noise_std >= 0):
            raise ValueError(f"noise_std must be a finite number >= 0, got {config.noise_std!r}")
        self.config = config
        self.scene = Scene()
        self.episode_length = int(config.episode_length)
        self.action_spec = ActionSpec(NUM_JOINTS + len(HANDS))
        self.obs_spec = ObsSpec.from_keys(noisy_state=vector(STATE_SIZE, "target"),
                                          state=vector(STATE_SIZE, "privileged"))
        self._video: dict[tuple[int, int, int], object] = {}

    def sim_state(self, data: mjx.Data, steps: jax.Array, t: jax.Array,
                  next_hold: jax.Array) -> jax.Array:
        """qpos (16), qvel (16), grab flags (2), steps held (2), anchors (6), reference index,
        next handhold: 44."""
        scene = self.scene
        return jnp.concatenate([
            data.qpos, data.qvel, holding(scene, data).astype(jnp.float32),
            steps.astype(jnp.float32), anchor_positions(scene, data).reshape(-1),
            jnp.stack([t, next_hold]).astype(jnp.float32)]).astype(jnp.float32)

    def reset_to(self, qpos: jax.Array, qvel: jax.Array, key: jax.Array) -> EnvState:
        """The state with these joint positions and velocities, the left hand holding where it
        is, the reference at its start and handhold 1 next."""
        scene = self.scene
        data = scene.template.replace(qpos=jnp.asarray(qpos, jnp.float32),
                                      qvel=jnp.asarray(qvel, jnp.float32))
        data = mjx.kinematics(scene.mjx_model, data)
        hands = hand_positions(scene, data)
        data = set_grab(scene, data, jnp.array([True, False]), hands)
        t, next_hold = jnp.zeros((), jnp.int32), jnp.ones((), jnp.int32)
        steps = jnp.zeros(len(HANDS), jnp.int32)
        obs_key, rng = jax.random.split(key)
        raw = raw_quantities(scene, data, t, next_hold)
        info = {"rng": rng, "t": t, "next_hold": next_hold, "hold_steps": steps,
                "sim_state": self.sim_state(data, steps, t, next_hold)}
        metrics = {name: 0.0 for name in ("tracking", "reaching", "posture", "arm_speed", "knee",
                                          "action", "handhold_reached")}
        metrics["max_handholds_grabbed"] = next_hold
        return initial_state(data, observe(raw, obs_key, self.config.noise_std), info, metrics)

    def _reset(self, key):
        """Deterministic pose; the key only seeds the observation noise."""
        scene = self.scene
        return self.reset_to(scene.template.qpos, jnp.zeros(scene.mj_model.nv), key)

    def _step(self, state, action):
        scene = self.scene
        offsets, signals = action[:NUM_JOINTS], action[NUM_JOINTS:]
        data, error = physics_step(scene, state.physics, offsets)
        info = state.info
        grip = update_grip(hand_positions(scene, data), holding(scene, data), info["hold_steps"],
                           anchor_positions(scene, data), info["next_hold"], signals,
                           scene.holds)
        data = set_grab(scene, data, grip.hold, grip.anchors)
        t = info["t"] + 1
        raw = raw_quantities(scene, data, t, grip.next_hold)
        reference_now = scene.reference[jnp.minimum(t, scene.reference_length - 1)]
        terms = reward_terms(raw, data.qvel, grip.hold, grip.next_hold, reference_now, error)
        reward = jnp.exp(sum(terms.values())) + HOLD_BONUS * grip.reached
        ended = endings(scene, data, grip, t)
        obs_key, rng = jax.random.split(info["rng"])
        metrics = {**terms, "handhold_reached": grip.reached,
                   "max_handholds_grabbed": grip.next_hold}
        new_info = {"rng": rng, "t": t, "next_hold": grip.next_hold, "hold_steps": grip.steps,
                    "sim_state": self.sim_state(data, grip.steps, t, grip.next_hold)}
        terminated = ended["out_of_reference"] | ended["all_reached"] | ended["fell"]
        return next_state(state, data, observe(raw, obs_key, self.config.noise_std), reward,
                          terminated, new_info, metrics)

    score_name = "handholds reached"

    def score(self, episode):
        """Handholds reached: the episode's final (= largest) next-handhold index."""
        return episode["max"]["max_handholds_grabbed"]

    # -- evaluation video ----------------------------------------------------------------------

    def render(self, state: EnvState, height: int = 128, width: int = 128) -> jax.Array:
        """uint8 (..., height, width, 3) frame(s) from a side camera that follows the torso
        along x, 2x2 supersampled, for any batch shape of ``state``."""
        batch_ndim = state.physics.qpos.ndim - 1
        key = (int(height), int(width), batch_ndim)
        if key not in self._video:
            self._video[key] = self._video_fn(height, width, batch_ndim)
        return self._video[key](state.physics)

    def _video_fn(self, height: int, width: int, batch_ndim: int):
        scene = self.scene
        config = render.CameraConfig(name=CAMERA, height=height, width=width, supersample=True)
        camera = render.Camera(scene.mj_model, config)
        cam_id = camera.cam_id
        offset = jnp.asarray(CAMERA_OFFSET, jnp.float32)

        def frame(data):
            cam_pos = offset + jnp.stack([data.qpos[0], 0.0, 0.6])
            return camera.render_pose(scene.mjx_model, data, cam_pos,
                                      jnp.asarray(scene.mj_model.cam_mat0[cam_id]))

        for _ in range(batch_ndim):
            frame = jax.vmap(frame)
        return jax.jit(frame)

"""``blind_deaf_piano``: docs/tasks.md §5.3, "Blind & Deaf Piano" (original
``RoboPianist-debug-TwinkleTwinkleRousseau-v0``), where the task, its reward and every departure
from RoboPianist are defined.

Two Shadow Hands play a 7.85 s snippet of Twinkle Twinkle (158 steps at 20 Hz) without seeing the
score or the keys and without hearing the result. Target: ``rh_joints_pos``, ``lh_joints_pos``;
privileged: ``goal`` (note-table rows t..t+10), ``fingering``, ``piano_state``,
``piano_sustain_state``, ``prev_action``, ``prev_reward``.

``build_spec`` assembles the scene with ``mujoco.MjSpec``: the vendored RoboPianist hands (read
through :mod:`envs_mjx.assets`), with the fitted fingertip capsules and forearm boxes stored as
numbers below, and the piano built here. The note tables come from
:mod:`envs_mjx.tasks.piano_music`. The reward terms are pure functions of arrays
(``key_press_reward`` … ``forearm_reward``); ``BlindDeafPiano`` puts them together.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import assets, render
from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, initial_state, next_state, vector
from envs_mjx.tasks import piano_music

# read through envs_mjx.assets, so that SCAFFOLDER_ASSETS points the task at an exported copy
HAND_FILES = {"rh": "robopianist/right_hand.xml", "lh": "robopianist/left_hand.xml"}
GOAL_FILE = "robopianist/" + piano_music.GOAL_FILE.name
FINGERING_FILE = "robopianist/" + piano_music.FINGERING_FILE.name
HANDS = ("rh", "lh")            # the action and the model list the right hand first

PHYSICS_DT = 0.005
CONTROL_DT = piano_music.CONTROL_DT
SUBSTEPS = 10                   # 0.005 s x 10 = 20 Hz
SOLVER_ITERATIONS = 8
LS_ITERATIONS = 8
IMPRATIO = 10.0                 # the hand models' <option impratio>
LOOKAHEAD = 10                  # goal rows after the current one
NUM_KEYS = piano_music.NUM_KEYS
KEY_MARGIN = 5                  # simulated keys beyond the piece's lowest and highest notes

# -- piano: RoboPianist 1.0.10, robopianist/models/piano/piano_constants.py (m, kg, rad) -------
WHITE_KEY_WIDTH = 0.0225
WHITE_KEY_LENGTH = 0.15
WHITE_KEY_HEIGHT = WHITE_KEY_WIDTH
WHITE_KEY_GAP = 0.001
NUM_WHITE_KEYS = 52
BLACK_KEY_WIDTH = 0.01
BLACK_KEY_LENGTH = 0.09
BLACK_KEY_HEIGHT = 0.018
BLACK_KEY_RAISE = 0.0125        # the black key's top above the white key's top
PIANO_LENGTH = NUM_WHITE_KEYS * WHITE_KEY_WIDTH + (NUM_WHITE_KEYS - 1) * WHITE_KEY_GAP
WHITE_KEY_MAX_ANGLE = math.atan(0.01 / WHITE_KEY_LENGTH)      # 10 mm travel at the key's front
BLACK_KEY_MAX_ANGLE = math.atan(0.008 / BLACK_KEY_LENGTH)     # 8 mm
WHITE_KEY_MASS = 0.04
BLACK_KEY_MASS = 0.02
KEY_STIFFNESS = 2.0             # N m / rad
KEY_SPRINGREF = math.radians(-1.0)
KEY_DAMPING = 0.05
KEY_ARMATURE = 0.001
KEY_SOLREF = (2 * PHYSICS_DT, 1.0)   # RoboPianist hardens the keys' contacts to 2 x timestep
BASE_SIZE = (0.05, PIANO_LENGTH / 2, 0.02)
BASE_POS = (-WHITE_KEY_LENGTH / 2 - 0.05 - 0.002, 0.0, 0.02)
PRESSED_WITHIN = 0.00872665     # rad (0.5°): a key this close to its maximum angle is pressed
SUSTAIN_THRESHOLD = 0.5
BLACK_IN_OCTAVE = (0, 1, 0, 0, 1, 0, 1, 0, 0, 1, 0, 1)   # from A: A A# B C C# D D# E F F# G G#

# -- hands: RoboPianist's PianoTask and ShadowHand (robopianist/suite/tasks/base.py,
# robopianist/models/hands/shadow_hand.py) -----------------------------------------------------
FOREARM_POS = {"rh": (0.4, 0.15, 0.13), "lh": (0.4, -0.15, 0.13)}
FOREARM_QUAT = (-0.5, -0.5, 0.5, 0.5)
REMOVED_JOINTS = ("THJ5", "THJ1", "LFJ5")     # the reduced action space
THJ2_RANGE = (0.0, 0.698132)
WRJ2_RANGE = (-0.174533, 0.174533)
FOREARM_STIFFNESS = 300.0                     # kp of both slides' position servos
FOREARM_TY_RANGE = (0.0, 0.06)
HAND_JOINT_ARMATURE = 0.0002                  # the hand models' joint defaults
HAND_JOINT_FRICTIONLOSS = 0.01
FINGERTIPS = ("thdistal", "ffdistal", "mfdistal", "rfdistal", "lfdistal")   # thumb first
FINGERTIP_SITE_Z = {"thdistal": 0.0275}       # else 0.026: the fingertip sites' offsets
FINGERTIP_SITE_DEFAULT_Z = 0.026
# The capsules MuJoCo 3.17 fits to the distal collision meshes (f_distal_pst.obj,
# th_distal_pst.obj, scale 0.001) when their geom type is set to capsule, in the distal body's
# frame: (radius, half-length), position, quaternion.
FINGER_CAPSULE = ((0.00667453, 0.00778349), (-2.39844e-05, 4.20733e-04, 1.76464754e-02),
                  (0.70303584, -0.00094956, 0.0009525, 0.71115314))
THUMB_CAPSULE = ((0.00815824, 0.00784251), (-8.25452e-07, 8.02519e-04, 1.95533731e-02),
                 (0.70715072, -0.00115987, 0.00108412, 0.70706106))
# The bounding box of forearm_collision.obj in the forearm frame: centre, half-sizes.
FOREARM_BOX = ((0.0, 0.0, 0.0914), (0.0747626, 0.0744437, 0.0914))

# Contact selection bits: fingertips (type 1) touch keys (affinity 1); forearms touch forearms.
FINGERTIP_BITS = (1, 0)
KEY_BITS = (0, 1)
FOREARM_BITS = (2, 2)

ENERGY_COEF = 0.005
FINGER_CLOSE = 0.01             # m
KEY_CLOSE = 0.05                # of the key's travel
FOREARM_REWARD = 0.5
VIDEO_CAMERA = "front"


def tolerance(x: jax.Array, lower: float, upper: float, margin: float) -> jax.Array:
    """dm_control's Gaussian tolerance: 1 in [lower, upper], else 0.1^((d / margin)²)."""
    distance = jnp.maximum(lower - x, 0.0) + jnp.maximum(x - upper, 0.0)
    return jnp.where(distance == 0.0, 1.0, 0.1 ** ((distance / margin) ** 2))


# --------------------------------------------------------------------------------------------
# Note tables
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Song:
    goal: np.ndarray            # (T, 89) float32 key-on flags and sustain
    finger_keys: np.ndarray     # (T, 10) int32 key each finger must press, -1 for none

    @property
    def length(self) -> int:
        return self.goal.shape[0]

    def simulated_keys(self) -> tuple[int, int]:
        """The first and last key (inclusive) that are hinged: the piece's range ± 5."""
        played = np.flatnonzero(self.goal[:, :NUM_KEYS].any(axis=0))
        return (max(0, int(played[0]) - KEY_MARGIN),
                min(NUM_KEYS - 1, int(played[-1]) + KEY_MARGIN))


@functools.lru_cache(maxsize=1)
def load_song() -> Song:
    return Song(goal=np.load(assets.path(GOAL_FILE)).astype(np.float32),
                finger_keys=np.load(assets.path(FINGERING_FILE)).astype(np.int32))


def padded(table: np.ndarray, fill) -> np.ndarray:
    """``table`` with LOOKAHEAD + 1 rows of ``fill`` appended: rows t..t+10 exist for every
    step t up to the song's end."""
    pad = np.full((LOOKAHEAD + 1,) + table.shape[1:], fill, table.dtype)
    return np.concatenate([table, pad])


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------


def is_black(key: int) -> bool:
    return bool(BLACK_IN_OCTAVE[key % 12])


def key_y_positions() -> np.ndarray:
    """The y of every key's centre (key 0 = A0 at -y), as RoboPianist lays them out: white keys
    evenly spaced; a black key on the gap after white key w at -L/2 + (w + 1)(width + gap),
    except the lone A#0, centred on its gap (half a gap lower)."""
    pitch = WHITE_KEY_WIDTH + WHITE_KEY_GAP
    y, white = np.zeros(NUM_KEYS), -1
    for key in range(NUM_KEYS):
        if is_black(key):
            y[key] = -PIANO_LENGTH / 2 + (white + 1) * pitch - (WHITE_KEY_GAP / 2 if key == 1
                                                                  else 0.0)
        else:
            white += 1
            y[key] = -PIANO_LENGTH / 2 + WHITE_KEY_WIDTH / 2 + white * pitch
    return y


def key_name(key: int) -> str:
    return f"key{key}"


def _add_piano(spec: mujoco.MjSpec, simulated: tuple[int, int]) -> None:
    box = mujoco.mjtGeom.mjGEOM_BOX
    spec.add_material(name="white_key", rgba=(0.9, 0.9, 0.9, 1.0))
    spec.add_material(name="black_key", rgba=(0.1, 0.1, 0.1, 1.0))
    spec.add_material(name="piano_base", rgba=(0.15, 0.15, 0.15, 1.0))
    spec.worldbody.add_geom(name="piano_base", type=box, size=BASE_SIZE, pos=BASE_POS,
                            material="piano_base", contype=0, conaffinity=0)
    for key, y in enumerate(key_y_positions()):
        black = is_black(key)
        length, width, height = ((BLACK_KEY_LENGTH, BLACK_KEY_WIDTH, BLACK_KEY_HEIGHT) if black
                                 else (WHITE_KEY_LENGTH, WHITE_KEY_WIDTH, WHITE_KEY_HEIGHT))
        x = -WHITE_KEY_LENGTH / 2 + BLACK_KEY_LENGTH / 2 if black else 0.0
        z = (WHITE_KEY_HEIGHT + BLACK_KEY_RAISE - BLACK_KEY_HEIGHT / 2 if black
             else WHITE_KEY_HEIGHT / 2)
        body = spec.worldbody.add_body(name=key_name(key), pos=(x, y, z))
        live = simulated[0] <= key <= simulated[1]
        contype, conaffinity = KEY_BITS if live else (0, 0)
        body.add_geom(name=key_name(key), type=box, size=(length / 2, width / 2, height / 2),
                      mass=BLACK_KEY_MASS if black else WHITE_KEY_MASS,
                      material="black_key" if black else "white_key", contype=contype,
                      conaffinity=conaffinity, solref=KEY_SOLREF)
        if live:
            body.add_joint(name=key_name(key), type=mujoco.mjtJoint.mjJNT_HINGE, axis=(0, 1, 0),
                           pos=(-length / 2, 0, 0), stiffness=KEY_STIFFNESS,
                           springref=KEY_SPRINGREF, damping=KEY_DAMPING, armature=KEY_ARMATURE,
                           range=(0.0, BLACK_KEY_MAX_ANGLE if black else WHITE_KEY_MAX_ANGLE))


def _unprefixed_hand(side: str) -> mujoco.MjSpec:
    """The hand file with its own ``rh_`` / ``lh_`` name prefix removed from every name and name
    reference: attaching adds the prefix back to all of them, materials included, so the two
    hands' names never clash."""
    text = assets.path(HAND_FILES[side]).read_text()
    return mujoco.MjSpec.from_string(text.replace(f'"{side}_', '"'))


def _primitive_collisions(hand: mujoco.MjSpec) -> None:
    """Meshes go; the distal collision meshes become the fitted capsules and the forearm's the
    box; every other geom is visual only (cylinders drawn as capsules)."""
    for geom in list(hand.geoms):
        body = geom.parent.name
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.contype != 0 and body in FINGERTIPS:
            size, pos, quat = THUMB_CAPSULE if body == "thdistal" else FINGER_CAPSULE
            geom.type, geom.meshname = mujoco.mjtGeom.mjGEOM_CAPSULE, ""
            geom.size, geom.pos, geom.quat = (*size, 0.0), pos, quat
            geom.name = f"{body}_tip"
            geom.contype, geom.conaffinity = FINGERTIP_BITS
        elif geom.type == mujoco.mjtGeom.mjGEOM_MESH and geom.contype != 0 and body == "forearm":
            geom.type, geom.meshname = mujoco.mjtGeom.mjGEOM_BOX, ""
            geom.pos, geom.size = FOREARM_BOX
            geom.quat = (1.0, 0.0, 0.0, 0.0)
            geom.name = "forearm_box"
            geom.contype, geom.conaffinity = FOREARM_BITS
        elif geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            hand.delete(geom)
        else:
            if geom.type == mujoco.mjtGeom.mjGEOM_CYLINDER:
                geom.type = mujoco.mjtGeom.mjGEOM_CAPSULE
            geom.contype, geom.conaffinity = 0, 0
    for mesh in list(hand.meshes):
        hand.delete(mesh)
    for geom in hand.geoms:   # the collision class has no colour; grey shows on the dark floor
        if not geom.material:
            geom.material = "gray"


def _reduce_action_space(hand: mujoco.MjSpec) -> None:
    for name in REMOVED_JOINTS:
        hand.delete(hand.actuator(f"A_{name}"))
        hand.delete(hand.joint(name))
    for name, limits in (("THJ2", THJ2_RANGE), ("WRJ2", WRJ2_RANGE)):
        hand.joint(name).range = limits
        hand.actuator(f"A_{name}").ctrlrange = limits


def _add_fingertip_sites(hand: mujoco.MjSpec) -> None:
    for tip in FINGERTIPS:
        z = FINGERTIP_SITE_Z.get(tip, FINGERTIP_SITE_DEFAULT_Z)
        hand.body(tip).add_site(name=f"{tip}_site", pos=(0.0, 0.0, z),
                                type=mujoco.mjtGeom.mjGEOM_SPHERE, size=(0.004, 0, 0), group=4)


def forearm_axes() -> np.ndarray:
    """Rows: the world directions of the forearm frame's x, y, z axes."""
    matrix = np.zeros(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(FOREARM_QUAT, float))
    return matrix.reshape(3, 3).T


def forearm_tx_range(side: str, y_limits: tuple[float, float]) -> tuple[float, float]:
    """The slide range that keeps the forearm's y within ``y_limits``; the slide's axis is the
    forearm's -x, which points along the world's y."""
    direction = -forearm_axes()[0]
    if not np.isclose(abs(direction[1]), 1.0):
        raise RuntimeError(f"forearm_tx is expected to slide along world y, not {direction}")
    ends = sorted((limit - FOREARM_POS[side][1]) / direction[1] for limit in y_limits)
    return float(ends[0]), float(ends[1])


def _add_forearm_slides(hand: mujoco.MjSpec, tx_range: tuple[float, float]) -> None:
    """forearm_tx (the forearm's -x) and forearm_ty (its +z, world up), position servos with
    kp 300 appended after the hand's 17; damping is set critical once the mass is known."""
    forearm = hand.body("forearm")
    for name, axis, limits in (("forearm_tx", (-1, 0, 0), tx_range),
                               ("forearm_ty", (0, 0, 1), FOREARM_TY_RANGE)):
        forearm.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis, range=limits,
                          armature=HAND_JOINT_ARMATURE, frictionloss=HAND_JOINT_FRICTIONLOSS)
        actuator = hand.add_actuator(name=name, target=name,
                                     trntype=mujoco.mjtTrn.mjTRN_JOINT, ctrlrange=limits)
        actuator.set_to_position(kp=FOREARM_STIFFNESS)
    forearm.pos, forearm.quat = FOREARM_POS["rh"], FOREARM_QUAT   # side set by the caller


def _hand_spec(side: str, y_limits: tuple[float, float]) -> mujoco.MjSpec:
    hand = _unprefixed_hand(side)
    _primitive_collisions(hand)
    _reduce_action_space(hand)
    _add_fingertip_sites(hand)
    _add_forearm_slides(hand, forearm_tx_range(side, y_limits))
    hand.body("forearm").pos = FOREARM_POS[side]
    for body in hand.bodies:
        if body.name != "world":
            body.gravcomp = 1.0
    if hand.site("grasp_site") is not None:
        hand.delete(hand.site("grasp_site"))
    return hand


def _critical_forearm_damping(spec: mujoco.MjSpec) -> None:
    """damping = 2 sqrt(M kp), M the slide's diagonal mass-matrix entry (the hand's mass plus
    the armature), as RoboPianist sets it."""
    model = spec.compile()
    for side in HANDS:
        for name in ("forearm_tx", "forearm_ty"):
            mass = model.dof_M0[model.joint(f"{side}_{name}").dofadr[0]]
            spec.joint(f"{side}_{name}").damping = [2.0 * math.sqrt(mass * FOREARM_STIFFNESS), 0, 0]


def build_spec(song: Song, max_geom_pairs: int, max_contact_points: int) -> mujoco.MjSpec:
    simulated = song.simulated_keys()
    spec = mujoco.MjSpec()
    spec.modelname = "blind_deaf_piano"
    spec.compiler.autolimits = True
    spec.compiler.degree = False
    spec.option.timestep = PHYSICS_DT
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.option.iterations = SOLVER_ITERATIONS
    spec.option.ls_iterations = LS_ITERATIONS
    spec.option.impratio = IMPRATIO
    spec.add_material(name="floor", rgba=(0.15, 0.15, 0.15, 1.0))
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=(1, 1, 0.05),
                            material="floor", contype=0, conaffinity=0)
    _add_piano(spec, simulated)
    y = key_y_positions()
    y_limits = (float(y[simulated[0]]), float(y[simulated[1]]))
    for side in HANDS:
        spec.attach(_hand_spec(side, y_limits), prefix=f"{side}_",
                    frame=spec.worldbody.add_frame())
    _critical_forearm_damping(spec)
    # steep enough that the rays to the keys pass above the forearms
    position, target = (0.5, 0.0, 0.8), (0.0, 0.0, 0.02)
    camera = spec.worldbody.add_camera(name=VIDEO_CAMERA, pos=position, fovy=50.0)
    camera.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    camera.alt.xyaxes = render.look_at_xyaxes(position, target)
    if max_geom_pairs:      # no numeric: MJX's broad phase culls nothing
        spec.add_numeric(name="max_geom_pairs", data=[max_geom_pairs])
    spec.add_numeric(name="max_contact_points", data=[max_contact_points])
    return spec


@dataclasses.dataclass(frozen=True)
class SceneIds:
    """Static indices into the model, looked up once by name."""

    key_qpos: np.ndarray        # (44,) qpos address of each simulated key's hinge
    simulated: np.ndarray       # (44,) their key numbers
    key_max: np.ndarray         # (88,) each key's maximum angle (0 for the fixed keys)
    key_geoms: np.ndarray       # (88,) geom id of every key
    hand_qpos: dict             # side -> (23,) qpos addresses of the hand's joints
    hand_actuators: np.ndarray  # (38,) right hand then left hand
    fingertip_sites: np.ndarray  # (10,) right thumb..little, then left
    forearm_boxes: tuple[int, int]


def scene_ids(model: mujoco.MjModel, simulated: tuple[int, int]) -> SceneIds:
    keys = np.arange(simulated[0], simulated[1] + 1)
    joints = [model.joint(key_name(k)).id for k in keys]
    key_max = np.zeros(NUM_KEYS)
    key_max[keys] = model.jnt_range[joints, 1]
    hand_qpos = {side: np.asarray([model.jnt_qposadr[j] for j in range(model.njnt)
                                   if model.joint(j).name.startswith(f"{side}_")])
                 for side in HANDS}
    for side, addresses in hand_qpos.items():
        if len(addresses) != 23:
            raise RuntimeError(f"expected 23 joints on the {side} hand, found {len(addresses)}")
    return SceneIds(
        key_qpos=np.asarray(model.jnt_qposadr[joints]), simulated=keys, key_max=key_max,
        key_geoms=np.asarray([model.geom(key_name(k)).id for k in range(NUM_KEYS)]),
        hand_qpos=hand_qpos, hand_actuators=np.arange(model.nu),
        fingertip_sites=np.asarray([model.site(f"{side}_{tip}_site").id
                                    for side in HANDS for tip in FINGERTIPS]),
        forearm_boxes=(model.geom("rh_forearm_box").id, model.geom("lh_forearm_box").id))


def rest_data(model: mujoco.MjModel) -> mjx.Data:
    """Every episode's first state: the model's rest pose (qpos0, at rest) with the actuators at
    the centres of their ranges (the zero action), after C ``mj_forward``. A constant, so the
    reset compiles to nothing."""
    data = mujoco.MjData(model)
    data.ctrl[:] = model.actuator_ctrlrange.mean(axis=1)
    mujoco.mj_forward(model, data)
    return mjx.put_data(model, data)


# --------------------------------------------------------------------------------------------
# Piano state and reward terms (pure functions of arrays)
# --------------------------------------------------------------------------------------------


def key_angles(ids: SceneIds, qpos: jax.Array) -> jax.Array:
    """(88,) every key's angle, clipped to its range; the fixed keys read 0."""
    angles = jnp.zeros(NUM_KEYS).at[ids.simulated].set(qpos[ids.key_qpos])
    return jnp.clip(angles, 0.0, jnp.asarray(ids.key_max))


def piano_state(ids: SceneIds, angles: jax.Array) -> jax.Array:
    """(88,) angle / maximum angle (0 for the fixed keys)."""
    key_max = np.where(ids.key_max > 0, ids.key_max, 1.0)
    return angles / key_max


def pressed_keys(ids: SceneIds, angles: jax.Array) -> jax.Array:
    """(88,) bool: within 0.5° of the maximum angle (never for the fixed keys)."""
    return (jnp.abs(angles - ids.key_max) <= PRESSED_WITHIN) & (ids.key_max > 0)


def key_press_reward(goal_keys: jax.Array, normalized: jax.Array,
                     pressed: jax.Array) -> jax.Array:
    """0.5 mean tol(1 - state) over the keys due (0 if none) + 0.5 if no other key is down."""
    due = goal_keys > 0
    closeness = tolerance(1.0 - normalized, 0.0, KEY_CLOSE, 10 * KEY_CLOSE)
    mean_due = jnp.sum(jnp.where(due, closeness, 0.0)) / jnp.maximum(jnp.sum(due), 1)
    no_wrong = ~jnp.any(pressed & ~due)
    return 0.5 * mean_due + 0.5 * no_wrong


def sustain_reward(goal_sustain: jax.Array, pedal_down: jax.Array) -> jax.Array:
    return tolerance(goal_sustain - pedal_down, 0.0, KEY_CLOSE, 10 * KEY_CLOSE)


def energy_reward(force: jax.Array, velocity: jax.Array) -> jax.Array:
    return -ENERGY_COEF * jnp.sum(jnp.abs(force) * jnp.abs(velocity))


def key_points(key_centres: jax.Array, key_half_sizes: np.ndarray) -> jax.Array:
    """(88, 3) where a fingertip should press each key: the key centre moved by
    (0.35 hx, 0, 0.5 hz) in world axes (docs/tasks.md §5.3)."""
    offset = np.stack([0.35 * key_half_sizes[:, 0], np.zeros(len(key_half_sizes)),
                       0.5 * key_half_sizes[:, 2]], axis=-1)
    return key_centres + offset


def fingering_reward(finger_keys: jax.Array, fingertips: jax.Array,
                     points: jax.Array) -> jax.Array:
    """Mean over the fingers due (finger_keys >= 0) of tol(|fingertip - key point|; [0, 0.01],
    0.1); 0 when none is due."""
    due = finger_keys >= 0
    target = points[jnp.maximum(finger_keys, 0)]
    distance = jnp.linalg.norm(fingertips - target, axis=-1)
    closeness = tolerance(distance, 0.0, FINGER_CLOSE, 10 * FINGER_CLOSE)
    return jnp.sum(jnp.where(due, closeness, 0.0)) / jnp.maximum(jnp.sum(due), 1)


def forearms_touch(contact_geoms: jax.Array, contact_dist: jax.Array,
                   forearm_boxes: tuple[int, int]) -> jax.Array:
    """Whether any penetrating contact joins the two forearm boxes."""
    a, b = forearm_boxes
    pair = (((contact_geoms[:, 0] == a) & (contact_geoms[:, 1] == b))
            | ((contact_geoms[:, 0] == b) & (contact_geoms[:, 1] == a)))
    return jnp.any(pair & (contact_dist < 0))


def forearm_reward(touching: jax.Array) -> jax.Array:
    return jnp.where(touching, 0.0, FOREARM_REWARD)


def f1_score(true_positives, false_positives, false_negatives) -> jax.Array:
    """2 TP / (2 TP + FP + FN); 1 when there is nothing to find and nothing was pressed."""
    denominator = 2 * true_positives + false_positives + false_negatives
    return jnp.where(denominator > 0, 2 * true_positives / jnp.maximum(denominator, 1), 1.0)


# --------------------------------------------------------------------------------------------
# The task
# --------------------------------------------------------------------------------------------


class BlindDeafPiano(Env):
    """Two Shadow Hands play a song they cannot see or hear (docs/tasks.md §5.3)."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 0          # control steps; 0 = the whole song (158)
        max_geom_pairs: int = 0          # capsule-box pairs MJX's broad phase keeps; 0 = all
        max_contact_points: int = 20     # contacts kept (the deepest)

    def __init__(self, config: Config):
        song = load_song()
        for name, lowest in (("max_geom_pairs", 0), ("max_contact_points", 1)):
            value = getattr(config, name)
            if not isinstance(value, int) or value < lowest:
                raise ValueError(f"{name} must be an int >= {lowest}, got {value!r}")
        if (not isinstance(config.episode_length, int)
                or not 0 <= config.episode_length <= song.length):
            raise ValueError(f"episode_length must be an int in [0, {song.length}] (0 = the "
                             f"whole song), got {config.episode_length!r}")
        self.config = config
        self.song = song
        self.episode_length = config.episode_length or song.length
        self.mj_model = build_spec(song, config.max_geom_pairs,
                                   config.max_contact_points).compile()
        self.mjx_model = mjx.put_model(self.mj_model)
        self.template = rest_data(self.mj_model)
        self.ids = scene_ids(self.mj_model, song.simulated_keys())
        self.goal_rows = jnp.asarray(padded(song.goal, 0.0))
        self.finger_rows = jnp.asarray(padded(song.finger_keys, -1))
        self.key_half_sizes = self.mj_model.geom_size[self.ids.key_geoms]
        low, high = self.mj_model.actuator_ctrlrange.T
        self._ctrl_centre, self._ctrl_half = (high + low) / 2, (high - low) / 2
        self.action_spec = ActionSpec(self.mj_model.nu + 1)
        self.obs_spec = ObsSpec.from_keys(
            lh_joints_pos=vector(23, "target"), rh_joints_pos=vector(23, "target"),
            goal=vector((LOOKAHEAD + 1) * (NUM_KEYS + 1), "privileged"),
            fingering=vector(10, "privileged"), piano_state=vector(NUM_KEYS, "privileged"),
            piano_sustain_state=vector(1, "privileged"),
            prev_action=vector(self.action_spec.size, "privileged"),
            prev_reward=vector(1, "privileged"))
        self._video: dict[tuple[int, int, int], object] = {}

    # -- observation ---------------------------------------------------------------------------

    def goal_at(self, t: jax.Array) -> jax.Array:
        """(11, 89) rows t..t+10 of the note table (zero past the end)."""
        return jax.lax.dynamic_slice_in_dim(self.goal_rows, t, LOOKAHEAD + 1)

    def observe(self, data: mjx.Data, t: jax.Array, sustain_command: jax.Array,
                prev_action: jax.Array, prev_reward: jax.Array) -> dict:
        ids = self.ids
        fingering = (self.finger_rows[t] >= 0).astype(jnp.float32)
        return {
            "target": {f"{side}_joints_pos": data.qpos[ids.hand_qpos[side]].astype(jnp.float32)
                       for side in HANDS},
            "privileged": {
                "goal": self.goal_at(t).reshape(-1),
                "fingering": fingering,
                "piano_state": piano_state(ids, key_angles(ids, data.qpos)).astype(jnp.float32),
                "piano_sustain_state": jnp.reshape(sustain_command, (1,)).astype(jnp.float32),
                "prev_action": prev_action.astype(jnp.float32),
                "prev_reward": jnp.reshape(prev_reward, (1,)).astype(jnp.float32)},
        }

    @staticmethod
    def sim_state(data: mjx.Data, t: jax.Array) -> jax.Array:
        """qpos (90), qvel (90), the step index."""
        return jnp.concatenate([data.qpos, data.qvel, jnp.reshape(t, (1,))]).astype(jnp.float32)

    # -- reset and step ------------------------------------------------------------------------

    def _reset(self, key):
        del key   # deterministic (tasks.md §5.3)
        data = self.template
        t = jnp.zeros((), jnp.int32)
        zero = jnp.zeros((), jnp.float32)
        obs = self.observe(data, t, zero, jnp.zeros(self.action_spec.size), zero)
        counts = {"true_positives": zero, "false_positives": zero, "false_negatives": zero}
        info = {"t": t, "sustain": zero, "key_counts": counts,
                "sim_state": self.sim_state(data, t)}
        metrics = {"key_press_reward": 0.0, "sustain_reward": 0.0, "energy_reward": 0.0,
                   "fingering_reward": 0.0, "forearm_reward": 0.0, "log_f1": 0.0}
        return initial_state(data, obs, info, metrics)

    def ctrl(self, action: jax.Array) -> jax.Array:
        """The hands' actuator targets: centre + a x half-range."""
        return jnp.asarray(self._ctrl_centre + action[:-1] * self._ctrl_half, jnp.float32)

    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        data = data.replace(ctrl=self.ctrl(action))
        return jax.lax.fori_loop(0, SUBSTEPS, lambda _, d: mjx.step(self.mjx_model, d), data)

    def rewards(self, data: mjx.Data, t: jax.Array, pedal_down: jax.Array) -> dict:
        """The five reward terms after a step taken on note-table row ``t``."""
        ids = self.ids
        angles = key_angles(ids, data.qpos)
        goal = self.goal_rows[t]
        points = key_points(data.geom_xpos[ids.key_geoms], self.key_half_sizes)
        contact = data._impl.contact      # MJX keeps contacts with its JAX backend's fields
        touching = forearms_touch(contact.geom, contact.dist, ids.forearm_boxes)
        return {
            "key_press_reward": key_press_reward(goal[:NUM_KEYS], piano_state(ids, angles),
                                                 pressed_keys(ids, angles)),
            "sustain_reward": sustain_reward(goal[NUM_KEYS], pedal_down),
            "energy_reward": energy_reward(data.actuator_force, data._impl.actuator_velocity),
            "fingering_reward": fingering_reward(self.finger_rows[t],
                                                 data.site_xpos[ids.fingertip_sites], points),
            "forearm_reward": forearm_reward(touching),
        }

    def _step(self, state, action):
        t = state.info["t"]
        sustain_command = (action[-1] + 1.0) / 2.0
        pedal_down = (sustain_command >= SUSTAIN_THRESHOLD).astype(jnp.float32)
        data = self.physics_step(state.physics, action)
        terms = self.rewards(data, t, pedal_down)
        reward = sum(terms.values())

        pressed = pressed_keys(self.ids, key_angles(self.ids, data.qpos))
        due = self.goal_rows[t, :NUM_KEYS] > 0
        running = state.info["key_counts"]
        counts = {"true_positives": running["true_positives"] + jnp.sum(pressed & due),
                  "false_positives": running["false_positives"] + jnp.sum(pressed & ~due),
                  "false_negatives": running["false_negatives"] + jnp.sum(~pressed & due)}
        last = t + 1 >= self.episode_length
        f1 = jnp.where(last, f1_score(*counts.values()), 0.0)

        t_next = jnp.minimum(t + 1, self.song.length)
        obs = self.observe(data, t_next, sustain_command, action, reward)
        info = {"t": t_next, "sustain": sustain_command, "key_counts": counts,
                "sim_state": self.sim_state(data, t_next)}
        return next_state(state, data, obs, reward, False, info, {**terms, "log_f1": f1})

    # -- evaluation video ----------------------------------------------------------------------

    def render(self, state: EnvState, height: int = 128, width: int = 128) -> jax.Array:
        """uint8 (..., height, width, 3) frame(s) from the fixed front camera, for any batch
        shape of ``state``."""
        batch_ndim = state.physics.qpos.ndim - 1
        key = (int(height), int(width), batch_ndim)
        if key not in self._video:
            camera = render.Camera(self.mj_model, render.CameraConfig(
                name=VIDEO_CAMERA, height=height, width=width, background=(0.1, 0.1, 0.12)))

            def one(data):
                data = mjx.kinematics(self.mjx_model, data)
                return camera(self.mjx_model, mjx.camlight(self.mjx_model, data))

            for _ in range(batch_ndim):
                one = jax.vmap(one)
            self._video[key] = jax.jit(one)
        return self._video[key](state.physics)

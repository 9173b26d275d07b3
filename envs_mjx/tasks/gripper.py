"""Shared scene, gripper, camera and reward code of the arm tasks ``blind_pick``,
``wrist_pick_place`` and ``occluded_pick_place`` (docs/tasks.md §5.1, "Blind Pick", and §5.8,
"Pick-and-place tasks: what they share", where the gripper-only model and its choices are
defined).

``fetch_gripper`` reads the Fetch gripper's numbers from gymnasium-robotics' files (never imported
as a package); ``scene_xml`` writes the scene as MJCF around them (the pick-and-place scene adds
the wall and the bin on a mocap body); ``GripperTask`` is the env the three tasks subclass.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import xml.etree.ElementTree as ET
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import assets, render
from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, image, initial_state, next_state
from envs_mjx.core import vector

# --------------------------------------------------------------------------------------------
# Constants of the scene (docs/tasks.md §5.1, §5.8)
# --------------------------------------------------------------------------------------------

TIMESTEP = 0.002
SUBSTEPS = 20                     # 25 Hz control
CONTROL_DT = TIMESTEP * SUBSTEPS  # 0.04 s; also the velocity scale of robot_state
MOVE_SCALE = 0.05                 # metres of mocap motion per unit action
GRIPPER_QUAT = (0.70710678, 0.0, 0.70710678, 0.0)  # (1, 0, 1, 0) normalised: fingers point down
GRIP_START = (1.342, 0.749, 0.535)                  # grip site at reset
TABLE_CENTER = (1.3, 0.75, 0.2)
TABLE_TOP = 0.4
CUBE_HALF = 0.025
CUBE_MASS = 2.0
CUBE_START_XY = (1.30, 0.75)
CUBE_RANGE = 0.07                 # cube xy = CUBE_START_XY + U(-0.07, 0.07)^2
LOOK_AT = (1.3, 0.75, 0.42)       # every fixed camera looks here
WALL_CENTER = (1.50, 0.75, 0.45)
WALL_HALF = (0.05, 0.4, 0.05)
BIN_HALF = (0.05, 0.05, 0.003)
BIN_CENTER = (1.5, 0.75, 0.5 + 0.003)  # a thin box resting on the wall top
BIN_RANGE = 0.05                  # bin y offset U(-0.05, 0.05)
# Decision (docs/tasks.md §5.1): the wrist camera sits this far above the fingertip midpoint,
# looking down. With 7.7 cm fingers it is then 2.3 cm above the fingers' upper ends: open fingers
# are out of view (the table between them is seen), closed fingers fill the view but for the gap
# between them, and a grasped cube fills it completely. blind_pick keeps it: its wrist camera is
# privileged and is meant to see between the fingers. The pick-and-place tasks mount it higher
# (pick_place.PICK_PLACE_WRIST_CAMERA_HEIGHT), because their wrist view must show the bin while the
# cube is carried. Config.wrist_camera_height changes it per task.
WRIST_CAMERA_HEIGHT = 0.10

COLORS = {
    "floor": (0.25, 0.25, 0.27, 1.0),
    "table": (0.85, 0.85, 0.82, 1.0),
    "cube": (0.85, 0.15, 0.12, 1.0),
    "palm": (0.086, 0.506, 0.767, 1.0),   # the Fetch "blue" class
    "finger": (0.356, 0.361, 0.376, 1.0),  # the Fetch "grey" class
    "wall": (0.55, 0.40, 0.25, 1.0),
    "bin": (0.15, 0.65, 0.25, 1.0),
}


@dataclasses.dataclass(frozen=True)
class CameraPose:
    """A fixed camera: position, the point it looks at, vertical field of view (degrees)."""

    pos: tuple[float, float, float]
    look_at: tuple[float, float, float] = LOOK_AT
    fovy: float = 50.0


BLIND_PICK_CAMERAS = {
    "camera_front": CameraPose((1.7, 0.75, 0.5)),
    "camera_side": CameraPose((1.3, 0.4, 0.5)),
}
PICK_PLACE_CAMERAS = {
    # Behind the wall: sees the bin, not the cube. Deviation: the recorded z 0.60 lets the camera
    # see over the wall's far top edge (x 1.45, z 0.50) onto the top face of a cube whose
    # centre is at x < 1.30 (half the reset range: a 1-2 pixel strip). At z 0.56 the far top edge
    # of the farthest reset cube (x 1.205, z 0.45) lies 8 mm below the sight line over the wall.
    "camera_front": CameraPose((1.8, 0.75, 0.56)),
    "camera_side": CameraPose((1.3, 0.4, 0.5)),
    "camera_behind": CameraPose((1.0, 0.75, 0.55)),  # on the robot's side
}
# For evaluation videos only (Env.render); not an observation.
OVERVIEW_CAMERA = CameraPose((1.95, 0.2, 0.85), look_at=(1.3, 0.75, 0.45), fovy=45.0)
WRIST_CAMERA = "gripper_camera_rgb"
WRIST_FOVY = 45.0


# --------------------------------------------------------------------------------------------
# The Fetch gripper's dimensions, read from gymnasium-robotics' asset files
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class GripperDims:
    finger_half: tuple[float, float, float]   # finger box half sizes (x along the finger)
    finger_body_y: float                      # |y| of each finger body in the gripper frame
    finger_geom_y: float                      # |y| of the finger box in its body, towards centre
    finger_range: tuple[float, float]         # slide range (m); 0 = closed
    finger_mass: float
    finger_inertia: tuple[float, float, float]
    finger_com: tuple[float, float, float]
    finger_armature: float
    finger_damping: float
    finger_friction: tuple[float, float, float]
    finger_solimplimit: tuple[float, float, float]
    finger_solreflimit: tuple[float, float]
    gripper_solref: tuple[float, float]        # contact params of the robot0:fetch class
    gripper_solimp: tuple[float, float, float]
    palm_mass: float
    palm_inertia: tuple[float, float, float]
    palm_com: tuple[float, float, float]
    palm_inertia_quat: tuple[float, float, float, float]
    palm_center: tuple[float, float, float]    # bounding box of gripper_link.stl
    palm_half: tuple[float, float, float]
    grip_site: tuple[float, float, float]
    weld_solref: tuple[float, float]
    weld_solimp: tuple[float, float, float]
    finger_kp: float
    finger_ctrlrange: tuple[float, float]

    @property
    def fingertip_x(self) -> float:
        """Distance along the gripper's x axis (down, in the task pose) to the fingertips."""
        return self.finger_half[0]


def _fetch_asset(relative: str) -> pathlib.Path:
    # Through envs_mjx.assets, so that SCAFFOLDER_ASSETS (an exported copy) works too.
    return assets.path(relative)


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split())


def _find(root: ET.Element, tag: str, name: str, attribute: str = "name") -> ET.Element:
    for element in root.iter(tag):
        if element.get(attribute) == name:
            return element
    raise KeyError(f"no <{tag} {attribute}={name!r}> in the Fetch model")


def _mesh_box(stl: pathlib.Path) -> tuple[tuple, tuple]:
    """Centre and half sizes of a mesh's bounding box in the frame of the geom that uses it
    (MuJoCo recentres the vertices on the mesh's inertial frame; the compiled geom pose undoes
    that)."""
    spec = mujoco.MjSpec()
    spec.add_mesh(name="m", file=str(stl))
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="m")
    model = spec.compile()
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, model.geom_quat[0])
    verts = model.mesh_vert @ rotation.reshape(3, 3).T + model.geom_pos[0]
    lo, hi = verts.min(0), verts.max(0)
    return tuple(float(v) for v in (lo + hi) / 2), tuple(float(v) for v in (hi - lo) / 2)


@functools.lru_cache(maxsize=1)
def fetch_gripper() -> GripperDims:
    """The gripper numbers of gymnasium-robotics' Fetch pick-and-place robot."""
    robot = ET.parse(_fetch_asset("fetch/robot.xml")).getroot()
    shared = ET.parse(_fetch_asset("fetch/shared.xml")).getroot()
    place = ET.parse(_fetch_asset("fetch/pick_and_place.xml")).getroot()
    fetch_geom = _find(shared, "default", "robot0:fetch", "class").find("geom")
    gripper_joint = _find(shared, "default", "robot0:fetchGripper", "class").find("joint")
    finger_body = _find(robot, "body", "robot0:r_gripper_finger_link")
    finger_geom = finger_body.find("geom")
    finger_inertial = finger_body.find("inertial")
    link = _find(robot, "body", "robot0:gripper_link")
    link_inertial = link.find("inertial")
    weld = shared.find("equality").find("weld")
    actuator = _find(place, "position", "robot0:r_gripper_finger_joint")
    mesh_file = _find(shared, "mesh", "robot0:gripper_link").get("file")
    palm_center, palm_half = _mesh_box(_fetch_asset(f"stls/fetch/{mesh_file}"))
    return GripperDims(
        finger_half=_floats(finger_geom.get("size")),
        finger_body_y=abs(_floats(finger_body.get("pos"))[1]),
        finger_geom_y=abs(_floats(finger_geom.get("pos"))[1]),
        finger_range=_floats(finger_body.find("joint").get("range")),
        finger_mass=float(finger_inertial.get("mass")),
        finger_inertia=_floats(finger_inertial.get("diaginertia")),
        finger_com=_floats(finger_inertial.get("pos")),
        finger_armature=float(gripper_joint.get("armature")),
        finger_damping=float(gripper_joint.get("damping")),
        finger_friction=_floats(finger_geom.get("friction")),
        finger_solimplimit=_floats(gripper_joint.get("solimplimit")),
        finger_solreflimit=_floats(gripper_joint.get("solreflimit")),
        gripper_solref=_floats(fetch_geom.get("solref")),
        gripper_solimp=_floats(fetch_geom.get("solimp")),
        palm_mass=float(link_inertial.get("mass")),
        palm_inertia=_floats(link_inertial.get("diaginertia")),
        palm_com=_floats(link_inertial.get("pos")),
        palm_inertia_quat=_floats(link_inertial.get("quat")),
        palm_center=palm_center,
        palm_half=palm_half,
        grip_site=_floats(_find(link, "site", "robot0:grip").get("pos")),
        weld_solref=_floats(weld.get("solref")),
        weld_solimp=_floats(weld.get("solimp")),
        finger_kp=float(actuator.get("kp")),
        finger_ctrlrange=_floats(actuator.get("ctrlrange")),
    )


# --------------------------------------------------------------------------------------------
# The scene, authored here as MJCF
# --------------------------------------------------------------------------------------------


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def look_at_xyaxes(pos, target) -> tuple[float, ...]:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` with world z up (MuJoCo
    cameras look along their -z axis, +y is image up)."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return tuple(right) + tuple(up)


def _gripper_xml(g: GripperDims, wrist_camera_height: float) -> str:
    """The free-floating gripper in Fetch's gripper-link frame (x along the fingers)."""
    body_pos = _gripper_start_pos(g)
    finger_common = (f'type="box" size="{_fmt(g.finger_half)}" material="finger" '
                     'contype="0" conaffinity="0"')
    fingers = []
    # Fetch order: the right finger (+y, opens along +y) first, then the left one.
    for side, sign in (("r", 1.0), ("l", -1.0)):
        fingers.append(f"""
      <body name="finger_{side}" pos="0 {sign * g.finger_body_y:.6g} 0" gravcomp="1">
        <inertial pos="{_fmt(g.finger_com)}" mass="{g.finger_mass}"
                  diaginertia="{_fmt(g.finger_inertia)}"/>
        <joint name="finger_{side}" type="slide" axis="0 {sign:g} 0" limited="true"
               range="{_fmt(g.finger_range)}" armature="{g.finger_armature}"
               damping="{g.finger_damping}" solimplimit="{_fmt(g.finger_solimplimit)}"
               solreflimit="{_fmt(g.finger_solreflimit)}"/>
        <geom name="finger_{side}" pos="0 {-sign * g.finger_geom_y:.6g} 0" {finger_common}/>
      </body>""")
    wrist_camera_x = g.fingertip_x - wrist_camera_height
    # Camera -z (view direction) = gripper +x (down); image up = gripper +z (world +x).
    return f"""
    <body name="gripper" pos="{_fmt(body_pos)}" quat="{_fmt(GRIPPER_QUAT)}" gravcomp="1">
      <freejoint name="gripper"/>
      <inertial pos="{_fmt(g.palm_com)}" quat="{_fmt(g.palm_inertia_quat)}"
                mass="{g.palm_mass}" diaginertia="{_fmt(g.palm_inertia)}"/>
      <geom name="palm" type="box" pos="{_fmt(g.palm_center)}" size="{_fmt(g.palm_half)}"
            material="palm" contype="0" conaffinity="0"/>
      <site name="grip" pos="{_fmt(g.grip_site)}" size="0.005"/>
      <camera name="{WRIST_CAMERA}" pos="{wrist_camera_x:.6g} 0 0" xyaxes="0 -1 0 0 0 1"
              fovy="{WRIST_FOVY}"/>{''.join(fingers)}
    </body>"""


def _camera_xml(name: str, pose: CameraPose) -> str:
    return (f'<camera name="{name}" pos="{_fmt(pose.pos)}" '
            f'xyaxes="{_fmt(look_at_xyaxes(pose.pos, pose.look_at))}" fovy="{pose.fovy}"/>')


def _pair(g1: str, g2: str, condim: int, friction, solref, solimp) -> str:
    return (f'<pair geom1="{g1}" geom2="{g2}" condim="{condim}" friction="{_fmt(friction)}" '
            f'solref="{_fmt(solref)}" solimp="{_fmt(solimp)}" margin="0"/>')


def _contact_pairs(g: GripperDims, pick_place: bool) -> str:
    """Explicit pairs only (docs/tasks.md §5.1, §5.8). A pair takes no parameters from its geoms, so
    the values MuJoCo would mix from the two geoms are written out: friction = the larger of each,
    solref/solimp = the mean of the gripper class's and MuJoCo's defaults. Box-box pairs use condim
    4 (one MJX collision group; docs/tasks.md §5.1), the cube-floor pair condim 3."""
    default_friction = (1.0, 1.0, 0.005, 0.0001, 0.0001)
    default_solref, default_solimp = (0.02, 1.0), (0.9, 0.95, 0.001)
    finger_friction = (g.finger_friction[0], g.finger_friction[0], g.finger_friction[1],
                       g.finger_friction[2], g.finger_friction[2])
    grip_solref = tuple((a + b) / 2 for a, b in zip(g.gripper_solref, default_solref))
    grip_solimp = tuple((a + b) / 2 for a, b in zip(g.gripper_solimp, default_solimp))
    cube_obstacles = ["table"] + (["wall", "bin"] if pick_place else [])
    finger_obstacles = ["table"] + (["wall"] if pick_place else [])
    pairs = [_pair(f"finger_{s}", "cube", 4, finger_friction, grip_solref, grip_solimp)
             for s in "rl"]
    pairs += [_pair("cube", o, 4, default_friction, default_solref, default_solimp)
              for o in cube_obstacles]
    pairs.append(_pair("cube", "floor", 3, default_friction, default_solref, default_solimp))
    pairs += [_pair(f"finger_{s}", o, 4, finger_friction, grip_solref, grip_solimp)
              for o in finger_obstacles for s in "rl"]
    return "\n    ".join(pairs)


def _materials_xml() -> str:
    return "\n    ".join(f'<material name="{name}" rgba="{_fmt(rgba)}"/>'
                         for name, rgba in COLORS.items())


def scene_xml(pick_place: bool, wrist_camera_height: float = WRIST_CAMERA_HEIGHT) -> str:
    """MJCF of the blind_pick scene, or (``pick_place``) the pick-and-place scene with the wall
    and the bin (a thin box on a mocap body, so its y offset is per-world data). The wrist camera
    sits ``wrist_camera_height`` above the fingertip midpoint, looking down."""
    g = fetch_gripper()
    table_half = (0.25, 0.4, 0.2) if pick_place else (0.25, 0.35, 0.2)
    fixed = PICK_PLACE_CAMERAS if pick_place else BLIND_PICK_CAMERAS
    cameras = "\n    ".join(_camera_xml(n, p) for n, p in
                            {**fixed, "overview": OVERVIEW_CAMERA}.items())
    solid = 'contype="0" conaffinity="0"'
    extras = ""
    if pick_place:
        extras = f"""
    <geom name="wall" type="box" pos="{_fmt(WALL_CENTER)}" size="{_fmt(WALL_HALF)}"
          material="wall" {solid}/>
    <body name="bin" mocap="true" pos="{_fmt(BIN_CENTER)}">
      <geom name="bin" type="box" size="{_fmt(BIN_HALF)}" material="bin" {solid}/>
    </body>"""
    return f"""<mujoco model="{'pick_place' if pick_place else 'blind_pick'}">
  <option timestep="{TIMESTEP}" iterations="4" ls_iterations="8" solver="Newton"
          cone="pyramidal" integrator="Euler"/>
  <asset>
    {_materials_xml()}
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" material="floor" {solid}/>
    <geom name="table" type="box" pos="{_fmt(TABLE_CENTER)}" size="{_fmt(table_half)}"
          material="table" {solid}/>{extras}
    {cameras}
    <body name="mocap" mocap="true" pos="{_fmt(_gripper_start_pos(g))}"
          quat="{_fmt(GRIPPER_QUAT)}"/>{_gripper_xml(g, wrist_camera_height)}
    <body name="cube" pos="{CUBE_START_XY[0]} {CUBE_START_XY[1]} {TABLE_TOP + CUBE_HALF}">
      <joint name="cube" type="free" damping="0.01"/>
      <geom name="cube" type="box" size="{_fmt([CUBE_HALF] * 3)}" mass="{CUBE_MASS}"
            material="cube" {solid}/>
    </body>
  </worldbody>
  <contact>
    {_contact_pairs(g, pick_place)}
  </contact>
  <equality>
    <weld body1="mocap" body2="gripper" relpose="0 0 0 1 0 0 0"
          solref="{_fmt(g.weld_solref)}" solimp="{_fmt(g.weld_solimp)}"/>
  </equality>
  <actuator>
    <position name="finger_r" joint="finger_r" kp="{g.finger_kp}" ctrllimited="true"
              ctrlrange="{_fmt(g.finger_ctrlrange)}"/>
    <position name="finger_l" joint="finger_l" kp="{g.finger_kp}" ctrllimited="true"
              ctrlrange="{_fmt(g.finger_ctrlrange)}"/>
  </actuator>
</mujoco>
"""


def _rotate(quat, vec) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(vec, float), np.asarray(quat, float))
    return out


def _gripper_start_pos(g: GripperDims) -> np.ndarray:
    """Gripper-body position that puts the grip site at GRIP_START."""
    return np.asarray(GRIP_START) + _rotate(GRIPPER_QUAT, -np.asarray(g.grip_site))


@functools.lru_cache(maxsize=4)
def build_model(pick_place: bool,
                wrist_camera_height: float = WRIST_CAMERA_HEIGHT) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(scene_xml(pick_place, wrist_camera_height))


# --------------------------------------------------------------------------------------------
# Physics: the compiled scene, actions, substeps, sensors
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SceneIds:
    """Static indices into the model, looked up once by name."""

    grip_site: int
    gripper_body: int
    gripper_root: int         # the gripper's root body (its subtree holds the fingers)
    cube_body: int
    cube_qpos: int
    finger_qpos: tuple[int, int]
    finger_dof: tuple[int, int]
    finger_geoms: tuple[int, int]
    cube_geom: int
    gripper_mocap: int
    bin_mocap: int | None


def scene_ids(model: mujoco.MjModel) -> SceneIds:
    def joint(name):
        return model.joint(name).id

    bin_mocap = None
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "bin") >= 0:
        bin_mocap = int(model.body_mocapid[model.body("bin").id])
    return SceneIds(
        grip_site=model.site("grip").id,
        gripper_body=model.body("gripper").id,
        gripper_root=int(model.body_rootid[model.body("gripper").id]),
        cube_body=model.body("cube").id,
        cube_qpos=int(model.jnt_qposadr[joint("cube")]),
        finger_qpos=tuple(int(model.jnt_qposadr[joint(f"finger_{s}")]) for s in "rl"),
        finger_dof=tuple(int(model.jnt_dofadr[joint(f"finger_{s}")]) for s in "rl"),
        finger_geoms=tuple(model.geom(f"finger_{s}").id for s in "rl"),
        cube_geom=model.geom("cube").id,
        gripper_mocap=int(model.body_mocapid[model.body("mocap").id]),
        bin_mocap=bin_mocap,
    )


class Scene:
    """The static part of an arm task: C and MJX models, indices, and ``template``, the MJX data
    of the nominal start state (cube at CUBE_START_XY, bin centred) after C ``mj_forward``."""

    def __init__(self, pick_place: bool, wrist_camera_height: float = WRIST_CAMERA_HEIGHT):
        self.pick_place = pick_place
        self.mj_model = build_model(pick_place, float(wrist_camera_height))
        self.mjx_model = mjx.put_model(self.mj_model)
        self.ids = scene_ids(self.mj_model)
        mj_data = mujoco.MjData(self.mj_model)
        mujoco.mj_forward(self.mj_model, mj_data)
        self.template = mjx.put_data(self.mj_model, mj_data)
        self.ctrl_range = tuple(fetch_gripper().finger_ctrlrange)


def _translate_body(scene: Scene, data: mjx.Data, body: int, offset: jax.Array) -> mjx.Data:
    geoms = np.nonzero(scene.mj_model.geom_bodyid == body)[0]
    return data.replace(xpos=data.xpos.at[body].add(offset),
                        xipos=data.xipos.at[body].add(offset),
                        geom_xpos=data.geom_xpos.at[geoms].add(offset))


def initial_data(scene: Scene, cube_xy: jax.Array, bin_dy: jax.Array) -> mjx.Data:
    """Gripper in its fixed start pose with closed fingers (Fetch's reset), the cube resting on
    the table at ``cube_xy``, the bin (pick-and-place) shifted by ``bin_dy`` along y.

    Only the cube and the bin differ from the template, and both only translate, so their
    world poses are shifted instead of running ``mjx.forward``: every field the observation and
    the renderer read is then exact (tests compare it with C ``mj_forward``), and reset (run for
    the whole batch whenever one env finishes) costs only its camera images and compiles fast.
    ``mjx.step`` recomputes everything else from qpos at the next substep."""
    ids = scene.ids
    cube_offset = jnp.append(cube_xy - jnp.asarray(CUBE_START_XY), 0.0)
    data = scene.template
    qpos = data.qpos.at[ids.cube_qpos:ids.cube_qpos + 2].set(cube_xy)
    data = _translate_body(scene, data.replace(qpos=qpos), ids.cube_body, cube_offset)
    if ids.bin_mocap is not None:
        bin_offset = jnp.stack([0.0, bin_dy, 0.0])
        data = data.replace(mocap_pos=data.mocap_pos.at[ids.bin_mocap].add(bin_offset))
        data = _translate_body(scene, data, scene.mj_model.body("bin").id, bin_offset)
    return data


def apply_action(scene: Scene, data: mjx.Data, action: jax.Array, low, high) -> mjx.Data:
    """Fetch's control: the mocap target = the gripper's current pose + 0.05 m * a[:3], clipped
    so the grip site stays in the workspace box [low, high]; each finger's position target =
    its position + a[3], clipped to the control range."""
    ids = scene.ids
    grip = data.site_xpos[ids.grip_site]
    delta = jnp.clip(grip + MOVE_SCALE * action[:3], low, high) - grip
    mocap = data.mocap_pos.at[ids.gripper_mocap].set(data.xpos[ids.gripper_body] + delta)
    fingers = data.qpos[jnp.asarray(ids.finger_qpos)]
    ctrl = jnp.clip(fingers + action[3], *scene.ctrl_range)
    return data.replace(mocap_pos=mocap, ctrl=ctrl)


def simulate(scene: Scene, data: mjx.Data) -> mjx.Data:
    """One control step: SUBSTEPS physics steps at fixed control."""
    return jax.lax.fori_loop(0, SUBSTEPS, lambda _, d: mjx.step(scene.mjx_model, d), data)


def grip_position(scene: Scene, data: mjx.Data) -> jax.Array:
    return data.site_xpos[scene.ids.grip_site]


def cube_position(scene: Scene, data: mjx.Data) -> jax.Array:
    return data.xpos[scene.ids.cube_body]


def grip_velocity(scene: Scene, data: mjx.Data) -> jax.Array:
    """World-frame linear velocity of the grip site, computed like C ``mj_objectVelocity`` (which
    Fetch's observation uses): the gripper's spatial velocity ``cvel`` (angular, linear; taken at
    the centre of mass of its subtree) moved to the site. Like ``site_xpos`` it comes from the
    last substep's kinematics pass."""
    ids = scene.ids
    omega, linear = data.cvel[ids.gripper_body, :3], data.cvel[ids.gripper_body, 3:]
    offset = data.site_xpos[ids.grip_site] - data.subtree_com[ids.gripper_root]
    return linear + jnp.cross(omega, offset)


def robot_state(scene: Scene, data: mjx.Data) -> jax.Array:
    """The 10-d ``robot_state``: grip position, grip velocity * dt, finger positions, finger
    velocities * dt (Fetch's observation without the object terms)."""
    ids = scene.ids
    fingers = data.qpos[jnp.asarray(ids.finger_qpos)]
    finger_vel = data.qvel[jnp.asarray(ids.finger_dof)]
    return jnp.concatenate([grip_position(scene, data), grip_velocity(scene, data) * CONTROL_DT,
                            fingers, finger_vel * CONTROL_DT]).astype(jnp.float32)


def touch(scene: Scene, data: mjx.Data) -> jax.Array:
    """Per finger (right, left): 1 when any penetrating contact joins that finger and the cube
    (computed from ``d.contact``; MJX has no contact sensors)."""
    contact = data._impl.contact
    geom1, geom2 = contact.geom[:, 0], contact.geom[:, 1]
    cube = scene.ids.cube_geom
    touching = contact.dist < 0

    def finger_touch(finger):
        pair = ((geom1 == finger) & (geom2 == cube)) | ((geom1 == cube) & (geom2 == finger))
        return jnp.any(pair & touching)

    return jnp.stack([finger_touch(f) for f in scene.ids.finger_geoms]).astype(jnp.float32)


def reach_reward(eef: jax.Array, obj: jax.Array) -> jax.Array:
    """1 - tanh(10 |p_eef - p_obj|): the dense reaching term of every arm task."""
    return 1.0 - jnp.tanh(10.0 * jnp.linalg.norm(eef - obj))


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


def camera_config(name: str, size: int, height: int | None = None) -> render.CameraConfig:
    """The renderer's config for one of the scene's cameras. The wrist camera sits inside the
    palm box, so the gripper body (the palm only; the fingers are child bodies) is left out."""
    exclude = ("gripper",) if name == WRIST_CAMERA else ()
    return render.CameraConfig(name=name, height=height or size, width=size,
                               exclude_bodies=exclude)


def make_cameras(model: mujoco.MjModel, names, size: int) -> dict[str, render.Camera]:
    return {name: render.Camera(model, camera_config(name, size)) for name in names}


# --------------------------------------------------------------------------------------------
# The task base class
# --------------------------------------------------------------------------------------------


class GripperTask(Env):
    """What the three arm tasks share: scene, action, robot_state / touch, cameras, reset.

    Subclasses set ``pick_place`` and ``workspace_high`` and implement ``camera_streams``
    (which cameras go to which stream), ``task_info`` (task variables at reset), ``reward``
    and ``sim_state``. ``config.render_cameras=False`` fills every image key with zeros instead
    of rendering (for cheap state-only tests and debugging; never for training).
    """

    pick_place: bool = False
    workspace_low = (1.1, 0.44, 0.42)
    workspace_high = (1.5, 1.05, 0.70)

    def __init__(self, config):
        _check_config(config)
        self.config = config
        self.scene = Scene(self.pick_place, config.wrist_camera_height)
        self.episode_length = int(config.episode_length)
        self.action_spec = ActionSpec(4)
        self.target_cameras, self.privileged_cameras = self.camera_streams()
        size = int(config.image_size)
        images = {**{n: image(size, size, "target") for n in self.target_cameras},
                  **{n: image(size, size, "privileged") for n in self.privileged_cameras}}
        self.obs_spec = ObsSpec.from_keys(robot_state=vector(10, "target"),
                                          touch=vector(2, "target"), **images)
        self.cameras = (make_cameras(self.scene.mj_model, images, size)
                        if config.render_cameras else {})
        self._overview: dict[tuple[int, int, int], Callable] = {}   # jitted, per size

    # -- hooks ---------------------------------------------------------------------------------

    def camera_streams(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        raise NotImplementedError

    def task_info(self, data: mjx.Data) -> dict:
        return {}

    def reward(self, state: EnvState, data: mjx.Data, touching: jax.Array):
        """(reward, terminated, task info, metrics) on arriving at ``data`` from ``state``."""
        raise NotImplementedError

    def sim_state(self, data: mjx.Data, info: dict) -> jax.Array:
        raise NotImplementedError

    def initial_metrics(self) -> dict:
        raise NotImplementedError

    # -- observation ---------------------------------------------------------------------------

    def images(self, data: mjx.Data) -> dict[str, jax.Array]:
        if not self.config.render_cameras:
            return {name: jnp.zeros(spec.shape, spec.dtype) for _, name, spec
                    in self.obs_spec.items() if spec.kind == "image"}
        return render.render_cameras(self.cameras, self.scene.mjx_model, data)

    def observe(self, data: mjx.Data, touching: jax.Array) -> dict:
        images = self.images(data)
        target = {"robot_state": robot_state(self.scene, data), "touch": touching,
                  **{n: images[n] for n in self.target_cameras}}
        return {"target": target, "privileged": {n: images[n] for n in self.privileged_cameras}}

    # -- reset and step ------------------------------------------------------------------------

    def reset_to(self, cube_xy: jax.Array, bin_dy: jax.Array = 0.0) -> EnvState:
        """The start state with the cube at ``cube_xy`` and the bin shifted by ``bin_dy``."""
        data = initial_data(self.scene, jnp.asarray(cube_xy, jnp.float32),
                            jnp.asarray(bin_dy, jnp.float32))
        touching = touch(self.scene, data)
        info = self.task_info(data)
        info["sim_state"] = self.sim_state(data, info)
        return initial_state(data, self.observe(data, touching), info, self.initial_metrics())

    def _reset(self, key):
        cube_key, bin_key = jax.random.split(key)
        cube_xy = jnp.asarray(CUBE_START_XY) + jax.random.uniform(
            cube_key, (2,), minval=-CUBE_RANGE, maxval=CUBE_RANGE)
        bin_dy = (jax.random.uniform(bin_key, (), minval=-BIN_RANGE, maxval=BIN_RANGE)
                  if self.pick_place else 0.0)
        return self.reset_to(cube_xy, bin_dy)

    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        data = apply_action(self.scene, data, action, jnp.asarray(self.workspace_low),
                            jnp.asarray(self.workspace_high))
        return simulate(self.scene, data)

    def _step(self, state, action):
        data = self.physics_step(state.physics, action)
        touching = touch(self.scene, data)
        reward, terminated, info, metrics = self.reward(state, data, touching)
        info["sim_state"] = self.sim_state(data, info)
        return next_state(state, data, self.observe(data, touching), reward, terminated,
                          info, metrics)

    # -- evaluation video ----------------------------------------------------------------------

    def render(self, state: EnvState, height: int = 128, width: int = 128) -> jax.Array:
        """uint8 (..., height, width, 3) frame(s) from a fixed overview camera (not an
        observation, 2x2 supersampled), for any batch shape of ``state``."""
        batch_ndim = state.physics.qpos.ndim - 1
        key = (int(height), int(width), batch_ndim)
        if key not in self._overview:
            config = dataclasses.replace(camera_config("overview", width, height),
                                         supersample=True)
            camera = functools.partial(render.Camera(self.scene.mj_model, config),
                                       self.scene.mjx_model)
            for _ in range(batch_ndim):
                camera = jax.vmap(camera)
            self._overview[key] = jax.jit(camera)
        return self._overview[key](state.physics)


def _check_config(config) -> None:
    if not isinstance(config.image_size, int) or config.image_size < 1:
        raise ValueError(f"image_size must be a positive int, got {config.image_size!r}")
    if not isinstance(config.episode_length, int) or config.episode_length < 1:
        raise ValueError(f"episode_length must be a positive int, got {config.episode_length!r}")
    lowest = fetch_gripper().fingertip_x * 2   # the finger boxes' length: stay above them
    if not lowest < config.wrist_camera_height <= 0.5:
        raise ValueError(f"wrist_camera_height must be in ({lowest:.3f}, 0.5] m above the "
                         f"fingertips, got {config.wrist_camera_height!r}")

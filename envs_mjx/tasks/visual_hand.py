"""``visual_cube`` and ``visual_pen``: docs/tasks.md §5.11-§5.13, "Visual Shadow Hand tasks",
"Visual Pen" and "Visual Cube", where the camera, the colouring and the departures from the
original image tasks are defined.

The blind hand tasks (§5.4-§5.6) with a 64 x 64 top-down camera in the target stream. Target:
``observation`` (48, no initial object state), ``desired_goal``, ``camera_hand``; privileged:
``object`` and ``touch``, as the blind tasks.

``_VisualHand`` is mixed in before ``BlindCube`` / ``BlindPen``: its ``edit_spec`` adds the
massless, collision-free colour geoms (``mark_cube``, ``mark_pen``) and makes the floor opaque,
so the physics and the reset bank (``reset_bank_tag``) stay the blind task's. Bank states enter as
qpos on fresh data, so ``start_from`` computes the kinematics before the first image.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import render
from envs_mjx.core import EnvState, ObsSpec, image, vector
from envs_mjx.tasks import shadow_hand
from envs_mjx.tasks.blind_cube import BlindCube
from envs_mjx.tasks.blind_pen import BlindPen

IMAGE_KEY = "camera_hand"
MARKED_BODIES = ("object", "target")  # the object and its goal copy look alike
PLATE_HALF_THICKNESS = 0.0005  # m; plates sit this far proud of the surface below them
# Cube faces, named by outward axis and sign, in the order (+x, -x, +y, -y, +z, -z).
FACE_COLOURS = ((0.90, 0.15, 0.15), (0.15, 0.70, 0.20), (0.15, 0.30, 0.90),
                (0.95, 0.85, 0.10), (0.80, 0.20, 0.80), (1.00, 0.55, 0.10))
MARKER_COLOUR = (1.0, 1.0, 1.0)
MARKER_HALF_SIZE = 0.007  # m, square
MARKER_OFFSET = 0.01  # m from the face centre along both in-face axes (off-centre: no symmetry)
PEN_END_COLOURS = ((0.90, 0.15, 0.15), (0.15, 0.30, 0.90))  # the +z end, the -z end
PEN_END_LENGTH = 0.04  # m of the pen's axis each coloured end covers
PEN_END_RADIUS_GAIN = 0.0005  # m added to the pen's radius, so the ends cover it
FLOOR_RGBA = (0.2, 0.2, 0.2, 1.0)  # the scene's floor material, made opaque


def _add_visual_box(body, name: str, pos, half_size, rgba) -> None:
    """A box drawn by the renderer only: no collision, no mass, no material (so ``rgba``
    colours it)."""
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=half_size,
                  rgba=(*rgba, 1.0), contype=0, conaffinity=0, density=0.0, group=2)


def cube_plates(half: float) -> list[tuple[str, np.ndarray, np.ndarray, tuple]]:
    """(name, position, half-size, rgb) of each face's colour plate and marker plate, in the
    frame of a cube of half-size ``half``. A marker sits at +MARKER_OFFSET along both in-face
    axes, so a rotation of the cube moves some marker, or brings another face colour up."""
    plates = []
    for face, colour in enumerate(FACE_COLOURS):
        axis, sign = face // 2, 1.0 - 2.0 * (face % 2)
        in_face = [a for a in range(3) if a != axis]
        # face plates reach over the edges, so no grey shows between two faces
        for kind, lift, extent, rgb in (
                ("face", 1, half + 2 * PLATE_HALF_THICKNESS, colour),
                ("marker", 3, MARKER_HALF_SIZE, MARKER_COLOUR)):
            pos, size = np.zeros(3), np.full(3, extent)
            pos[axis] = sign * (half + lift * PLATE_HALF_THICKNESS)
            size[axis] = PLATE_HALF_THICKNESS
            if kind == "marker":
                pos[in_face] = MARKER_OFFSET
            plates.append((f"{kind}{face}", pos, size, rgb))
    return plates


def mark_cube(spec: mujoco.MjSpec) -> None:
    """Colour plates and markers on the cube and on its goal copy."""
    half = float(spec.geom("object").size[0])
    for body_name in MARKED_BODIES:
        body = spec.body(body_name)
        for name, pos, size, rgb in cube_plates(half):
            _add_visual_box(body, f"{body_name}:{name}", pos, size, rgb)


def mark_pen(spec: mujoco.MjSpec) -> None:
    """Coloured end capsules on the pen (a capsule along its body's z) and on its goal copy."""
    radius, half_length = (float(v) for v in spec.geom("object").size[:2])
    end_half = PEN_END_LENGTH / 2
    for body_name in MARKED_BODIES:
        body = spec.body(body_name)
        for sign, rgb, tag in ((1.0, PEN_END_COLOURS[0], "top"), (-1.0, PEN_END_COLOURS[1],
                                                                  "bottom")):
            body.add_geom(name=f"{body_name}:end_{tag}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                          pos=(0.0, 0.0, sign * (half_length - end_half)),
                          size=(radius + PEN_END_RADIUS_GAIN, end_half, 0.0),
                          rgba=(*rgb, 1.0), contype=0, conaffinity=0, density=0.0, group=2)


def opaque_floor(spec: mujoco.MjSpec) -> None:
    spec.material(spec.geom("floor0").material).rgba = FLOOR_RGBA


@dataclasses.dataclass(frozen=True)
class VisualHandConfig(shadow_hand.HandConfig):
    image_size: int = 64
    render_cameras: bool = True  # False: a zero image, no rendering (benchmarks/debugging only)


class _VisualHand:
    """Mixed in before a blind hand task: adds the colouring, the camera and the 48-d
    observation. Subclasses set ``mark_object`` (a spec edit)."""

    mark_object = None  # staticmethod(mark_cube) or staticmethod(mark_pen)

    def __init__(self, config: VisualHandConfig):
        if not isinstance(config.image_size, int) or config.image_size < 1:
            raise ValueError(f"image_size must be a positive int, got {config.image_size!r}")
        super().__init__(config)
        size = config.image_size
        self.obs_spec = ObsSpec.from_keys(
            observation=vector(2 * shadow_hand.ROBOT_JOINTS, "target"),
            desired_goal=vector(7, "target"),
            **{IMAGE_KEY: image(size, size, "target")},
            object=vector(13, "privileged"),
            touch=vector(config.touch_regions, "privileged"))
        self.camera_hand = render.Camera(self.mj_model, render.CameraConfig(
            name=shadow_hand.CAMERA, height=size, width=size))
        self.cameras = {IMAGE_KEY: self.camera_hand}  # by key, as the arm tasks hold theirs

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        self.mark_object(spec)
        opaque_floor(spec)

    def observe(self, data: mjx.Data, touch, initial_object, goal) -> dict:
        """The blind task's streams without the initial object state, plus the image."""
        obs = shadow_hand.observe(self.layout, data.qpos, data.qvel, touch, initial_object, goal)
        robot = obs["target"]["observation"][:2 * shadow_hand.ROBOT_JOINTS]
        obs["target"] = {**obs["target"], "observation": robot, IMAGE_KEY: self.image(data)}
        return obs

    def image(self, data: mjx.Data) -> jax.Array:
        if not self.config.render_cameras:
            return jnp.zeros(self.obs_spec.target[IMAGE_KEY].shape, jnp.uint8)
        return self.camera_hand(self.mjx_model, data)

    def start_from(self, data: mjx.Data, touch, goal) -> EnvState:
        # A bank state enters as qpos on fresh data: geom and camera poses are computed here.
        data = mjx.camlight(self.mjx_model, mjx.kinematics(self.mjx_model, data))
        return super().start_from(data, touch, goal)


class VisualCube(_VisualHand, BlindCube):
    """Spin the cube about z to the goal, seeing both from above (docs/tasks.md §5.13)."""

    mark_object = staticmethod(mark_cube)
    reset_bank_tag = "blindcube"  # the same physics, the same bank

    @dataclasses.dataclass(frozen=True)
    class Config(VisualHandConfig):
        pass


class VisualPen(_VisualHand, BlindPen):
    """Point the pen at the goal, seeing both from above (docs/tasks.md §5.12)."""

    mark_object = staticmethod(mark_pen)
    reset_bank_tag = "blindpen"

    @dataclasses.dataclass(frozen=True)
    class Config(VisualHandConfig):
        pass

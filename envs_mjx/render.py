"""Camera images in pure JAX: one ray per pixel against the scene's primitive geoms.

A :class:`Camera` is built once from a C ``mujoco.MjModel`` and an MJCF ``<camera>`` name. The
constructor does all static work: it picks the render geoms (planes, spheres, capsules and boxes
in the chosen geom groups), sorts them by type and precomputes the unit ray direction of every
pixel centre in the camera frame (MuJoCo's camera looks along -z of its frame with +y up; fovy is
vertical, pixels are square). Calling it on ``(mjx_model, data)`` reads the camera pose from
``data.cam_xpos`` / ``data.cam_xmat`` (so body-mounted cameras move with their body), finds the
nearest hit of every ray and shades it: colour = the hit geom's material rgba if it has a material,
else its ``geom_rgba``; brightness = ambient 0.3 + 0.7 |n . d| (a headlight) with the analytic
surface normal n at the hit point; a fixed background colour on a miss. The result is a uint8
(H, W, 3) image. Everything is jittable and vmappable over ``data``.

Two ways to find the hits give the same answer (tests/test_render.py checks both against C
MuJoCo's ``mj_ray``):

* ``method="mjx"``: ``mujoco.mjx.ray`` vmapped over the pixels, with the render geoms selected by
  a geom-group mask, as docs/tasks.md §3 describes.
* ``method="primitive"`` (the default): the same ray-primitive tests, written here for a whole
  image at once. ``mjx.ray`` transforms every ray into every geom frame with a batched matrix
  product and tests boxes face by face; under ``vmap`` over pixels and worlds that materialises
  arrays of shape (worlds, pixels, geoms, 3) in memory. Here the per-geom work (camera origin in
  the geom frame, camera-to-geom rotation) is done once per geom, the per-pixel work is plain
  broadcast arithmetic that XLA fuses into one kernel ending in a (distance, index) reduction, rays
  are unit length (so the sphere quadratics need no division), spheres are intersected in the
  camera frame, spheres and capsules solve for one root per surface (entry, or exit when the
  camera is inside), and boxes use the slab test.

Both then share one shading step, which recomputes the normal of the nearest hit only.

Besides ``Camera(...)(mjx_model, data)`` and :func:`render_cameras`: ``Camera.render_pose`` renders
from an explicit pose (tracking cameras computed by env code), ``Camera.hits`` returns per-ray
distances, geom ids and normals (occlusion tests), :func:`look_at_xyaxes` authors fixed cameras
and :func:`ensure_material` works around ``mjx.ray``'s failure on models without a material.
Note that after ``mjx.step`` the data's geom and camera poses belong to the state before the
step (MuJoCo computes them in the forward pass that precedes integration); call
``mjx.kinematics`` and ``mjx.camlight`` first if an image must match the new ``qpos`` exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax
from mujoco import mjx

AMBIENT = 0.3
DIFFUSE = 0.7
CHECKER_DARK = 0.6  # the darker checker squares are the plane's colour times this
_MINVAL = mujoco.mjMINVAL

_GeomType = mujoco.mjtGeom
# Render-geom kinds, in the order the geoms are sorted (planes first, ...).
RENDER_TYPES = tuple(int(t) for t in (_GeomType.mjGEOM_PLANE, _GeomType.mjGEOM_SPHERE,
                                       _GeomType.mjGEOM_CAPSULE, _GeomType.mjGEOM_BOX))
_TYPE_NAMES = {int(t): name.removeprefix("mjGEOM_").lower()
               for name, t in _GeomType.__members__.items()}
METHODS = ("primitive", "mjx")


# --------------------------------------------------------------------------------------------
# Configuration and model preparation
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """One camera image: which MJCF camera, what size, which geoms, how it is shaded."""

    name: str                 # an MJCF <camera> name (fixed or body-attached)
    height: int
    width: int
    background: tuple[float, float, float] = (0.55, 0.65, 0.8)   # RGB in [0, 1] on a miss
    geomgroup: tuple[int, ...] | None = None   # geom groups rendered; None = every group (only
                                               # plane/sphere/capsule/box geoms are ever rendered)
    checker: float | None = None   # square size (m) of a two-tone checker on planes; None = off
    supersample: bool = False      # 2x2 rays per pixel, averaged
    method: Literal["primitive", "mjx"] = "primitive"   # how hits are found (module docstring)
    exclude_bodies: tuple[str, ...] = ()   # bodies whose geoms are never rendered (e.g. the body
                                           # a wrist camera sits inside)

    def __post_init__(self):
        for field in ("height", "width"):
            value = getattr(self, field)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"CameraConfig.{field} must be a positive int, got {value!r}")
        if len(self.background) != 3 or not all(0 <= c <= 1 for c in self.background):
            raise ValueError(f"CameraConfig.background must be 3 floats in [0, 1], "
                             f"got {self.background!r}")
        if self.geomgroup is not None:
            bad = [g for g in self.geomgroup if not 0 <= int(g) < mujoco.mjNGROUP]
            if bad or not self.geomgroup:
                raise ValueError(f"CameraConfig.geomgroup must be a non-empty tuple of groups in "
                                 f"0..{mujoco.mjNGROUP - 1} (or None for all), "
                                 f"got {self.geomgroup!r}")
        if self.checker is not None and not self.checker > 0:
            raise ValueError(f"CameraConfig.checker must be a positive size in metres or None, "
                             f"got {self.checker!r}")
        if self.method not in METHODS:
            raise ValueError(f"CameraConfig.method must be one of {METHODS}, got {self.method!r}")

    @property
    def ray_grid(self) -> tuple[int, int]:
        """Rows and columns of rays: the image size, doubled when supersampling."""
        scale = 2 if self.supersample else 1
        return self.height * scale, self.width * scale


def ensure_material(spec_or_model):
    """Guarantee at least one ``<material>``: ``mjx.ray`` cannot trace a model without one.

    An ``MjSpec`` gets an unused white material named ``render_default`` if it has none and is
    returned (changed in place; compile it afterwards). An ``MjModel`` is returned unchanged if it
    has a material; a compiled model cannot gain one, so a model without any is an error. Adding an
    unused material changes no geom's colour.
    """
    if isinstance(spec_or_model, mujoco.MjSpec):
        if not spec_or_model.materials:
            spec_or_model.add_material(name="render_default", rgba=[1.0, 1.0, 1.0, 1.0])
        return spec_or_model
    if isinstance(spec_or_model, mujoco.MjModel):
        if spec_or_model.nmat == 0:
            raise ValueError(
                "this MjModel declares no <material>, which mjx.ray cannot trace; build it from "
                "an MjSpec and call ensure_material(spec) before spec.compile(), or add a "
                "<material> to the MJCF <asset> section")
        return spec_or_model
    raise TypeError(f"ensure_material takes a mujoco.MjSpec or mujoco.MjModel, "
                    f"got {type(spec_or_model).__name__}")


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> tuple[float, ...]:
    """MJCF ``xyaxes`` of a fixed camera at `pos` looking at `target` with `up` pointing up in
    the image (docs/tasks.md §3: fixed cameras get an explicit orientation, not ``targetbody``)."""
    pos, target, up = (np.asarray(v, np.float64) for v in (pos, target, up))
    back = pos - target  # the camera looks along its -z axis
    if np.linalg.norm(back) == 0:
        raise ValueError(f"camera position and look-at point coincide at {pos.tolist()}")
    z_axis = back / np.linalg.norm(back)
    x_axis = np.cross(up, z_axis)
    if np.linalg.norm(x_axis) < 1e-9:
        raise ValueError(f"the view direction {(-z_axis).tolist()} is parallel to up "
                         f"{up.tolist()}; pass another `up`")
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    return tuple(float(v) for v in np.concatenate([x_axis, y_axis]))


def camera_ray_directions(rows: int, cols: int, fovy_degrees: float) -> np.ndarray:
    """Unit pinhole rays through pixel centres in the camera frame, row-major from the top-left
    pixel: shape (rows * cols, 3). The camera looks along -z with +y up and +x to the right."""
    focal = 0.5 * rows / np.tan(np.deg2rad(fovy_degrees) / 2)
    x = np.arange(cols) + 0.5 - cols / 2
    y = rows / 2 - (np.arange(rows) + 0.5)
    grid = np.stack(np.broadcast_arrays(x[None, :], y[:, None], -focal), axis=-1).reshape(-1, 3)
    return (grid / np.linalg.norm(grid, axis=-1, keepdims=True)).astype(np.float32)


def rotate_rays(dirs_cam: np.ndarray, cam_xmat: jax.Array) -> jax.Array:
    """Camera-frame rays (P, 3) in the world frame, as broadcasts rather than a matmul so that
    the product fuses with its consumers."""
    return sum(dirs_cam[:, j:j + 1] * cam_xmat[:, j] for j in range(3))


def _name_to_id(mj_model: mujoco.MjModel, obj: mujoco.mjtObj, name: str, count: int) -> int:
    index = mujoco.mj_name2id(mj_model, obj, name)
    if index < 0:
        names = [mujoco.mj_id2name(mj_model, obj, i) for i in range(count)]
        kind = obj.name.removeprefix("mjOBJ_").lower()
        raise ValueError(f"no {kind} named {name!r} in the model; valid names: {names}")
    return index


def select_render_geoms(mj_model: mujoco.MjModel, config: CameraConfig) -> np.ndarray:
    """Ids of the geoms this camera renders, sorted by RENDER_TYPES then id.

    A geom is rendered if its type is a render type, its group is selected and its body is not
    excluded. Geoms of other types (meshes, cylinders, ellipsoids, ...) in an explicitly selected
    group are an error: they would silently vanish from the image; give them a primitive proxy in
    the render group (docs/tasks.md §3). Fully transparent geoms are skipped later, at render time.
    """
    types = mj_model.geom_type
    selected = np.ones(mj_model.ngeom, bool)
    if config.geomgroup is not None:
        selected &= np.isin(mj_model.geom_group, np.asarray(config.geomgroup))
    for body in config.exclude_bodies:
        selected &= mj_model.geom_bodyid != _name_to_id(
            mj_model, mujoco.mjtObj.mjOBJ_BODY, body, mj_model.nbody)
    renderable = np.isin(types, np.asarray(RENDER_TYPES))
    unsupported = np.flatnonzero(selected & ~renderable)
    if config.geomgroup is not None and unsupported.size:
        described = [f"{mj_model.geom(int(g)).name or g}:{_TYPE_NAMES[int(types[g])]}"
                     for g in unsupported]
        raise ValueError(
            f"camera {config.name!r}: geom groups {config.geomgroup} contain geoms the renderer "
            f"cannot draw {described}; only plane, sphere, capsule and box are rendered - move "
            f"these out of the render groups and add primitive proxies")
    ids = np.flatnonzero(selected & renderable)
    order = np.argsort([RENDER_TYPES.index(int(types[g])) for g in ids], kind="stable")
    ids = ids[order]
    if ids.size == 0:
        raise ValueError(f"camera {config.name!r} selects no plane/sphere/capsule/box geom "
                         f"(geomgroup={config.geomgroup}, exclude_bodies={config.exclude_bodies})")
    return ids


# --------------------------------------------------------------------------------------------
# Ray-primitive intersection for a whole image (method="primitive")
# --------------------------------------------------------------------------------------------
# Each function takes per-geom arrays (G, ...) for geoms of one type, with `origin` the camera
# position in each geom's frame (G, 3) and `ray` the three components (P, G) of every unit ray in
# every geom's frame. It returns the distance to the first hit at x >= 0, or inf, shape (P, G).
# No matmuls anywhere in the renderer: XLA on GPUs may run float32 dots in TF32 (about 1e-3
# relative error), and tiny batched dots fuse badly; 3x3 products are written as broadcast sums.
# The geometry follows MuJoCo's mj_ray conventions (planes are hit from their +z side only and
# are finite when size > 0; rays that start inside a solid report the exit point).


def _plane_distance(size, origin, ray):
    rx, ry, rz = ray
    facing = rz <= -_MINVAL  # the ray travels towards the plane's front (+z) face
    x = -origin[:, 2] / jnp.where(facing, rz, -1.0)
    valid = facing & (x >= 0)
    for axis, r in ((0, rx), (1, ry)):
        half = size[:, axis]
        valid &= (half <= 0) | (jnp.abs(origin[:, axis] + x * r) <= half)
    return jnp.where(valid, x, jnp.inf)


def _sphere_distance(size, origin, ray):
    b = ray[0] * origin[:, 0] + ray[1] * origin[:, 1] + ray[2] * origin[:, 2]
    c = jnp.sum(origin * origin, axis=-1) - size[:, 0] ** 2
    # one root per ray: the entry, or the exit when the camera is inside (c < 0, per geom)
    det = b * b - c
    x = -b + jnp.where(c < 0, 1.0, -1.0) * jnp.sqrt(jnp.maximum(det, 0.0))
    return jnp.where((det >= _MINVAL) & (x >= 0), x, jnp.inf)


def _capsule_distance(size, origin, ray):
    """One cylinder root and one cap-sphere root per ray. From outside, the first surface is the
    side if the infinite cylinder's entry point lies between the ends, else the cap on the side
    of that entry point (a ray cannot reach the capsule through the cylinder without crossing
    that cap first). From inside (decided per geom), the same holds for the exit point."""
    radius, half = size[:, 0], size[:, 1]
    rx, ry, rz = ray
    px, py, pz = origin[:, 0], origin[:, 1], origin[:, 2]
    axial = pz - jnp.clip(pz, -half, half)
    inside = px * px + py * py + axial * axial < radius**2          # (G,)
    root_sign = jnp.where(inside, 1.0, -1.0)                        # exit or entry root
    # round side: the infinite cylinder, a x^2 + 2 b x + c = 0
    a = rx * rx + ry * ry
    b = rx * px + ry * py
    det = b * b - a * (px * px + py * py - radius**2)
    slanted = a > _MINVAL
    x = (-b + root_sign * jnp.sqrt(jnp.maximum(det, 0.0))) / jnp.where(slanted, a, 1.0)
    z = pz + x * rz
    on_side = slanted & (det >= _MINVAL) & (x >= 0) & (jnp.abs(z) <= half)
    # the cap: at the side of the cylinder root, or for rays along the axis the one they face
    along_axis = jnp.where(inside, 1.0, -1.0) * jnp.sign(rz)
    cap = jnp.where(slanted, jnp.where(z >= 0, 1.0, -1.0), along_axis)
    b_cap = rx * px + ry * py + rz * (pz - cap * half)
    c_cap = px * px + py * py + (pz - cap * half) ** 2 - radius**2
    det_cap = b_cap * b_cap - c_cap
    x_cap = -b_cap + root_sign * jnp.sqrt(jnp.maximum(det_cap, 0.0))
    on_cap = (det_cap >= _MINVAL) & (x_cap >= 0) & ((det >= 0) | ~slanted)
    return jnp.where(on_side, x, jnp.where(on_cap, x_cap, jnp.inf))


def _box_distance(size, origin, ray):
    near, far = -jnp.inf, jnp.inf
    for axis in range(3):
        r = ray[axis]
        inv = 1.0 / jnp.where(r == 0, _MINVAL, r)
        t_low = (-size[:, axis] - origin[:, axis]) * inv
        t_high = (size[:, axis] - origin[:, axis]) * inv
        near = jnp.maximum(near, jnp.minimum(t_low, t_high))
        far = jnp.minimum(far, jnp.maximum(t_low, t_high))
    hit = (near <= far) & (far >= 0)
    return jnp.where(hit, jnp.where(near >= 0, near, far), jnp.inf)


DISTANCE_FNS = (_plane_distance, _sphere_distance, _capsule_distance, _box_distance)


def _nearest(distance: jax.Array, offset: int) -> tuple[jax.Array, jax.Array]:
    """Per ray, the smallest distance over axis 1 and its column + offset, in one reduction."""
    column = lax.broadcasted_iota(jnp.int32, distance.shape, 1) + offset

    def pick(a, b):
        closer = (b[0] < a[0]) | ((b[0] == a[0]) & (b[1] < a[1]))
        return jnp.where(closer, b[0], a[0]), jnp.where(closer, b[1], a[1])

    init = (jnp.array(jnp.inf, distance.dtype), jnp.array(-1, jnp.int32))
    return lax.reduce((distance, column), init, pick, (1,))


def _rays_in_geom_frames(dirs_cam, cam_xmat, geom_xmat):
    """Every camera-frame ray in every geom frame: three (P, G) arrays. Written as broadcasts
    of per-geom 3x3 products (not an einsum over pixels) so that XLA fuses them into the
    intersection arithmetic instead of materialising a (P, G, 3) array."""
    # R_geom^T R_cam, (G, 3, 3)
    cam_to_geom = jnp.sum(geom_xmat[:, :, :, None] * cam_xmat[None, :, None, :], axis=1)
    d0, d1, d2 = dirs_cam[:, 0:1], dirs_cam[:, 1:2], dirs_cam[:, 2:3]
    return tuple(d0 * cam_to_geom[:, i, 0] + d1 * cam_to_geom[:, i, 1] + d2 * cam_to_geom[:, i, 2]
                 for i in range(3))


def primitive_hits(scene, cam_pos, cam_xmat, dirs_cam):
    """Nearest hit of every ray: (distance (P,), render-geom index (P,)), inf and -1 on a miss."""
    best_distance = jnp.full(dirs_cam.shape[:1], jnp.inf)
    best_index = jnp.full(dirs_cam.shape[:1], -1, jnp.int32)
    for kind, (start, stop) in enumerate(scene.type_slices):
        if start == stop:
            continue
        xmat, xpos = scene.xmat[start:stop], scene.xpos[start:stop]
        if RENDER_TYPES[kind] == _GeomType.mjGEOM_SPHERE:
            # rotation-invariant: intersect in the camera frame, no per-pixel rotation at all
            origin = jnp.sum(cam_xmat * (cam_pos - xpos)[:, :, None], axis=1)
            ray = tuple(dirs_cam[:, i:i + 1] for i in range(3))
        else:
            origin = jnp.sum(xmat * (cam_pos - xpos)[:, :, None], axis=1)  # R_geom^T (cam - x)
            ray = _rays_in_geom_frames(dirs_cam, cam_xmat, xmat)
        distance = DISTANCE_FNS[kind](scene.size[start:stop], origin, ray)
        distance = jnp.where(scene.visible[start:stop], distance, jnp.inf)
        nearest, index = _nearest(distance, start)
        closer = nearest < best_distance
        best_distance = jnp.where(closer, nearest, best_distance)
        best_index = jnp.where(closer, index, best_index)
    return best_distance, best_index


# --------------------------------------------------------------------------------------------
# The mjx.ray path (method="mjx")
# --------------------------------------------------------------------------------------------


def mjx_render_model(mjx_model: mjx.Model, render_geoms: np.ndarray) -> mjx.Model:
    """A view of the model for mjx.ray: render geoms in group 0, all others in group 1 (masked
    out), and a placeholder material row when the model has none (mjx.ray indexes mat_rgba with
    geom_matid, which fails on an empty table; no geom refers to the placeholder)."""
    groups = np.ones(mjx_model.ngeom, np.int32)
    groups[render_geoms] = 0
    mjx_model = mjx_model.replace(geom_group=groups)
    if mjx_model.mat_rgba.shape[0] == 0:
        mjx_model = mjx_model.replace(mat_rgba=jnp.ones((1, 4), jnp.float32))
    return mjx_model


def mjx_hits(mjx_model, data, render_geoms, render_index, cam_pos, world_dirs):
    """Nearest hit of every ray via mjx.ray: (distance (P,), render-geom index (P,)), inf / -1
    on a miss. `render_index` maps a model geom id to its render-geom index (or -1)."""
    model = mjx_render_model(mjx_model, render_geoms)

    def one_ray(direction):
        return mjx.ray(model, data, cam_pos, direction, geomgroup=(1, 0))

    distance, geom_id = jax.vmap(one_ray)(world_dirs)
    miss = geom_id < 0
    index = jnp.where(miss, -1, jnp.asarray(render_index)[jnp.maximum(geom_id, 0)])
    return jnp.where(miss, jnp.inf, distance), index


# --------------------------------------------------------------------------------------------
# Shading
# --------------------------------------------------------------------------------------------


class _Scene(NamedTuple):
    """The render geoms' state in one world, sorted by type (see Camera._scene)."""

    xpos: jax.Array         # (G, 3)
    xmat: jax.Array         # (G, 3, 3)
    size: jax.Array         # (G, 3)
    rgb: jax.Array          # (G, 3)
    visible: jax.Array      # (G,) bool: alpha != 0 (mjx.ray's rule)
    kind: np.ndarray        # (G,) index into RENDER_TYPES
    type_slices: tuple      # ((start, stop),) per RENDER_TYPES entry


def local_normals(kind, size, point):
    """Outward unit normals (3 arrays (P,)) at points `point` (3 arrays (P,)) on geoms of `kind`
    (P,) with sizes `size` (3 arrays), all in the geom frame."""
    px, py, pz = point
    # capsule: away from the nearest point of the axis segment; box: the face whose normalised
    # coordinate is largest; sphere: away from the centre; plane: +z.
    capsule_z = pz - jnp.clip(pz, -size[1], size[1])
    q = [jnp.abs(c) / jnp.maximum(h, _MINVAL) for c, h in zip(point, size)]
    on_x = (q[0] >= q[1]) & (q[0] >= q[2])
    on_y = ~on_x & (q[1] >= q[2])
    box = [jnp.where(on, jnp.sign(c), 0.0) for on, c in zip((on_x, on_y, ~on_x & ~on_y), point)]
    is_plane, is_sphere, is_capsule = kind == 0, kind == 1, kind == 2
    nx = jnp.where(is_plane, 0.0, jnp.where(is_sphere | is_capsule, px, box[0]))
    ny = jnp.where(is_plane, 0.0, jnp.where(is_sphere | is_capsule, py, box[1]))
    nz = jnp.where(is_plane, 1.0, jnp.where(is_sphere, pz,
                                            jnp.where(is_capsule, capsule_z, box[2])))
    norm = jnp.maximum(jnp.sqrt(nx * nx + ny * ny + nz * nz), _MINVAL)
    return nx / norm, ny / norm, nz / norm


def _checker_tone(px, py, checker: float):
    parity = (jnp.floor(px / checker) + jnp.floor(py / checker)) % 2
    return jnp.where(parity == 1, CHECKER_DARK, 1.0)


def _geom_table(scene: _Scene) -> jax.Array:
    """Everything shading needs per render geom in one (G, 19) table, so that each pixel does a
    single row gather: xpos (3), xmat row-major (9), size (3), rgb (3), kind (1)."""
    kind = jnp.asarray(scene.kind, jnp.float32)[:, None]
    return jnp.concatenate([scene.xpos, scene.xmat.reshape(-1, 9), scene.size, scene.rgb, kind],
                           axis=1)


def shade_hits(scene: _Scene, cam_pos, world_dirs, distance, index, config: CameraConfig):
    """Linear RGB (P, 3) in [0, 1] and world normals (P, 3) of the hits (background on a miss).
    Per-pixel 3x3 products are written out component by component: tiny batched matmuls and
    many small gathers are slow, elementwise arithmetic fuses."""
    hit = index >= 0
    row = _geom_table(scene)[jnp.maximum(index, 0)]
    xpos, xmat, size, rgb = row[:, 0:3], row[:, 3:12], row[:, 12:15], row[:, 15:18]
    kind = row[:, 18].astype(jnp.int32)
    rot = [[xmat[:, 3 * i + j] for j in range(3)] for i in range(3)]  # rot[i][j] = R_ij
    step = jnp.where(hit, distance, 0.0)
    offset = [cam_pos[j] + step * world_dirs[:, j] - xpos[:, j] for j in range(3)]
    point = [sum(rot[j][i] * offset[j] for j in range(3)) for i in range(3)]  # R^T (hit - xpos)
    normal = local_normals(kind, [size[:, i] for i in range(3)], point)
    normal = jnp.stack([sum(rot[i][j] * normal[j] for j in range(3)) for i in range(3)], axis=-1)
    brightness = AMBIENT + DIFFUSE * jnp.abs(jnp.sum(normal * world_dirs, axis=-1))
    if config.checker is not None:
        tone = _checker_tone(point[0], point[1], config.checker)
        brightness = brightness * jnp.where(kind == 0, tone, 1.0)
    rgb = jnp.clip(rgb * brightness[:, None], 0.0, 1.0)
    rgb = jnp.where(hit[:, None], rgb, jnp.asarray(config.background, jnp.float32))
    return rgb, jnp.where(hit[:, None], normal, 0.0)


def to_uint8(rgb, config: CameraConfig) -> jax.Array:
    """(rows * cols, 3) linear RGB -> uint8 (H, W, 3), averaging 2x2 blocks when supersampling."""
    rows, cols = config.ray_grid
    rgb = rgb.reshape(rows, cols, 3)
    if config.supersample:
        rgb = rgb.reshape(config.height, 2, config.width, 2, 3).mean(axis=(1, 3))
    return jnp.round(rgb * 255.0).astype(jnp.uint8)


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


class Hits(NamedTuple):
    """Per ray of the camera's ray grid (rows, cols): mj_ray's conventions on a miss."""

    distance: jax.Array   # float32, -1 on a miss
    geom_id: jax.Array    # int32 model geom id, -1 on a miss
    normal: jax.Array     # float32 (rows, cols, 3) outward world normal, 0 on a miss


class Camera:
    """An image from one MJCF camera; see the module docstring. Static after construction."""

    def __init__(self, mj_model: mujoco.MjModel, config: CameraConfig):
        self.config = config
        self.cam_id = _name_to_id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, config.name,
                                  mj_model.ncam)
        if np.any(mj_model.cam_sensorsize[self.cam_id] > 0):
            raise ValueError(f"camera {config.name!r} uses sensorsize/focal intrinsics; only "
                             f"fovy cameras are supported")
        self.fovy = float(mj_model.cam_fovy[self.cam_id])
        self.dirs_cam = camera_ray_directions(*config.ray_grid, self.fovy)
        self.geom_ids = select_render_geoms(mj_model, config)
        self.kind = np.array([RENDER_TYPES.index(int(t))
                              for t in mj_model.geom_type[self.geom_ids]])
        bounds = np.searchsorted(self.kind, np.arange(len(RENDER_TYPES) + 1))
        self.type_slices = tuple(zip(bounds[:-1].tolist(), bounds[1:].tolist()))
        self.render_index = np.full(mj_model.ngeom, -1, np.int32)
        self.render_index[self.geom_ids] = np.arange(self.geom_ids.size)
        self.has_materials = mj_model.nmat > 0

    # -- pose and scene ------------------------------------------------------------------------

    def pose(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """The camera's world position (3,) and orientation (3, 3) from MJX data (valid after
        mjx.forward / mjx.step, which compute cam_xpos / cam_xmat)."""
        return data.cam_xpos[self.cam_id], data.cam_xmat[self.cam_id].reshape(3, 3)

    def _scene(self, mjx_model, data) -> _Scene:
        ids = self.geom_ids
        rgba = mjx_model.geom_rgba[ids]
        if self.has_materials:
            matid = mjx_model.geom_matid[ids]
            material = mjx_model.mat_rgba[jnp.maximum(matid, 0)]
            rgba = jnp.where((matid >= 0)[:, None], material, rgba)
        return _Scene(xpos=data.geom_xpos[ids], xmat=data.geom_xmat[ids].reshape(-1, 3, 3),
                      size=mjx_model.geom_size[ids], rgb=rgba[:, :3], visible=rgba[:, 3] != 0,
                      kind=self.kind, type_slices=self.type_slices)

    def _trace(self, mjx_model, data, cam_pos, cam_xmat):
        scene = self._scene(mjx_model, data)
        cam_pos = jnp.asarray(cam_pos, jnp.float32)
        cam_xmat = jnp.asarray(cam_xmat, jnp.float32).reshape(3, 3)
        world_dirs = rotate_rays(self.dirs_cam, cam_xmat)
        if self.config.method == "mjx":
            distance, index = mjx_hits(mjx_model, data, self.geom_ids, self.render_index,
                                       cam_pos, world_dirs)
        else:
            distance, index = primitive_hits(scene, cam_pos, cam_xmat, jnp.asarray(self.dirs_cam))
        rgb, normal = shade_hits(scene, cam_pos, world_dirs, distance, index, self.config)
        return distance, index, rgb, normal

    # -- public API ----------------------------------------------------------------------------

    def world_directions(self, cam_xmat) -> jax.Array:
        """Unit world directions (rows * cols, 3) of the ray grid for a camera orientation."""
        return rotate_rays(self.dirs_cam, jnp.asarray(cam_xmat, jnp.float32).reshape(3, 3))

    def render_pose(self, mjx_model, data, cam_pos, cam_xmat) -> jax.Array:
        """uint8 (H, W, 3) image from an explicit pose (e.g. a tracking camera computed by the
        env), with this camera's fovy, resolution and geoms."""
        _, _, rgb, _ = self._trace(mjx_model, data, cam_pos, cam_xmat)
        return to_uint8(rgb, self.config)

    def __call__(self, mjx_model, data) -> jax.Array:
        """uint8 (H, W, 3) image from the MJCF camera's pose in `data`; vmappable over data."""
        return self.render_pose(mjx_model, data, *self.pose(data))

    def hits(self, mjx_model, data) -> Hits:
        """What every ray of the grid hits (for tests and occlusion checks, e.g. 'no pixel of
        this camera sees the cube')."""
        distance, index, _, normal = self._trace(mjx_model, data, *self.pose(data))
        rows, cols = self.config.ray_grid
        miss = index < 0
        geom_id = jnp.where(miss, -1, jnp.asarray(self.geom_ids, jnp.int32)[jnp.maximum(index, 0)])
        return Hits(distance=jnp.where(miss, -1.0, distance).reshape(rows, cols),
                    geom_id=geom_id.reshape(rows, cols), normal=normal.reshape(rows, cols, 3))


def render_cameras(cameras: dict[str, Camera], mjx_model, data) -> dict[str, jax.Array]:
    """Every camera's uint8 image, keyed like `cameras`; vmappable over data."""
    return {key: camera(mjx_model, data) for key, camera in cameras.items()}

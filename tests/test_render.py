"""The ray-cast camera renderer (envs_mjx/render.py) against known answers and C MuJoCo.

One scene serves every test. Known answers come from outside the renderer: the pinhole projection
of a sphere (a disc of radius f r / sqrt(D^2 - r^2) pixels when it sits on the optical axis),
C MuJoCo's camera poses and ``mj_ray`` distances / normals, and a Lambertian floor computed here
in numpy. Each compiled function is module-scoped and reused.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import render

FOVY = 45.0
FRONT_POS = np.array([1.6, -1.2, 1.2])
BALL_POS = np.array([0.0, 0.0, 1.0])
BALL_RADIUS = 0.3
BALL_RGB = np.array([0.9, 0.1, 0.1])
FLOOR_RGB = np.array([0.8, 0.8, 0.8])
MARKER_CAM = np.array([0.25, 0.18, -1.1])  # the marker sphere's centre in the front camera frame
MARKER_RADIUS = 0.05
CART_POS = np.array([3.0, 0.0, 1.2])
TARGET_POS = np.array([3.05, 0.02, 0.2])


def _frame(xyaxes):
    x, y = np.asarray(xyaxes[:3]), np.asarray(xyaxes[3:])
    return np.stack([x, y, np.cross(x, y)], axis=1)  # columns: camera x, y, z in world


FRONT_XYAXES = render.look_at_xyaxes(FRONT_POS, BALL_POS)
VIEW = (BALL_POS - FRONT_POS) / np.linalg.norm(BALL_POS - FRONT_POS)
BOX_POS = BALL_POS + 1.2 * VIEW   # straight behind the ball as seen from the front camera
MARKER_POS = FRONT_POS + _frame(FRONT_XYAXES) @ MARKER_CAM


def _v(a):
    return " ".join(f"{x:.9g}" for x in a)


SCENE = f"""
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="red" rgba="{_v(BALL_RGB)} 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="{_v(FLOOR_RGB)} 1"/>
    <geom name="ball" type="sphere" size="{BALL_RADIUS}" pos="{_v(BALL_POS)}" material="red"
          rgba="0 0 1 1"/>
    <geom name="behind" type="box" size="0.8 0.8 0.8" pos="{_v(BOX_POS)}" rgba="0.1 0.8 0.1 1"/>
    <geom name="marker" type="sphere" size="{MARKER_RADIUS}" pos="{_v(MARKER_POS)}"
          rgba="1 1 0 1"/>
    <geom name="capsule" type="capsule" size="0.12 0.35" pos="1.0 0.6 0.5" euler="40 70 10"
          rgba="0.2 0.2 0.9 1"/>
    <geom name="tilted" type="box" size="0.25 0.15 0.2" pos="0.7 -0.5 0.3" euler="15 25 35"
          rgba="0.9 0.5 0.1 1"/>
    <geom name="ghost" type="sphere" size="0.25" pos="0.9 -0.1 0.6" rgba="1 1 1 0"/>
    <geom name="cylinder" type="cylinder" size="0.2 0.2" pos="0.3 0.8 0.3" group="3"/>
    <geom name="target" type="sphere" size="0.1" pos="{_v(TARGET_POS)}" rgba="0.9 0.9 0.1 1"/>
    <body name="cart" pos="{_v(CART_POS)}">
      <joint name="slide" type="slide" axis="1 0 0"/>
      <geom name="rail" type="capsule" size="0.03 0.2" pos="0 0.3 0" euler="0 90 0"/>
      <body name="arm">
        <joint name="hinge" type="hinge" axis="0 1 0"/>
        <geom name="housing" type="box" size="0.04 0.04 0.04"/>
        <camera name="mount" pos="0 0 0" fovy="{FOVY}"/>
      </body>
    </body>
    <camera name="front" pos="{_v(FRONT_POS)}" xyaxes="{_v(FRONT_XYAXES)}" fovy="{FOVY}"/>
    <camera name="survey" pos="2.6 -2.2 2.0" xyaxes="{_v(render.look_at_xyaxes(
        [2.6, -2.2, 2.0], [0.5, 0.0, 0.5]))}" fovy="60"/>
  </worldbody>
</mujoco>
"""


def _focal(rows):
    return 0.5 * rows / np.tan(np.deg2rad(FOVY) / 2)


def _pixel_grid(rows, cols):
    """(rows, cols) arrays of pixel-centre image coordinates u (right), v (down)."""
    return np.meshgrid(np.arange(cols) + 0.5, np.arange(rows) + 0.5)


def _mj_ray(m, d, pnt, dirs, geomgroup):
    """C MuJoCo's answer for every ray: distance, geom id, normal."""
    out_d, out_id, out_n = [], [], []
    for vec in np.asarray(dirs, np.float64):
        geomid, normal = np.zeros(1, np.int32), np.zeros(3)
        out_d.append(mujoco.mj_ray(m, d, np.asarray(pnt, np.float64), vec, geomgroup, 1, -1,
                                   geomid, normal))
        out_id.append(geomid[0])
        out_n.append(normal)
    return np.array(out_d), np.array(out_id), np.array(out_n)


@pytest.fixture(scope="module")
def scene():
    m = mujoco.MjModel.from_xml_string(SCENE)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d, mjx.put_model(m), mjx.put_data(m, d)


def _gid(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)


def _image_and_hits(camera):
    return jax.jit(lambda mx, dx: (camera(mx, dx), camera.hits(mx, dx)))


@pytest.fixture(scope="module")
def front(scene):
    m, _, mx, dx = scene
    camera = render.Camera(m, render.CameraConfig("front", 64, 64, geomgroup=(0,)))
    image, hits = _image_and_hits(camera)(mx, dx)
    return camera, np.asarray(image), jax.tree.map(np.asarray, hits)


# --------------------------------------------------------------------------------------------
# Geometry of the image
# --------------------------------------------------------------------------------------------


def test_sphere_silhouette_is_the_projected_disc(scene, front):
    m, *_ = scene
    _, _, hits = front
    depth = np.linalg.norm(BALL_POS - FRONT_POS)
    radius_px = _focal(64) * BALL_RADIUS / np.sqrt(depth**2 - BALL_RADIUS**2)
    u, v = _pixel_grid(64, 64)
    analytic = (u - 32) ** 2 + (v - 32) ** 2 <= radius_px**2
    rendered = hits.geom_id == _gid(m, "ball")
    iou = (analytic & rendered).sum() / (analytic | rendered).sum()
    assert iou > 0.95, iou
    assert analytic.sum() > 300  # the disc is large enough for the IoU to mean something


def test_off_axis_sphere_lands_where_the_pinhole_projects_it(scene, front):
    m, *_ = scene
    _, _, hits = front
    f = _focal(64)
    expected_u = 32 + f * MARKER_CAM[0] / -MARKER_CAM[2]   # +x camera = image right
    expected_v = 32 - f * MARKER_CAM[1] / -MARKER_CAM[2]   # +y camera = image up
    u, v = _pixel_grid(64, 64)
    mask = hits.geom_id == _gid(m, "marker")
    assert mask.sum() > 20
    assert abs(u[mask].mean() - expected_u) < 0.5 and abs(v[mask].mean() - expected_v) < 0.5


def test_box_behind_the_sphere_is_occluded(scene, front):
    m, _, mx, dx = scene
    camera, image, hits = front
    ball, box = _gid(m, "ball"), _gid(m, "behind")
    depth = np.linalg.norm(BALL_POS - FRONT_POS)
    radius_px = _focal(64) * BALL_RADIUS / np.sqrt(depth**2 - BALL_RADIUS**2)
    u, v = _pixel_grid(64, 64)
    r = np.hypot(u - 32, v - 32)
    assert np.all(hits.geom_id[r < radius_px - 1] == ball)
    assert np.all(hits.geom_id[(r > radius_px + 1) & (r < radius_px + 4)] == box)
    assert hits.distance[32, 32] == pytest.approx(depth - BALL_RADIUS, abs=1e-3)
    # the ball's material colour wins over its geom rgba (0, 0, 1)
    assert image[32, 32, 0] > 200 and image[32, 32, 2] < 40
    # make the ball's material transparent at run time: the box shows through, behind it
    clear = mx.replace(mat_rgba=mx.mat_rgba.at[0, 3].set(0.0))
    see_through = jax.jit(camera.hits)(clear, dx)
    assert int(see_through.geom_id[32, 32]) == box
    assert float(see_through.distance[32, 32]) > depth


def test_shading_centre_brighter_than_rim(front):
    _, image, hits = front
    # head-on at the centre: brightness 0.3 + 0.7 * 1 = 1, so the pixel is the material colour
    np.testing.assert_allclose(image[32, 32], np.round(255 * BALL_RGB), atol=1)
    row = image[32, :, 0].astype(int)
    ball_cols = np.flatnonzero(hits.geom_id[32] == hits.geom_id[32, 32])
    rim = row[ball_cols[[0, -1]]]
    assert np.all(rim < row[32] - 60), (rim, row[32])
    inner = row[ball_cols[0]:32 + 1]
    assert np.all(np.diff(inner) >= 0)  # brightness rises towards the centre


# --------------------------------------------------------------------------------------------
# Against C MuJoCo
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def survey(scene):
    """The survey camera's image and hits with each method: {method: (camera, image, hits)}."""
    m, _, mx, dx = scene
    out = {}
    for method in render.METHODS:
        camera = render.Camera(
            m, render.CameraConfig("survey", 12, 12, geomgroup=(0,), method=method))
        image, hits = _image_and_hits(camera)(mx, dx)
        out[method] = camera, np.asarray(image), jax.tree.map(np.asarray, hits)
    return out


@pytest.mark.parametrize("method", render.METHODS)
def test_hits_match_mj_ray(scene, survey, method):
    m, d, _, _ = scene
    camera, _, hits = survey[method]
    dirs = np.asarray(camera.world_directions(d.cam_xmat[camera.cam_id]))
    mask = np.array([1, 0, 0, 0, 0, 0], np.uint8)
    dist, geom_id, normal = _mj_ray(m, d, d.cam_xpos[camera.cam_id], dirs, mask)
    seen = set(geom_id.tolist())
    assert {_gid(m, n) for n in ("floor", "ball", "capsule", "tilted")} <= seen
    assert _gid(m, "ghost") not in set(hits.geom_id.ravel().tolist())  # alpha 0 is invisible
    np.testing.assert_array_equal(hits.geom_id.ravel(), geom_id)
    np.testing.assert_allclose(hits.distance.ravel(), dist, atol=1e-4)
    np.testing.assert_allclose(hits.normal.reshape(-1, 3), normal, atol=1e-3)


PRIMITIVES = {"plane": "0.6 0.4 0.1", "sphere": "0.25", "capsule": "0.15 0.3",
              "box": "0.3 0.2 0.1"}


@pytest.mark.parametrize("kind", list(PRIMITIVES))
def test_primitive_intersections_match_mj_ray_from_anywhere(kind):
    """Random rays from outside, inside, above the ends and along the axis of one geom at the
    origin, against C MuJoCo (covers the renderer's own ray-primitive code path by path)."""
    m = mujoco.MjModel.from_xml_string(
        f'<mujoco><worldbody><geom type="{kind}" size="{PRIMITIVES[kind]}"/></worldbody>'
        f'</mujoco>')
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    n = 600
    origin = rng.uniform(-1, 1, (n, 3)) * rng.choice([0.15, 1.0, 2.0], (n, 1))
    aimed = rng.uniform(-0.3, 0.3, (n, 3)) - origin
    ray = np.where(rng.uniform(size=(n, 1)) < 0.6, aimed, rng.normal(size=(n, 3)))
    ray[: n // 20] = [0.0, 0.0, 1.0]
    ray[: n // 40] *= -1
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    expected = np.array([mujoco.mj_ray(m, d, o, r, None, 1, -1, np.zeros(1, np.int32))
                         for o, r in zip(origin, ray)])
    fn = render.DISTANCE_FNS[render.RENDER_TYPES.index(int(m.geom_type[0]))]
    size = jnp.asarray(m.geom_size, jnp.float32)
    ours = jax.jit(jax.vmap(lambda o, r: fn(size, o[None], tuple(c[None, None] for c in r))))(
        jnp.asarray(origin, jnp.float32), jnp.asarray(ray, jnp.float32))
    ours = np.where(np.isinf(ours[:, 0, 0]), -1.0, ours[:, 0, 0])
    assert 0.2 < (expected >= 0).mean() < 0.9   # plenty of hits and misses
    np.testing.assert_array_equal(ours >= 0, expected >= 0)
    np.testing.assert_allclose(ours, expected, atol=1e-4)


def test_primitive_and_mjx_paths_agree(survey):
    (_, image_a, hits_a), (_, image_b, hits_b) = (survey[k] for k in render.METHODS)
    np.testing.assert_array_equal(hits_a.geom_id, hits_b.geom_id)
    np.testing.assert_allclose(hits_a.distance, hits_b.distance, atol=1e-4)
    assert np.abs(image_a.astype(int) - image_b).max() <= 1


@pytest.fixture(scope="module")
def camera_pose_fn(scene):
    _, _, mx, _ = scene

    def pose(qpos):
        dx = mjx.make_data(mx).replace(qpos=qpos)
        dx = mjx.camlight(mx, mjx.com_pos(mx, mjx.kinematics(mx, dx)))
        return dx

    return jax.jit(jax.vmap(pose))


def test_mounted_camera_pose_matches_mujoco(scene, camera_pose_fn):
    m, _, _, _ = scene
    camera = render.Camera(m, render.CameraConfig("mount", 8, 8, exclude_bodies=("arm",)))
    qpos = np.array([[0.0, 0.0], [0.37, 0.6], [-0.8, -1.9]])
    batch = camera_pose_fn(jnp.asarray(qpos, jnp.float32))
    pos, xmat = jax.vmap(camera.pose)(batch)
    for i, q in enumerate(qpos):
        d = mujoco.MjData(m)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(pos[i], d.cam_xpos[camera.cam_id], atol=1e-5)
        np.testing.assert_allclose(xmat[i], d.cam_xmat[camera.cam_id].reshape(3, 3), atol=1e-5)


def test_mounted_camera_image_moves_with_its_body(scene, camera_pose_fn):
    m, _, mx, _ = scene
    camera = render.Camera(m, render.CameraConfig("mount", 32, 32, exclude_bodies=("arm",)))
    shift = 0.1
    batch = camera_pose_fn(jnp.array([[0.0, 0.0], [shift, 0.0]]))
    hits = jax.jit(jax.vmap(camera.hits, in_axes=(None, 0)))(mx, batch)
    target = np.asarray(hits.geom_id) == _gid(m, "target")
    u, v = _pixel_grid(32, 32)
    depth = CART_POS[2] - TARGET_POS[2]
    f = _focal(32)
    # looking down (-z) with +x to the image right and +y up: world x -> u, world y -> -v
    for i, cart_x in enumerate((0.0, shift)):
        expected_u = 16 + f * (TARGET_POS[0] - CART_POS[0] - cart_x) / depth
        expected_v = 16 - f * (TARGET_POS[1] - CART_POS[1]) / depth
        assert target[i].sum() > 30
        assert abs(u[target[i]].mean() - expected_u) < 0.5
        assert abs(v[target[i]].mean() - expected_v) < 0.5
    # without the exclusion the camera sits inside its housing box and sees its inside wall,
    # as C MuJoCo's mj_ray reports for rays that start inside a geom
    inside = render.Camera(m, render.CameraConfig("mount", 4, 4))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    inside_hits = jax.jit(inside.hits)(mx, mjx.put_data(m, d))
    dirs = np.asarray(inside.world_directions(d.cam_xmat[inside.cam_id]))
    dist, geom_id, _ = _mj_ray(m, d, d.cam_xpos[inside.cam_id], dirs, None)
    assert np.all(geom_id == _gid(m, "housing"))
    np.testing.assert_array_equal(np.asarray(inside_hits.geom_id).ravel(), geom_id)
    np.testing.assert_allclose(np.asarray(inside_hits.distance).ravel(), dist, atol=1e-4)


# --------------------------------------------------------------------------------------------
# Colours, checker, background, output format
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def render_at(scene):
    m, _, mx, dx = scene
    config = render.CameraConfig("mount", 16, 24, checker=0.1, background=(0.2, 0.4, 0.6))
    camera = render.Camera(m, config)
    fn = jax.jit(camera.render_pose)
    return lambda pos, xmat: np.asarray(fn(mx, dx, jnp.asarray(pos), jnp.asarray(xmat)))


def test_checker_floor_is_exactly_lambertian(render_at):
    height, pos = 0.5, np.array([-5.03, -5.01, 0.5])
    image = render_at(pos, np.eye(3, dtype=np.float32))  # looking straight down
    f = _focal(16)  # fovy is vertical; pixels are square, so the 24 columns see wider
    u, v = _pixel_grid(16, 24)
    ray = np.stack([u - 12, 8 - v, -np.full_like(u, f)], axis=-1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    t = height / -ray[..., 2]
    x, y = pos[0] + t * ray[..., 0], pos[1] + t * ray[..., 1]
    dark = (np.floor(x / 0.1) + np.floor(y / 0.1)) % 2 == 1
    brightness = (0.3 + 0.7 * -ray[..., 2]) * np.where(dark, render.CHECKER_DARK, 1.0)
    expected = np.round(255 * np.clip(FLOOR_RGB * brightness[..., None], 0, 1))
    near_edge = (np.abs(x / 0.1 - np.round(x / 0.1)) < 1e-3) | (
        np.abs(y / 0.1 - np.round(y / 0.1)) < 1e-3)
    assert dark.any() and (~dark).any()
    np.testing.assert_allclose(image[~near_edge], expected[~near_edge], atol=1)


def test_background_on_miss(render_at):
    looking_up = np.diag([1.0, -1.0, -1.0]).astype(np.float32)
    image = render_at(np.array([-5.0, -5.0, 0.5]), looking_up)
    assert np.all(image == np.array([51, 102, 153], np.uint8))


def test_shapes_dtypes_vmap_and_supersampling(scene, camera_pose_fn):
    m, _, mx, _ = scene
    cameras = {
        "wide": render.Camera(m, render.CameraConfig("front", 24, 40)),
        "smooth": render.Camera(m, render.CameraConfig("front", 12, 20, supersample=True)),
        "fine": render.Camera(m, render.CameraConfig("front", 24, 40)),
    }
    batch = camera_pose_fn(jnp.array([[0.0, 0.0], [0.5, 0.3]]))
    images = jax.jit(jax.vmap(lambda mx, d: render.render_cameras(cameras, mx, d),
                              in_axes=(None, 0)))(mx, batch)
    assert images["wide"].shape == (2, 24, 40, 3) and images["wide"].dtype == jnp.uint8
    assert images["smooth"].shape == (2, 12, 20, 3) and images["smooth"].dtype == jnp.uint8
    # supersampling = the mean of the 2x2 block of a twice-as-fine image (up to rounding)
    fine = np.asarray(images["fine"], np.float64).reshape(2, 12, 2, 20, 2, 3).mean(axis=(2, 4))
    assert np.abs(np.asarray(images["smooth"]) - fine).max() <= 1
    # the vmapped image equals the unbatched one
    single = jax.jit(cameras["wide"])(mx, jax.tree.map(lambda x: x[1], batch))
    np.testing.assert_array_equal(images["wide"][1], single)


# --------------------------------------------------------------------------------------------
# Materials and bad input
# --------------------------------------------------------------------------------------------

NO_MATERIAL = """
<mujoco><worldbody>
  <geom type="plane" size="0 0 0.1" rgba="0.5 0.5 0.5 1"/>
  <geom name="ball" type="sphere" size="0.2" pos="0 0 0.5" rgba="0 1 0 1"/>
  <camera name="top" pos="0 0 2"/>
</worldbody></mujoco>
"""


def test_model_without_material_renders_with_both_methods():
    m = mujoco.MjModel.from_xml_string(NO_MATERIAL)
    assert m.nmat == 0
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mx, dx = mjx.put_model(m), mjx.put_data(m, d)
    cams = {method: render.Camera(m, render.CameraConfig("top", 8, 8, method=method))
            for method in render.METHODS}
    images = jax.jit(lambda mx, dx: render.render_cameras(cams, mx, dx))(mx, dx)
    np.testing.assert_array_equal(images["primitive"], images["mjx"])
    red, green, blue = images["mjx"][4, 4]
    assert red == 0 and blue == 0 and green > 200  # the green ball under the camera


def test_ensure_material():
    spec = mujoco.MjSpec.from_string(NO_MATERIAL)
    assert render.ensure_material(spec) is spec
    m = spec.compile()
    assert m.nmat == 1
    np.testing.assert_allclose(m.geom_rgba[1], [0, 1, 0, 1])  # colours unchanged
    assert render.ensure_material(spec).compile().nmat == 1   # idempotent
    assert render.ensure_material(m) is m
    with pytest.raises(ValueError, match="no <material>"):
        render.ensure_material(mujoco.MjModel.from_xml_string(NO_MATERIAL))
    with pytest.raises(TypeError, match="MjSpec or mujoco.MjModel"):
        render.ensure_material(NO_MATERIAL)


def test_bad_input_is_rejected_with_a_clear_error(scene):
    m, *_ = scene
    with pytest.raises(ValueError, match=r"no camera named 'nope'.*'front'"):
        render.Camera(m, render.CameraConfig("nope", 8, 8))
    with pytest.raises(ValueError, match=r"cylinder:cylinder.*only plane, sphere"):
        render.Camera(m, render.CameraConfig("front", 8, 8, geomgroup=(0, 3)))
    with pytest.raises(ValueError, match="no body named 'hand'"):
        render.Camera(m, render.CameraConfig("front", 8, 8, exclude_bodies=("hand",)))
    with pytest.raises(ValueError, match="selects no plane"):
        render.Camera(m, render.CameraConfig("front", 8, 8, geomgroup=(5,)))
    with pytest.raises(ValueError, match="method must be one of"):
        render.CameraConfig("front", 8, 8, method="warp")
    with pytest.raises(ValueError, match="height must be a positive int"):
        render.CameraConfig("front", 0, 8)
    with pytest.raises(ValueError, match="geomgroup"):
        render.CameraConfig("front", 8, 8, geomgroup=(7,))
    with pytest.raises(ValueError, match="parallel to up"):
        render.look_at_xyaxes([0, 0, 1], [0, 0, 0])

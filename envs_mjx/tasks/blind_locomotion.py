"""``blind_locomotion``: docs/tasks.md §5.2, "Blind Locomotion" (original
``FOHalfCheetahDynamicHurdles-v0``), where the task and the MJX version's departures from
Gymnasium are defined.

Gymnasium's HalfCheetah runs forward over a line of hurdles it cannot sense (1000 steps at 20 Hz,
never terminal). Target: ``robot`` (17, proprioception); privileged: ``track``, a 64 x 64 camera
that follows the cheetah from the side and shows the hurdles.

``build_spec`` edits Gymnasium's ``half_cheetah.xml`` from the pinned wheel in code: an infinite
floor, six mocap hurdles, explicit contact pairs, the solver settings. The hurdles live in
``mjx.Data`` (one line per world); ``place_hurdles`` also writes their body and geom poses, so an
image of the data shows them where they were just moved.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import assets, render
from envs_mjx.core import ActionSpec, Env, EnvState, ObsSpec, image, initial_state, next_state
from envs_mjx.core import vector

MODEL_FILE = "gymnasium/half_cheetah.xml"
SUBSTEPS = 5                    # the model's timestep is 0.01 s: 20 Hz control
CONTROL_DT = 0.05
CTRL_COST_WEIGHT = 0.1
RESET_NOISE = 0.1               # qpos + U(-0.1, 0.1), qvel + 0.1 N(0, 1), as Gymnasium
CHEETAH_GEOMS = ("torso", "head", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
FLOOR = "floor"
TRACK_CAMERA = "track"
CHECKER = 0.5                   # m, floor checker squares in the images

NUM_HURDLES = 6
HURDLE_HALF = (0.05, 0.5, 0.15)
HURDLE_HEIGHT = (0.05, 0.20)    # top of the hurdle above the floor, m
FIRST_HURDLE = (2.0, 4.0)       # distance of the first hurdle ahead of the torso at reset
HURDLE_GAP = (2.0, 4.0)         # distance from one hurdle to the next
RESPAWN_BEHIND = 3.0            # a hurdle this far behind the torso moves to the front

SOLVER_ITERATIONS = 4
LS_ITERATIONS = 8
MAX_GEOM_PAIRS = 8              # capsule-box pairs kept by MJX's broad phase
MAX_CONTACT_POINTS = 16

COLORS = {
    "floor": (0.8, 0.9, 0.8, 1.0),       # the original floor geom's colour
    "hurdle": (0.15, 0.2, 0.75, 1.0),    # blue: unlike the floor, the sky and the cheetah
}


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------


def hurdle_name(index: int) -> str:
    return f"hurdle{index}"


def _contact_params(model: mujoco.MjModel, g1: int, g2: int) -> dict:
    """The parameters MuJoCo would mix for a g1-g2 contact (equal priorities, as every geom
    here): the larger condim and friction, solref and solimp averaged (solmix 1 each)."""
    if model.geom_priority[g1] != model.geom_priority[g2]:
        raise RuntimeError("contact priorities are not expected in the cheetah model")
    friction = np.maximum(model.geom_friction[g1], model.geom_friction[g2])
    return dict(condim=int(max(model.geom_condim[g1], model.geom_condim[g2])),
                friction=list(friction[[0, 0, 1, 2, 2]]),
                solref=list((model.geom_solref[g1] + model.geom_solref[g2]) / 2),
                solimp=list((model.geom_solimp[g1] + model.geom_solimp[g2]) / 2),
                margin=0.0, gap=0.0)


def _total_mass_by_density(spec: mujoco.MjSpec) -> None:
    """The MJCF's deprecated ``settotalmass`` (14 kg; MuJoCo warns on every compile) becomes the
    same scaling of every geom's density: with inertias from the geoms, masses and inertias then
    come out as ``settotalmass`` makes them."""
    total = spec.compiler.settotalmass
    spec.compiler.settotalmass = -1.0
    unscaled = spec.compile().body_mass.sum()
    for geom in spec.geoms:
        geom.density *= total / unscaled


def _drop_textures(spec: mujoco.MjSpec) -> None:
    for texture in list(spec.textures):
        spec.delete(texture)
    for material in spec.materials:
        material.textures = [""] * len(material.textures)


def _add_hurdles(spec: mujoco.MjSpec) -> None:
    """Six massless mocap boxes, contact parameters copied from the floor (placed per world at
    reset; the model's own positions only make the template valid)."""
    floor = spec.geom(FLOOR)
    spec.add_material(name="hurdle", rgba=COLORS["hurdle"])
    for i in range(NUM_HURDLES):
        body = spec.worldbody.add_body(name=hurdle_name(i), mocap=True,
                                       pos=[3.0 * (i + 1), 0.0, -HURDLE_HALF[2]])
        body.add_geom(name=hurdle_name(i), type=mujoco.mjtGeom.mjGEOM_BOX, size=HURDLE_HALF,
                      material="hurdle", mass=0.0, friction=floor.friction,
                      solref=floor.solref, solimp=floor.solimp, condim=floor.condim)


def _explicit_pairs(spec: mujoco.MjSpec) -> None:
    model = spec.compile()
    partners = (FLOOR,) + tuple(hurdle_name(i) for i in range(NUM_HURDLES))
    for partner in partners:
        for part in CHEETAH_GEOMS:
            params = _contact_params(model, model.geom(part).id, model.geom(partner).id)
            spec.add_pair(name=f"{part}-{partner}", geomname1=part, geomname2=partner,
                          **params)
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = 0, 0


def build_spec() -> mujoco.MjSpec:
    """Gymnasium's HalfCheetah with the hurdles, explicit pairs and MJX solver settings."""
    spec = mujoco.MjSpec.from_file(str(assets.path(MODEL_FILE)))
    _total_mass_by_density(spec)
    _drop_textures(spec)
    floor = spec.geom(FLOOR)
    floor.size = [0.0, 0.0, floor.size[2]]   # infinite (module docstring)
    spec.material(floor.material).rgba = COLORS["floor"]
    _add_hurdles(spec)
    _explicit_pairs(spec)
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.option.iterations = SOLVER_ITERATIONS
    spec.option.ls_iterations = LS_ITERATIONS
    spec.add_numeric(name="max_geom_pairs", data=[MAX_GEOM_PAIRS])
    spec.add_numeric(name="max_contact_points", data=[MAX_CONTACT_POINTS])
    return spec


@functools.lru_cache(maxsize=1)
def build_model() -> mujoco.MjModel:
    return build_spec().compile()


@dataclasses.dataclass(frozen=True)
class SceneIds:
    """Static indices into the model, looked up once by name."""

    torso: int
    hurdle_bodies: tuple[int, ...]
    hurdle_geoms: tuple[int, ...]
    hurdle_mocap: tuple[int, ...]


def scene_ids(model: mujoco.MjModel) -> SceneIds:
    bodies = tuple(model.body(hurdle_name(i)).id for i in range(NUM_HURDLES))
    return SceneIds(torso=model.body("torso").id, hurdle_bodies=bodies,
                    hurdle_geoms=tuple(model.geom(hurdle_name(i)).id for i in range(NUM_HURDLES)),
                    hurdle_mocap=tuple(int(model.body_mocapid[b]) for b in bodies))


class Scene:
    """The static part of the task: C and MJX models, indices, and ``template``, the MJX data
    of the model's rest pose after C ``mj_forward``."""

    def __init__(self):
        self.mj_model = build_model()
        self.mjx_model = mjx.put_model(self.mj_model)
        self.ids = scene_ids(self.mj_model)
        mj_data = mujoco.MjData(self.mj_model)
        mujoco.mj_forward(self.mj_model, mj_data)
        self.template = mjx.put_data(self.mj_model, mj_data)


# --------------------------------------------------------------------------------------------
# Hurdles
# --------------------------------------------------------------------------------------------


def hurdle_state(scene: Scene, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Each hurdle's centre x and height (top above the floor), read from the mocap bodies."""
    pos = data.mocap_pos[jnp.asarray(scene.ids.hurdle_mocap)]
    return pos[:, 0], pos[:, 2] + HURDLE_HALF[2]


def place_hurdles(scene: Scene, data: mjx.Data, x: jax.Array, height: jax.Array) -> mjx.Data:
    """Hurdles at centre x ``x`` with heights ``height``: the mocap targets and, so that an image
    of this data shows them there, their body and geom positions (a mocap body in the world
    frame with an unrotated geom at its origin: both equal the mocap position)."""
    pos = jnp.stack([x, jnp.zeros_like(x), height - HURDLE_HALF[2]], axis=-1)
    ids = scene.ids
    return data.replace(mocap_pos=data.mocap_pos.at[jnp.asarray(ids.hurdle_mocap)].set(pos),
                        xpos=data.xpos.at[jnp.asarray(ids.hurdle_bodies)].set(pos),
                        geom_xpos=data.geom_xpos.at[jnp.asarray(ids.hurdle_geoms)].set(pos))


def sample_heights(key: jax.Array, shape=()) -> jax.Array:
    return jax.random.uniform(key, shape, jnp.float32, *HURDLE_HEIGHT)


def initial_hurdles(key: jax.Array, torso_x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A fresh line: the first 2 + U(0, 2) m ahead of ``torso_x``, then gaps of U(2, 4) m."""
    first_key, gap_key, height_key = jax.random.split(key, 3)
    first = jax.random.uniform(first_key, (), jnp.float32, *FIRST_HURDLE)
    gaps = jax.random.uniform(gap_key, (NUM_HURDLES - 1,), jnp.float32, *HURDLE_GAP)
    x = torso_x + first + jnp.concatenate([jnp.zeros(1), jnp.cumsum(gaps)])
    return x, sample_heights(height_key, (NUM_HURDLES,))


def respawn_passed(key: jax.Array, torso_x: jax.Array, x: jax.Array, height: jax.Array):
    """Every hurdle more than 3 m behind the torso moves to the front of the line (the largest x
    so far, including hurdles moved before it) plus a fresh gap, with a fresh height. Returns
    (x, height, number moved)."""
    gap_key, height_key = jax.random.split(key)
    gaps = jax.random.uniform(gap_key, (NUM_HURDLES,), jnp.float32, *HURDLE_GAP)
    heights = sample_heights(height_key, (NUM_HURDLES,))
    moved = jnp.zeros((), jnp.int32)
    for i in range(NUM_HURDLES):   # in turn: two passed on one step go one after the other
        passed = torso_x - x[i] > RESPAWN_BEHIND
        x = x.at[i].set(jnp.where(passed, jnp.max(x) + gaps[i], x[i]))
        height = height.at[i].set(jnp.where(passed, heights[i], height[i]))
        moved = moved + passed.astype(jnp.int32)
    return x, height, moved


# --------------------------------------------------------------------------------------------
# Physics, observation and reward
# --------------------------------------------------------------------------------------------


def torso_x(data: mjx.Data) -> jax.Array:
    """The root's x (the torso body sits at x = 0 of the slide), as Gymnasium's reward reads."""
    return data.qpos[0]


def robot_observation(data: mjx.Data) -> jax.Array:
    """``robot`` (17): qpos without the root x (8), then qvel (9)."""
    return jnp.concatenate([data.qpos[1:], data.qvel]).astype(jnp.float32)


def locomotion_reward(x_before: jax.Array, x_after: jax.Array,
                      action: jax.Array) -> tuple[jax.Array, dict]:
    """(x_after - x_before) / 0.05 - 0.1 ‖a‖², with the reward terms as metrics."""
    velocity = (x_after - x_before) / CONTROL_DT
    ctrl_cost = CTRL_COST_WEIGHT * jnp.sum(jnp.square(action))
    return velocity - ctrl_cost, {"x_velocity": velocity, "reward_ctrl": -ctrl_cost}


def rest_kinematics(mjx_model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Poses, the subtree COM and the camera of ``data.qpos``: what the image needs, without the
    dynamics of a full ``mjx.forward`` (the first ``mjx.step`` recomputes everything)."""
    data = mjx.kinematics(mjx_model, data)
    data = mjx.com_pos(mjx_model, data)
    return mjx.camlight(mjx_model, data)


class BlindLocomotion(Env):
    """HalfCheetah must run over hurdles it cannot see; a privileged side camera shows them."""

    @dataclasses.dataclass(frozen=True)
    class Config:
        episode_length: int = 1000   # Gymnasium's HalfCheetah limit, 50 s at 20 Hz
        image_size: int = 64         # the track camera, square
        render_cameras: bool = True  # False: a zero image, no rendering (tests/debugging only)

    def __init__(self, config: Config):
        if not isinstance(config.image_size, int) or config.image_size < 1:
            raise ValueError(f"image_size must be a positive int, got {config.image_size!r}")
        if not isinstance(config.episode_length, int) or config.episode_length < 1:
            raise ValueError(f"episode_length must be a positive int, "
                             f"got {config.episode_length!r}")
        self.config = config
        self.scene = Scene()
        self.episode_length = int(config.episode_length)
        self.action_spec = ActionSpec(self.scene.mj_model.nu)
        size = int(config.image_size)
        self.obs_spec = ObsSpec.from_keys(robot=vector(17, "target"),
                                          track=image(size, size, "privileged"))
        self.camera = render.Camera(self.scene.mj_model, self.camera_config(size, size))
        self._video: dict[tuple[int, int, int], object] = {}   # jitted, per size and batch

    @staticmethod
    def camera_config(height: int, width: int, supersample: bool = False):
        return render.CameraConfig(name=TRACK_CAMERA, height=height, width=width,
                                   checker=CHECKER, supersample=supersample)

    # -- observation ---------------------------------------------------------------------------

    def track(self, data: mjx.Data) -> jax.Array:
        if not self.config.render_cameras:
            return jnp.zeros(self.obs_spec.privileged["track"].shape, jnp.uint8)
        return self.camera(self.scene.mjx_model, data)

    def observe(self, data: mjx.Data) -> dict:
        return {"target": {"robot": robot_observation(data)},
                "privileged": {"track": self.track(data)}}

    def sim_state(self, data: mjx.Data) -> jax.Array:
        """qpos (9), qvel (9), hurdle x (6), hurdle heights (6)."""
        x, height = hurdle_state(self.scene, data)
        return jnp.concatenate([data.qpos, data.qvel, x, height]).astype(jnp.float32)

    # -- reset and step ------------------------------------------------------------------------

    def reset_to(self, qpos: jax.Array, qvel: jax.Array, hurdle_x: jax.Array,
                 hurdle_height: jax.Array, key: jax.Array) -> EnvState:
        """The state with these joint positions, velocities and hurdles; ``key`` draws the
        hurdles that will be moved to the front later."""
        scene = self.scene
        data = scene.template.replace(qpos=jnp.asarray(qpos, jnp.float32),
                                      qvel=jnp.asarray(qvel, jnp.float32))
        data = place_hurdles(scene, data, jnp.asarray(hurdle_x, jnp.float32),
                             jnp.asarray(hurdle_height, jnp.float32))
        data = rest_kinematics(scene.mjx_model, data)
        info = {"rng": key, "sim_state": self.sim_state(data)}
        metrics = {"x_velocity": 0.0, "reward_ctrl": 0.0, "x_position": torso_x(data),
                   "hurdles_passed": 0.0}
        return initial_state(data, self.observe(data), info, metrics)

    def _reset(self, key):
        qpos_key, qvel_key, hurdle_key, rng = jax.random.split(key, 4)
        model = self.scene.mj_model
        qpos = jnp.asarray(model.qpos0, jnp.float32) + jax.random.uniform(
            qpos_key, (model.nq,), jnp.float32, -RESET_NOISE, RESET_NOISE)
        qvel = RESET_NOISE * jax.random.normal(qvel_key, (model.nv,), jnp.float32)
        x, height = initial_hurdles(hurdle_key, qpos[0])
        return self.reset_to(qpos, qvel, x, height, rng)

    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        data = data.replace(ctrl=action)
        return jax.lax.fori_loop(0, SUBSTEPS,
                                 lambda _, d: mjx.step(self.scene.mjx_model, d), data)

    def _step(self, state, action):
        scene = self.scene
        before = state.physics
        data = self.physics_step(before, action)
        rng, respawn_key = jax.random.split(state.info["rng"])
        x, height, moved = respawn_passed(respawn_key, torso_x(data),
                                          *hurdle_state(scene, data))
        data = place_hurdles(scene, data, x, height)
        reward, metrics = locomotion_reward(torso_x(before), torso_x(data), action)
        metrics.update(x_position=torso_x(data), hurdles_passed=moved)
        info = {"rng": rng, "sim_state": self.sim_state(data)}
        return next_state(state, data, self.observe(data), reward, False, info, metrics)

    # -- evaluation video ----------------------------------------------------------------------

    def render(self, state: EnvState, height: int = 128, width: int = 128) -> jax.Array:
        """uint8 (..., height, width, 3) frame(s) from the track camera, 2x2 supersampled, for
        any batch shape of ``state``."""
        batch_ndim = state.physics.qpos.ndim - 1
        key = (int(height), int(width), batch_ndim)
        if key not in self._video:
            camera = functools.partial(
                render.Camera(self.scene.mj_model,
                              self.camera_config(height, width, supersample=True)),
                self.scene.mjx_model)
            for _ in range(batch_ndim):
                camera = jax.vmap(camera)
            self._video[key] = jax.jit(camera)
        return self._video[key](state.physics)

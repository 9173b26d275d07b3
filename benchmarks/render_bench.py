"""Frames per second of the ray-cast camera renderer (envs_mjx/render.py).

    python -m benchmarks.render_bench --out DIR [--envs 1024] [--size 64] [--repeats 20]
        [--scenes test,blind_pick,...] [--methods primitive,mjx]

For every scene it times one camera at SIZE x SIZE for ENVS worlds with each method, and (for
task scenes) all of the task's cameras together, as the task renders them every step. Each
result is one JSON line (``"bench": "render"``), printed and appended to
``DIR/<date>-<card>.jsonl`` (benchmarks.common). ``frames_per_s`` counts
single-camera images; ``env_steps_per_s`` is worlds rendered per second (all listed cameras).

Scenes: ``test`` is a built-in primitive scene shaped like the pick-and-place table (15 geoms);
any registered task id (e.g. ``blind_pick``, ``wrist_pick_place``, ``visual_cube``) is made with
``envs_mjx.make`` and reset in ENVS worlds, and its ``cameras`` are re-sized to SIZE. Task ids
that are not registered (yet) are reported as skipped.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from benchmarks import common

with contextlib.redirect_stdout(sys.stderr):  # mujoco.mjx prints warp import notes to stdout
    from mujoco import mjx

    from envs_mjx import registry, render

DEFAULT_SCENES = ("test", "blind_pick", "wrist_pick_place", "occluded_pick_place", "visual_cube",
                  "visual_pen")

_LOOK_AT = (1.3, 0.75, 0.42)


def _xml_vec(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


TEST_SCENE = f"""
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="grey" rgba="0.6 0.6 0.6 1"/></asset>
  <worldbody>
    <geom type="plane" size="0 0 0.1" rgba="0.4 0.45 0.4 1"/>
    <geom type="box" size="0.25 0.4 0.2" pos="1.3 0.75 0.2" material="grey"/>
    <geom type="box" size="0.05 0.4 0.05" pos="1.5 0.75 0.45" rgba="0.5 0.3 0.2 1"/>
    <geom type="box" size="0.05 0.05 0.003" pos="1.5 0.75 0.503" rgba="0.2 0.2 0.8 1"/>
    <body pos="1.3 0.75 0.425"><freejoint/>
      <geom type="box" size="0.025 0.025 0.025" rgba="0.9 0.1 0.1 1"/></body>
    <body name="gripper" pos="1.3 0.75 0.6"><freejoint/>
      <geom type="box" size="0.03 0.05 0.02" rgba="0.3 0.3 0.3 1"/>
      <geom type="box" size="0.01 0.008 0.03" pos="0 0.035 -0.045" rgba="0.3 0.3 0.3 1"/>
      <geom type="box" size="0.01 0.008 0.03" pos="0 -0.035 -0.045" rgba="0.3 0.3 0.3 1"/>
      <geom type="capsule" size="0.012 0.08" pos="0 0 0.1" rgba="0.8 0.8 0.8 1"/>
      <geom type="capsule" size="0.012 0.06" pos="0 0 0.2" euler="0 60 0" rgba="0.8 0.8 0.8 1"/>
      <geom type="capsule" size="0.012 0.06" pos="0 0 0.3" euler="0 30 0" rgba="0.8 0.8 0.8 1"/>
      <geom type="sphere" size="0.02" pos="0 0 0.18" rgba="0.8 0.8 0.8 1"/>
      <geom type="sphere" size="0.02" pos="0 0 0.28" rgba="0.8 0.8 0.8 1"/>
    </body>
    <geom type="sphere" size="0.05" pos="1.1 0.5 0.45" rgba="0.1 0.8 0.1 1"/>
    <geom type="capsule" size="0.02 0.1" pos="1.2 1.0 0.42" euler="90 0 0" rgba="0.9 0.9 0.1 1"/>
    <camera name="front" pos="1.8 0.75 0.6" fovy="50"
            xyaxes="{_xml_vec(render.look_at_xyaxes((1.8, 0.75, 0.6), _LOOK_AT))}"/>
  </worldbody>
</mujoco>
"""


# --------------------------------------------------------------------------------------------
# Scenes: (mjx model, batched data, {name: Camera}) at the requested size
# --------------------------------------------------------------------------------------------


def _resized(mj_model, cameras: dict, size: int, method: str) -> dict:
    return {name: render.Camera(mj_model, dataclasses.replace(
        cam.config, height=size, width=size, method=method)) for name, cam in cameras.items()}


def _test_scene(envs: int):
    mj_model = mujoco.MjModel.from_xml_string(TEST_SCENE)
    mjx_model = mjx.put_model(mj_model)
    # jitted: run op by op, mjx.forward would compile each of its many small ops
    forward = jax.jit(mjx.forward)
    data = forward(mjx_model, mjx.make_data(mjx_model))
    # different cube / gripper positions per world so no two images are alike
    offsets = jax.random.uniform(jax.random.key(0), (envs, 2, 3), minval=-0.05, maxval=0.05)
    qpos = jnp.broadcast_to(data.qpos, (envs, mj_model.nq))
    qpos = qpos.at[:, 0:3].add(offsets[:, 0]).at[:, 7:10].add(offsets[:, 1])
    batch = jax.jit(jax.vmap(lambda q: mjx.forward(mjx_model, data.replace(qpos=q))))(qpos)
    camera = render.Camera(mj_model, render.CameraConfig("front", 64, 64))
    return mj_model, mjx_model, batch, {"front": camera}


def _find(obj, cls, depth: int = 2):
    """The first attribute of `obj` (or of its attributes, `depth` levels down) of type cls."""
    if isinstance(obj, cls):
        return obj
    if depth == 0 or not hasattr(obj, "__dict__"):
        return None
    for value in vars(obj).values():
        found = _find(value, cls, depth - 1)
        if found is not None:
            return found
    return None


def _task_scene(name: str, envs: int):
    env = registry.make(name)
    mj_model, mjx_model = _find(env, mujoco.MjModel), _find(env, mjx.Model)
    if mj_model is None or mjx_model is None:
        raise RuntimeError(f"task {name!r} holds no MjModel / mjx.Model attribute")
    cameras = getattr(env, "cameras", None) or getattr(env, "_cameras", None) or {}
    if not cameras:  # fall back to every MJCF camera, all primitive geoms
        cameras = {mj_model.camera(i).name: render.Camera(
            mj_model, render.CameraConfig(mj_model.camera(i).name, 64, 64))
            for i in range(mj_model.ncam)}
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), envs))
    batch = jax.tree_util.tree_leaves(states, is_leaf=lambda x: isinstance(x, mjx.Data))
    batch = next(x for x in batch if isinstance(x, mjx.Data))
    return mj_model, mjx_model, batch, dict(cameras)


# --------------------------------------------------------------------------------------------
# Timing
# --------------------------------------------------------------------------------------------


def _time(fn, args, repeats: int) -> tuple[float, float]:
    """(compile + first call seconds, seconds per call)."""
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(*args))
    return compile_s, (time.perf_counter() - start) / repeats


def _bench(scene: str, method: str, mj_model, mjx_model, batch, cameras: dict, args) -> dict:
    cameras = _resized(mj_model, cameras, args.size, method)
    fn = jax.jit(jax.vmap(lambda m, d: render.render_cameras(cameras, m, d), in_axes=(None, 0)))
    envs = int(jax.tree_util.tree_leaves(batch)[0].shape[0])
    record = {"bench": "render", "scene": scene, "method": method, "cameras": sorted(cameras),
              "envs": envs, "height": args.size, "width": args.size,
              "render_geoms": {k: int(c.geom_ids.size) for k, c in cameras.items()},
              "device": jax.devices()[0].device_kind, "backend": jax.default_backend()}
    try:
        compile_s, per_call = _time(fn, (mjx_model, batch), args.repeats)
    except Exception as error:  # e.g. out of memory on the mjx.ray path; report, keep going
        return {**record, "error": f"{type(error).__name__}: {str(error)[:300]}"}
    return {**record, "compile_s": round(compile_s, 3), "seconds_per_call": per_call,
            "env_steps_per_s": envs / per_call, "frames_per_s": envs * len(cameras) / per_call}


def _scene_records(scene: str, args) -> list[dict]:
    if scene == "test":
        loaded = _test_scene(args.envs)
    elif scene in registry.list_envs():
        loaded = _task_scene(scene, args.envs)
    else:
        return [{"bench": "render", "scene": scene, "skipped": "not a registered task id"}]
    mj_model, mjx_model, batch, cameras = loaded
    first = dict([next(iter(cameras.items()))])
    records = [_bench(scene, method, mj_model, mjx_model, batch, first, args)
               for method in args.methods]
    if len(cameras) > 1:
        records.append(_bench(scene, "primitive", mj_model, mjx_model, batch, cameras, args))
    return records


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=pathlib.Path)
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--scenes", default=",".join(DEFAULT_SCENES))
    parser.add_argument("--methods", default=",".join(render.METHODS))
    args = parser.parse_args(argv)
    args.methods = [m for m in args.methods.split(",") if m]
    unknown = sorted(set(args.methods) - set(render.METHODS))
    if unknown:
        parser.error(f"unknown method(s) {unknown}; valid: {list(render.METHODS)}")
    path = common.results_path(args.out)
    base = {"date": common.utc_date(), "card": common.card_name(),
            "command": common.command_line(argv, "benchmarks.render_bench"),
            "git_sha": common.git_sha()}
    for scene in (s for s in args.scenes.split(",") if s):
        for record in _scene_records(scene, args):
            line = json.dumps({**base, **record}, default=lambda x: np.asarray(x).tolist())
            print(line, flush=True)
            common.append_record(json.loads(line), path)


if __name__ == "__main__":
    main()

"""A scripted feedback controller for ``noisy_monkey``: evidence that the handholds are reachable.

The controller reads the clean simulator state (it is not a policy of the task's streams). Its
idea is an acrobot's: the body hangs from the holding hand like a pendulum, and the holding arm,
the hips and the abdomen move in step with the swing's phase to pump energy into it, while the
free arm points at the next handhold (two-link inverse kinematics) and grabs as soon as it is
within reach. The hand that still holds the previous handhold lets go as soon as the other has
grabbed (the task keeps it 15 steps).

Each pumped joint follows bias + amplitude · sin(phase + offset), where the phase is the angle
of the swing's (angle, rate / ω) point. ``TUNED`` holds parameters found by the cross-entropy
search in :func:`search` (``python -m experiments.monkey_controller --search``); without
``--search`` the command rolls the tuned controller out and prints the handholds it reached.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import registry
from envs_mjx.tasks import noisy_monkey as nm

SWING_RATE = math.sqrt(9.81 / 0.55)   # ω of a 0.55 m pendulum: scales the rate in the phase
PARAMETERS = ("shoulder_bias", "shoulder_amp", "shoulder_offset",
              "elbow_bias", "elbow_amp", "elbow_offset",
              "hip_bias", "hip_amp", "hip_offset", "abdomen_amp", "abdomen_offset")
TUNED_VALUES = {"shoulder_bias": -2.3486, "shoulder_amp": 1.0158, "shoulder_offset": 0.5683,
                "elbow_bias": 0.7954, "elbow_amp": 0.8726, "elbow_offset": 0.4435,
                "hip_bias": 0.7578, "hip_amp": 0.1989, "hip_offset": -0.5396,
                "abdomen_amp": 0.563, "abdomen_offset": -0.3881}
TUNED = np.asarray([TUNED_VALUES[name] for name in PARAMETERS], np.float32)


def reach_angles(shoulder: jax.Array, target: jax.Array, pitch: jax.Array):
    """(shoulder, elbow) joint angles pointing an arm from ``shoulder`` at ``target`` (x, z)."""
    dx, dz = target[0] - shoulder[0], target[1] - shoulder[1]
    lower = nm.FOREARM + nm.HAND_OFFSET
    distance = jnp.clip(jnp.hypot(dx, dz), abs(lower - nm.UPPER_ARM) + 1e-3, nm.REACH - 1e-4)
    cos_elbow = (distance ** 2 - nm.UPPER_ARM ** 2 - lower ** 2) / (2 * nm.UPPER_ARM * lower)
    elbow = jnp.arccos(jnp.clip(cos_elbow, -1.0, 1.0))
    inner = jnp.arctan2(lower * jnp.sin(elbow), nm.UPPER_ARM + lower * jnp.cos(elbow))
    return jnp.arctan2(dx, dz) - inner - pitch, elbow


def swing_phase(torso, velocity, pivot):
    """Angle of the torso about the pivot from straight down, and the swing phase."""
    dx, dz = torso[0] - pivot[0], torso[2] - pivot[2]
    angle = jnp.arctan2(dx, -dz)
    rate = (velocity[0] * -dz + velocity[2] * dx) / (dx ** 2 + dz ** 2)
    return angle, jnp.arctan2(rate / SWING_RATE, angle)


def act(scene: nm.Scene, data, next_hold: jax.Array, params: jax.Array) -> jax.Array:
    """The 15-d action for the current state."""
    p = dict(zip(PARAMETERS, params))
    free = next_hold % 2                          # the hand that takes the next handhold
    pivot_hand = 1 - free
    hold = nm.holding(scene, data)
    anchors = nm.anchor_positions(scene, data)
    pitch = data.qpos[2]
    torso = data.qpos[jnp.array([0, 1])]
    _, phase = swing_phase(jnp.stack([torso[0], 0.0, torso[1]]),
                           jnp.stack([data.qvel[0], 0.0, data.qvel[1]]), anchors[pivot_hand])
    upper_arms = jnp.asarray([scene.mj_model.body(f"{s}_upper_arm").id for s in nm.HANDS])
    shoulder = data.xpos[upper_arms[free]][jnp.array([0, 2])]
    target = scene.holds[jnp.minimum(next_hold, nm.NUM_HOLDS - 1)][jnp.array([0, 2])]
    reach_shoulder, reach_elbow = reach_angles(shoulder, target, pitch)
    pump = {name: p[f"{name}_amp"] * jnp.sin(phase + p[f"{name}_offset"])
            for name in ("shoulder", "elbow", "hip", "abdomen")}
    pivot_shoulder = p["shoulder_bias"] + pump["shoulder"]
    pivot_elbow = jnp.clip(p["elbow_bias"] + pump["elbow"], 0.0, math.radians(150))
    hip = p["hip_bias"] + pump["hip"]
    hands = jnp.arange(len(nm.HANDS))
    shoulders = jnp.where(hands == free, reach_shoulder, pivot_shoulder)
    elbows = jnp.where(hands == free, reach_elbow, pivot_elbow)
    per_kind = {"abdomen": [pump["abdomen"]], "hip": [hip, hip],
                "knee": [nm.KNEE_TARGET, nm.KNEE_TARGET], "ankle": [0.0, 0.0],
                "shoulder": list(shoulders), "elbow": list(elbows), "wrist": [0.0, 0.0]}
    targets = jnp.stack([jnp.asarray(per_kind[nm.joint_kind(name)][
        0 if name.startswith("left") or name == "abdomen_y" else 1], jnp.float32)
        for name in nm.JOINTS])
    offsets = jnp.clip((targets - data.qpos[nm.ROOT_DOFS:]) / scene.half_range, -1.0, 1.0)
    # the free hand grabs when it can; while both hold, it lets go (the task keeps it 15 steps)
    signals = jnp.where(hands == free, jnp.where(hold[free], -1.0, 1.0), 1.0)
    return jnp.concatenate([offsets, signals])


# --------------------------------------------------------------------------------------------
# Rollouts and the search
# --------------------------------------------------------------------------------------------


def make_rollout(env: nm.NoisyMonkey, num_steps: int):
    """jit(vmap) over parameter sets: (handholds reached, closest approach to the handhold
    that was next when the episode ended) of one episode of at most ``num_steps`` steps."""
    scene = env.scene

    def one(params):
        first = env.reset(jax.random.key(0))

        def body(carry, _):
            state, done, closest = carry
            action = act(scene, state.physics, state.info["next_hold"], params)
            nxt = env.step(state, action)
            target = scene.holds[jnp.minimum(nxt.info["next_hold"], nm.NUM_HOLDS - 1)]
            free = nxt.info["next_hold"] % 2
            distance = jnp.linalg.norm(nm.hand_positions(scene, nxt.physics)[free] - target)
            closest = jnp.where(nxt.metrics["handhold_reached"] > 0, 10.0,
                                jnp.minimum(closest, distance))
            keep = lambda new, old: jnp.where(done, old, new)   # noqa: E731
            state = jax.tree.map(keep, nxt, state)
            closest = keep(closest, carry[2])
            return (state, done | nxt.terminated, closest), None

        init = (first, jnp.zeros((), bool), jnp.float32(10.0))
        (last, _, closest), _ = jax.lax.scan(body, init, None, length=num_steps)
        return last.info["next_hold"], closest

    return jax.jit(jax.vmap(one))


def objective(reached, closest):
    return np.asarray(reached, np.float64) - np.minimum(np.asarray(closest, np.float64), 1.0)


def search(env, num_steps: int, generations: int, population: int, seed: int = 0,
           start=None, spread: float = 0.8):
    """Cross-entropy search over the controller's parameters (angles in radians)."""
    rng = np.random.default_rng(seed)
    rollout = make_rollout(env, num_steps)
    mean = np.zeros(len(PARAMETERS)) if start is None else np.asarray(start, np.float64)
    std = np.full(len(PARAMETERS), spread)
    elite = max(2, population // 5)
    best = (-np.inf, mean)
    for generation in range(generations):
        candidates = mean + std * rng.standard_normal((population, len(PARAMETERS)))
        candidates[0] = best[1]
        began = time.time()
        reached, closest = rollout(jnp.asarray(candidates, jnp.float32))
        scores = objective(reached, closest)
        order = np.argsort(-scores)
        if scores[order[0]] > best[0]:
            best = (scores[order[0]], candidates[order[0]])
        top = candidates[order[:elite]]
        mean, std = top.mean(0), top.std(0) + 0.02
        print(f"generation {generation}: best {scores[order[0]]:.3f} (overall {best[0]:.3f}), "
              f"reached {np.asarray(reached)[order[0]]}, {time.time() - began:.1f} s",
              flush=True)
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--search", action="store_true")
    parser.add_argument("--generations", type=int, default=20)
    parser.add_argument("--population", type=int, default=32)
    parser.add_argument("--steps", type=int, default=448)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    env = registry.make("noisy_monkey")
    if args.search:
        score, params = search(env, args.steps, args.generations, args.population, args.seed,
                               start=TUNED)
        print(json.dumps({"objective": float(score),
                          "params": dict(zip(PARAMETERS, np.round(params, 4).tolist()))}))
        return 0
    reached, closest = make_rollout(env, args.steps)(jnp.asarray(TUNED)[None])
    print(json.dumps({"handholds_reached": int(reached[0]), "spacing_m": nm.HOLD_SPACING}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

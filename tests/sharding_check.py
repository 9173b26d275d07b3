"""Runs for tests/test_sharding.py in a process of its own, where XLA_FLAGS (set by the test
before jax starts: ``--xla_force_host_platform_device_count``) gives several CPU devices.

    python -m tests.sharding_check agent OUT      # real agent, 4 seeds: 1 device vs 4 devices
    python -m tests.sharding_check fake OUT       # FakeAgent through train with seeds and
                                                  # envs sharded; restored on another layout
    python -m tests.sharding_check multihost OUT  # one process of a jax.distributed run

Each mode writes raw results (``OUT/<mode>.npz`` arrays, ``OUT/<mode>.json`` shardings and
facts) for the test to check; nothing is asserted here.
"""

from __future__ import annotations

import json
import pathlib
import sys

import jax
import numpy as np

AGENT_ARGS = ["--env=blind_nav", "--configs=debug", "--steps=100000", "--seeds=4",
              "--task.episode_length=12", "--task.grid_size=4", "--run.chunk_steps=2"]


def flat(tree, prefix: str) -> dict:
    """``{prefix/<key path>: numpy array}`` of a pytree."""
    leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))[0]
    return {f"{prefix}{jax.tree_util.keystr(path)}": np.asarray(x) for path, x in leaves}


def describe(tree) -> dict:
    """Per leaf: the sharding's type, spec and mesh, and which seeds each device holds."""
    described = {}
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        sharding = x.sharding
        mesh = getattr(sharding, "mesh", None)
        spec = getattr(sharding, "spec", None)
        described[jax.tree_util.keystr(path)] = {
            "type": type(sharding).__name__,
            "spec": None if spec is None else [s if s is None else str(s) for s in spec],
            "mesh": None if mesh is None else dict(mesh.shape),
            "shape": list(x.shape),
            "seeds_by_device": sorted([shard.device.id, *shard.index[0].indices(x.shape[0])[:2]]
                                      for shard in x.addressable_shards)}
    return described


def write(out: pathlib.Path, mode: str, arrays: dict, facts: dict) -> None:
    np.savez(out / f"{mode}.npz", **arrays)
    (out / f"{mode}.json").write_text(json.dumps(facts))


# --------------------------------------------------------------------------------------------
# The real agent: 4 seeds on 1 device and on 4 devices, checkpoints of the sharded state
# --------------------------------------------------------------------------------------------


def two_chunks(setup, checkpoint_dir=None):
    """init, prefill, two smallest chunks; with ``checkpoint_dir`` a checkpoint after the first
    chunk. Returns (states on device after init and after chunk 2, host copies, outputs)."""
    from scaffolder_jax.runtime.checkpoint import Checkpointer
    from scaffolder_jax.runtime.chunk import (
        full_chunk,
        host_counters,
        make_prefill,
        make_train_chunk,
    )
    from scaffolder_jax.runtime.seeds import init_run_state

    chunk = make_train_chunk(setup)
    initial = init_run_state(setup)
    initial_shardings = describe(initial)
    state = make_prefill(setup)(initial)
    state, first = chunk(state, full_chunk(setup))
    after_first = jax.device_get(state)
    if checkpoint_dir is not None:
        checkpointer = Checkpointer(checkpoint_dir)
        checkpointer.save(int(host_counters(state)["env_steps"][0]), state)
        checkpointer.close()
    state, second = chunk(state, full_chunk(setup))
    return {"chunk": chunk, "state": state, "initial_shardings": initial_shardings,
            "after_first": after_first, "outputs": (first, second)}


def agent_mode(out: pathlib.Path) -> None:
    from experiments import run as cli
    from experiments import experiment as experiment_lib
    from scaffolder_jax.runtime.checkpoint import Checkpointer
    from scaffolder_jax.runtime.chunk import full_chunk
    from scaffolder_jax.runtime.seeds import abstract_run_state

    one = experiment_lib.build(experiment_lib.parse_args(AGENT_ARGS + ["--devices=1"]))
    four = experiment_lib.build(experiment_lib.parse_args(AGENT_ARGS))        # default: all visible devices
    unsharded = two_chunks(one)
    arrays = flat(unsharded["after_first"], "one/after_first")
    sharded = two_chunks(four, out / "ckpt")
    first, second = sharded["outputs"]
    arrays.update({**flat(unsharded["outputs"], "one/out"), **flat(unsharded["state"], "one/state"),
              **flat(sharded["outputs"], "four/out"), **flat(sharded["state"], "four/state"),
              **flat(sharded["after_first"], "four/after_first")})
    facts = {"devices": jax.device_count(), "mesh": dict(four.mesh.shape),
             "one_mesh": one.mesh is None,
             "initial": sharded["initial_shardings"], "final": describe(sharded["state"]),
             "outputs": describe(second), "abstract": {
                 jax.tree_util.keystr(p): str(x.sharding) for p, x in
                 jax.tree_util.tree_flatten_with_path(abstract_run_state(four))[0][:3]}}
    del sharded["state"]

    # Restore the sharded checkpoint sharded, continue one chunk; and onto one device.
    checkpointer = Checkpointer(out / "ckpt")
    restored = checkpointer.restore(abstract_run_state(four))
    facts["restored"] = describe(restored)
    restored, again = sharded["chunk"](restored, full_chunk(four))
    arrays.update({**flat(again, "restored/out"), **flat(restored, "restored/state")})
    on_one = checkpointer.restore(abstract_run_state(one))
    facts["restored_on_one"] = sorted({type(x.sharding).__name__
                                       for x in jax.tree.leaves(on_one)})
    arrays.update(flat(on_one, "restored_on_one/state"))
    checkpointer.close()

    facts["bad_devices"] = [cli_error(cli, AGENT_ARGS + [flag]) for flag in
                            ("--devices=3", "--devices=8", "--run.env_devices=3")]
    write(out, "agent", arrays, facts)


def cli_error(cli, argv) -> tuple[int, str]:
    """Exit code and stderr of ``experiments.run.main(argv)`` (it must fail before training)."""
    import contextlib
    import io

    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        code = cli.main(argv + ["--logdir=/nonexistent/never_written"])
    return code, stderr.getvalue()


# --------------------------------------------------------------------------------------------
# The fake agent through train: env sharding, resume on another layout
# --------------------------------------------------------------------------------------------


def fake_setup(steps: int, devices: int, env_devices: int):
    from scaffolder_jax.dreamer import programs as dreamer_programs
    from scaffolder_jax.runtime.config import RunConfig
    from tests.fake_agent import FakeAgent, FakeAgentConfig, TinyEnv

    env, config = TinyEnv(), FakeAgentConfig()
    run = RunConfig(steps=steps, num_envs=4, train_ratio=4, replay_size=32,
                         eval_every=10**9, eval_episodes=2, chunk_steps=8, seeds=(0, 1),
                         save_every=1e9, video=False, devices=devices,
                         env_devices=env_devices)
    agent = FakeAgent(config, env.obs_spec, env.action_spec)
    return dreamer_programs.make_setup(env, agent, run, config.batch_size, config.batch_length)


def fake_budget(chunks: int) -> int:
    schedule = fake_setup(10**6, 1, 1).schedule
    return schedule.prefill_steps * schedule.num_envs + chunks * schedule.chunk_env_steps


def fake_mode(out: pathlib.Path) -> None:
    """``train`` for 2 chunks with the seeds and envs sharded over 4 devices (2 x 2); the
    same 2 chunks on one device from the loop's functions as the reference; the run's
    checkpoint restored with the seeds over 2 devices and the envs unsplit."""
    from scaffolder_jax.runtime.checkpoint import Checkpointer
    from scaffolder_jax.runtime.chunk import (
        full_chunk,
        host_counters,
        make_prefill,
        make_train_chunk,
    )
    from scaffolder_jax.runtime.host_loop import chunk_records, train
    from scaffolder_jax.runtime.seeds import abstract_run_state, init_run_state

    split = train(fake_setup(fake_budget(2), 4, 2), out / "split")
    facts = {"split": describe(split), "budget": fake_budget(2)}
    one = fake_setup(fake_budget(2), 1, 1)
    chunk = make_train_chunk(one)
    straight = make_prefill(one)(init_run_state(one))
    records = []
    for _ in range(2):
        straight, outputs = chunk(straight, full_chunk(one))
        records += chunk_records(outputs, host_counters(straight))
    facts["one_records"] = records
    checkpointer = Checkpointer(out / "split" / "checkpoints")
    restored = checkpointer.restore(abstract_run_state(fake_setup(fake_budget(2), 2, 1)))
    checkpointer.close()
    facts["restored"] = describe(restored)
    write(out, "fake", {**flat(straight, "one/state"), **flat(split, "split/state"),
                        **flat(restored, "restored/state")}, facts)


# --------------------------------------------------------------------------------------------
# One process of a two-process jax.distributed run
# --------------------------------------------------------------------------------------------


def multihost_mode(out: pathlib.Path) -> None:
    from scaffolder_jax.runtime import distributed

    started = distributed.initialize()
    mesh = distributed.make_mesh(0, 1, num_seeds=4, num_envs=2)
    sharding = distributed.seed_sharding(mesh)
    per_seed = jax.jit(lambda: jax.numpy.arange(4.0) * 10.0, out_shardings=sharding)()
    plus_one = jax.jit(lambda x: x + 1.0, in_shardings=sharding, out_shardings=sharding)
    result = plus_one(per_seed)
    facts = {"started": started, "process": jax.process_index(),
             "processes": jax.process_count(), "devices": jax.device_count(),
             "local_devices": jax.local_device_count(), "mesh": dict(mesh.shape),
             "fully_addressable": result.is_fully_addressable,
             "gathered": distributed.to_host(result).tolist(),
             "first": np.asarray(distributed.addressable(result[0])).tolist(),
             "main": distributed.is_main_process()}
    (out / f"multihost_{jax.process_index()}.json").write_text(json.dumps(facts))


def main(argv) -> int:
    """``argv``: a comma list of modes (run in this one process, in order) and the folder."""
    modes, out = argv[0].split(","), pathlib.Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    for mode in modes:
        {"agent": agent_mode, "fake": fake_mode, "multihost": multihost_mode}[mode](out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

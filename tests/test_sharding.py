"""Seeds (and envs) sharded over several devices, checked on 4 forced CPU devices.

XLA_FLAGS must be set before jax starts, and this process's jax has started already (conftest),
so the runs happen in one subprocess (tests/sharding_check.py) with
``--xla_force_host_platform_device_count=4``; the tests here check what it wrote:

- the real agent (debug size, blind_nav, the smallest chunk: 1 env step and 2 updates), 4 seeds on
  1 device vs 4 devices: every leaf is a NamedSharding with the seed axis over the mesh's
  ``seeds`` axis, one seed per device, from initialisation to the outputs of the second chunk;
  the metrics and states agree to float32 rounding. They are NOT bit-identical on CPU: each device
  runs the program for a batch of 1 seed instead of 4, and XLA fuses and reduces that shape in a
  different order. Measured after 2 chunks: metrics within 8e-7 relative, parameters within
  1.5e-6; the test allows |a - b| <= 2e-6 * max(1, |a|). Integer and boolean leaves (counters,
  replay flags, actions) are identical;
- the sharded checkpoint restores sharded (and the chunk after it is bit-identical to the chunk
  that followed the save) and onto one device (bit-identical values);
- the fake agent through ``train`` with seeds and envs split over a 2 x 2 mesh matches the
  one-device reference exactly (its records included), and its checkpoint restores onto another
  layout;
- the command line refuses device counts that do not fit, naming the numbers;
- two processes joined by ``distributed.initialize`` from the standard variables see one mesh.
"""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from experiments import run as cli
from experiments import experiment as experiment_lib
from scaffolder_jax.runtime import distributed
from scaffolder_jax.runtime.logger import read_jsonl
from scaffolder_jax.runtime.seeds import state_sharding

TOLERANCE = 2e-6

# The tests reading ``results`` wait on one subprocess that compiles the real agent for 1 and 4
# devices and the fake agent for a 2 x 2 mesh: about 2 minutes on two cores, so they are marked
# slow (`pytest -m slow tests/test_sharding.py` runs them). Multi-device training needs them.


def subprocess_env(devices: int, **extra) -> dict:
    """This process's environment (conftest's XLA_FLAGS and compile cache included) with
    ``devices`` forced CPU devices."""
    forced = f"--xla_force_host_platform_device_count={devices}"
    flags = " ".join([os.environ.get("XLA_FLAGS", ""), forced]).strip()
    return {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": flags, **extra}


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharding")
    done = subprocess.run([sys.executable, "-m", "tests.sharding_check", "agent,fake", str(out)],
                          env=subprocess_env(4), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-5000:]
    loaded = {mode: (dict(np.load(out / f"{mode}.npz")),
                     json.loads((out / f"{mode}.json").read_text())) for mode in ("agent", "fake")}
    return {**loaded, "out": out}


def pairs(arrays: dict, left: str, right: str):
    """(key, left array, right array) for every key under ``left`` (``right`` swapped in)."""
    found = [(key[len(left):], value) for key, value in arrays.items() if key.startswith(left)]
    assert found, left
    return [(key, value, arrays[right + key]) for key, value in found]


def assert_close(a, b, key):
    if a.dtype.kind == "f":
        error = np.abs(a.astype(np.float64) - b) / np.maximum(1.0, np.abs(a))
        assert error.size == 0 or error.max() <= TOLERANCE, (key, error.max())
    else:
        np.testing.assert_array_equal(a, b, err_msg=key)


def one_seed_per_device(leaf) -> bool:
    return leaf["seeds_by_device"] == [[d, d, d + 1] for d in range(4)]


# --------------------------------------------------------------------------------------------
# The real agent, 4 seeds: 1 device vs 4 devices
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_sharded_and_unsharded_runs_give_the_same_metrics_and_state(results):
    arrays, _ = results["agent"]
    compared = pairs(arrays, "one/", "four/")
    assert len(compared) > 300  # both chunks' metrics and every state leaf, after both chunks
    assert any("loss/" in key for key, _, _ in compared)
    for key, unsharded, sharded in compared:
        assert unsharded.shape == sharded.shape, key
        assert_close(unsharded, sharded, key)
    # The comparison can fail: the seeds differ from each other by far more than the tolerance.
    params = arrays["one/state.agent.params['wm']['rssm']['gru']['kernel']"]
    assert np.abs(params[0] - params[1]).max() > 1e-2


@pytest.mark.slow
@pytest.mark.parametrize("when", ["initial", "final", "restored", "outputs"])
def test_every_leaf_is_sharded_one_seed_per_device(results, when):
    arrays, facts = results["agent"]
    assert facts["devices"] == 4 and facts["mesh"] == {"seeds": 4, "envs": 1}
    assert facts["one_mesh"]  # --devices=1: no mesh, the run stays on one device
    leaves = facts[when]
    prefix = "one/out[1]" if when == "outputs" else "one/state"
    assert len(leaves) == sum(key.startswith(prefix) for key in arrays) > 20  # every leaf
    for path, leaf in leaves.items():
        assert leaf["type"] == "NamedSharding", path
        assert leaf["spec"][0] == "seeds" and set(leaf["spec"][1:]) <= {None}, path
        assert leaf["mesh"] == {"seeds": 4, "envs": 1} and leaf["shape"][0] == 4, path
        assert one_seed_per_device(leaf), (path, leaf["seeds_by_device"])


@pytest.mark.slow
def test_sharded_checkpoint_restores_sharded_and_onto_one_device(results):
    arrays, facts = results["agent"]
    # Restored sharded, then one chunk: exactly the chunk that followed the save.
    for key, restored, straight in pairs(arrays, "restored/state", "four/state"):
        np.testing.assert_array_equal(restored, straight, err_msg=key)
    for key, restored, straight in pairs(arrays, "restored/out", "four/out[1]"):
        np.testing.assert_array_equal(restored, straight, err_msg=key)
    # Restored for one device: the saved values, on one device.
    assert facts["restored_on_one"] == ["SingleDeviceSharding"]
    for key, restored, saved in pairs(arrays, "restored_on_one/state", "four/after_first"):
        np.testing.assert_array_equal(restored, saved, err_msg=key)


@pytest.mark.slow
def test_device_counts_that_do_not_fit_exit_2_naming_the_numbers(results):
    _, facts = results["agent"]
    (three, message3), (eight, message8), (env3, message_env) = facts["bad_devices"]
    assert three == eight == env3 == 2
    assert "4 seed(s) do not divide evenly over 3 device(s)" in message3
    assert "--devices=8 but only 4 device(s) are visible" in message8
    assert "run.env_devices=3 must be >= 1 and divide the 4 device(s)" in message_env


# --------------------------------------------------------------------------------------------
# The fake agent through train: seeds and envs over a 2 x 2 mesh
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_env_sharded_training_matches_one_device_exactly(results):
    arrays, facts = results["fake"]
    compared = pairs(arrays, "one/state", "split/state")
    for key, unsharded, sharded in compared:
        np.testing.assert_array_equal(unsharded, sharded, err_msg=key)
    assert np.asarray(arrays["one/state.counters['env_steps']"]).tolist() == [facts["budget"]] * 2


@pytest.mark.slow
def test_env_sharding_splits_envs_and_replay_and_replicates_the_agent(results):
    _, facts = results["fake"]
    leaves = facts["split"]
    by_pair = [[0, 0, 1], [1, 0, 1], [2, 1, 2], [3, 1, 2]]  # devices 0,1: seed 0; 2,3: seed 1
    for path, leaf in leaves.items():
        assert leaf["mesh"] == {"seeds": 2, "envs": 2} and leaf["seeds_by_device"] == by_pair
        if path.startswith((".env", ".carry", ".explore")):
            assert leaf["spec"] == ["seeds", "envs"], path
        elif path.startswith(".replay.steps"):
            assert leaf["spec"] == ["seeds", None, "envs"], path
        else:
            assert leaf["spec"] == ["seeds"], path
    assert any(p.startswith(".replay.steps") for p in leaves) and ".explore" in leaves


@pytest.mark.slow
def test_env_sharded_train_logs_the_reference_records_and_restores_on_another_layout(results):
    arrays, facts = results["fake"]
    logged = read_jsonl(results["out"] / "split" / "metrics.jsonl")
    assert len(facts["one_records"]) == len(logged) == 4  # 2 chunks x 2 seeds
    assert [{k: v for k, v in r.items() if not k.startswith("perf/") and k not in
             ("step", "seed")} for r in logged] == facts["one_records"]
    scores = read_jsonl(results["out"] / "split" / "scores.jsonl")
    assert {(r["step"], r["policy"]) for r in scores} == {
        (step, policy) for step in (0, facts["budget"]) for policy in ("target", "explore")}
    for key, restored, saved in pairs(arrays, "restored/state", "split/state"):
        np.testing.assert_array_equal(restored, saved, err_msg=key)
    for leaf in facts["restored"].values():
        assert leaf["mesh"] == {"seeds": 2, "envs": 1}
        assert leaf["seeds_by_device"] == [[0, 0, 1], [1, 1, 2]]


# --------------------------------------------------------------------------------------------
# One device, the command line, multi-host start-up
# --------------------------------------------------------------------------------------------


def test_one_device_needs_no_mesh_and_refuses_more(capsys):
    assert distributed.make_mesh(0, 1, num_seeds=3, num_envs=2) is None
    assert distributed.make_mesh(1, 1, num_seeds=3, num_envs=2) is None
    assert experiment_lib.parse_args(["--env=blind_nav"]).run.devices == 0   # default: all visible
    assert experiment_lib.parse_args(["--env=blind_nav", "--devices=2"]).run.devices == 2
    assert cli.main(["--env=blind_nav", "--configs=debug", "--devices=2",
                     "--logdir=/nonexistent/never_written"]) == 2
    assert "--devices=2 but only 1 device(s) are visible (cpu)" in capsys.readouterr().err
    with pytest.raises(distributed.DeviceLayoutError, match="env_devices=2 must be >= 1 and"):
        distributed.make_mesh(1, 2, num_seeds=1, num_envs=4)
    setup = experiment_lib.build(experiment_lib.parse_args(["--env=blind_nav", "--configs=debug", "--seeds=3"]))
    assert setup.mesh is None and state_sharding(setup) is None


@pytest.mark.parametrize("environ, expected", [
    ({}, None),
    ({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"},
     {"coordinator_address": "h:1", "num_processes": 2, "process_id": 1}),
    ({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "1", "JAX_PROCESS_ID": "0"}, None),
    ({"SLURM_NTASKS": "4", "SLURM_STEP_NODELIST": "n[1-2]"}, {}),   # jax detects the rest
    ({"SLURM_NTASKS": "1", "SLURM_STEP_NODELIST": "n1"}, None),
    ({"SLURM_NTASKS": "4"}, None),                                  # sbatch shell, no step
    ({"OMPI_COMM_WORLD_SIZE": "2", "OMPI_COMM_WORLD_RANK": "0"}, {}),
])
def test_distributed_settings_follow_the_standard_variables(environ, expected):
    assert distributed.distributed_settings(environ) == expected


@pytest.mark.parametrize("environ, message", [
    ({"JAX_COORDINATOR_ADDRESS": "h:1"}, "JAX_NUM_PROCESSES, JAX_PROCESS_ID missing"),
    ({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "two", "JAX_PROCESS_ID": "0"},
     "JAX_NUM_PROCESSES='two' is not an integer"),
    ({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "2"},
     "0 <= JAX_PROCESS_ID < JAX_NUM_PROCESSES, got 2 and 2"),
])
def test_bad_distributed_variables_are_named(environ, message):
    with pytest.raises(ValueError, match=message):
        distributed.distributed_settings(environ)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


def test_two_processes_join_into_one_mesh(tmp_path):
    port = free_port()
    workers = [subprocess.Popen(
        [sys.executable, "-m", "tests.sharding_check", "multihost", str(tmp_path)],
        env=subprocess_env(2, JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
                           JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(index)),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for index in range(2)]
    logs = [worker.communicate(timeout=300)[0] for worker in workers]
    assert [w.returncode for w in workers] == [0, 0], "\n".join(log[-3000:] for log in logs)
    for index in range(2):
        facts = json.loads((tmp_path / f"multihost_{index}.json").read_text())
        assert facts["started"] and facts["process"] == index and facts["processes"] == 2
        assert (facts["devices"], facts["local_devices"]) == (4, 2)
        assert facts["mesh"] == {"seeds": 4, "envs": 1}
        assert not facts["fully_addressable"]   # each process holds 2 of the 4 seeds
        assert facts["gathered"] == [1.0, 11.0, 21.0, 31.0]
        assert facts["first"] == 1.0
        assert facts["main"] == (index == 0)


# --------------------------------------------------------------------------------------------
# benchmarks/scaling.py (measured on GPUs only; here its arithmetic and its input checks)
# --------------------------------------------------------------------------------------------


def test_scaling_benchmark_efficiency_and_arguments():
    from benchmarks import scaling

    assert scaling.efficiency(300.0, 100.0, 4) == 0.75
    assert scaling.efficiency(800.0, 100.0, 8) == 1.0
    args, extra = scaling.parse(["--env=blind_cube", "--seeds_per_device=1,8",
                                 "--run.video=false"])
    assert args.seeds_per_device == [1, 8] and extra == ["--run.video=false"]
    assert (args.devices, args.env_devices, args.method) == (0, 1, "scaffolder")
    with pytest.raises(SystemExit):
        scaling.parse(["--env=blind_cube", "--seeds_per_device=0"])
    with pytest.raises(SystemExit, match="N >= 2 devices; --devices=0 with 1 visible"):
        scaling.device_count(0)  # this process has one CPU device

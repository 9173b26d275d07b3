"""Multi-device scaling of the fused training chunk: 1 device vs N devices, seeds sharded.

    python -m benchmarks.scaling --env=blind_cube --method=scaffolder --seeds_per_device=1,8 \
        --out DIR [--devices=N] [--size=small] [--train_ratio=16] [--num_envs=4] [--chunks=2] \
        [--env_devices=1] [--configs=...] [--run.x=... ...]

For every seeds-per-device count S, the same configuration is measured twice in this process
(``benchmarks.throughput.measure``: compile and a first chunk, then ``--chunks`` timed chunks):
with S seeds on one device (``--devices=1``) and with N*S seeds sharded over N devices (N:
``--devices``, default all visible). Throughputs are aggregates over all seeds. Scaling
efficiency = (N-device throughput) / (N x 1-device throughput), for env steps/s and for
updates/s; 1.0 is perfect (seeds never communicate, so anything below 1 is the host, launch
overhead or a shared resource such as PCIe or the CPU).

With ``--env_devices=E`` the N-device runs split every seed's envs and replay over E devices:
each of the N/E groups of E devices holds S seeds (the agent's update is replicated inside a
group, so updates/s scale at best by N/E).

One record per measurement goes to ``DIR/<date>-<card>.jsonl`` (``bench: "scaling"``); the
N-device records carry the efficiencies and the 1-device numbers they are relative to. A
markdown table is printed at the end.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax

from benchmarks import common, throughput

COLUMNS = ["env", "method", "size", "devices", "seeds_per_device", "seeds", "num_envs",
           "env_steps_per_s", "updates_per_s", "env_steps_efficiency", "updates_efficiency",
           "compile_s", "peak_mem_gb"]


def parse(argv):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.scaling",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", required=True)
    parser.add_argument("--method", default="scaffolder")
    parser.add_argument("--size", default=None, help="model size (default: the task's)")
    parser.add_argument("--train_ratio", default=None, help="default: the task's")
    parser.add_argument("--num_envs", default=None, help="envs per seed (default: the task's)")
    parser.add_argument("--seeds_per_device", default="1,8", help="comma list")
    parser.add_argument("--devices", type=int, default=0, help="N (default: all visible)")
    parser.add_argument("--env_devices", type=int, default=1,
                        help="devices each seed's envs are split over in the N-device runs")
    parser.add_argument("--chunks", type=int, default=2, help="timed chunks after the first")
    parser.add_argument("--chunk_steps", type=int, default=None,
                        help="env steps per chunk (default: the run config's)")
    parser.add_argument("--configs", default="")
    parser.add_argument("--out", default="benchmarks/results")
    args, extra = common.parse_with_dotted(parser, argv)
    try:
        args.seeds_per_device = [int(s) for s in args.seeds_per_device.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--seeds_per_device={args.seeds_per_device}: give a comma list of counts")
    if not args.seeds_per_device or min(args.seeds_per_device) < 1:
        parser.error("--seeds_per_device needs counts >= 1")
    return args, extra


def efficiency(many: float, one: float, devices: int) -> float:
    """(N-device throughput) / (N x 1-device throughput)."""
    return many / (devices * one)


def device_count(requested: int) -> int:
    visible = jax.device_count()
    count = requested or visible
    if not 2 <= count <= visible:
        raise SystemExit(f"benchmarks.scaling compares 1 device with N >= 2 devices; "
                         f"--devices={requested} with {visible} visible device(s)")
    return count


def measure_layout(args, extra, seeds: int, devices: int, env_devices: int) -> dict:
    """One ``throughput.measure`` of ``seeds`` seeds sharded over ``devices`` devices."""
    from experiments import experiment as experiment_lib

    argv = throughput.experiment_argv(args, args.method, args.size, args.train_ratio, seeds,
                                      args.num_envs, extra)
    argv += [f"--devices={devices}", f"--run.env_devices={env_devices}"]
    experiment = experiment_lib.parse_args(argv)
    setup = experiment_lib.build(experiment)
    result = throughput.measure(setup, args.chunks)
    used = jax.devices()[:devices]
    return {"date": time.strftime("%Y-%m-%d", time.gmtime()), "card": common.card_name(),
            "device_kinds": sorted({d.device_kind for d in used}), "devices": devices,
            "env_devices": env_devices, "hosts": jax.process_count(), "env": args.env,
            "method": args.method, "size": experiment.size,
            "train_ratio": float(setup.run.train_ratio), "seeds": seeds,
            "seeds_per_device": seeds * env_devices // devices, "num_envs": setup.run.num_envs,
            **result, "command": common.command_line(), "git_sha": common.git_sha(),
            "bench": "scaling", "configs": args.configs, "overrides": list(extra)}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args, extra = parse(argv)
    devices = device_count(args.devices)
    path = common.results_path(args.out)
    records = []
    for per_device in args.seeds_per_device:
        one = measure_layout(args, extra, per_device, 1, 1)
        common.append_record(one, path)
        seeds = per_device * devices // args.env_devices
        many = measure_layout(args, extra, seeds, devices, args.env_devices)
        many.update(
            baseline_env_steps_per_s=one["env_steps_per_s"],
            baseline_updates_per_s=one["updates_per_s"],
            env_steps_efficiency=efficiency(many["env_steps_per_s"], one["env_steps_per_s"],
                                            devices),
            updates_efficiency=efficiency(many["updates_per_s"], one["updates_per_s"], devices))
        common.append_record(many, path)
        records += [one, many]
        print(common.markdown_table([one, many], COLUMNS), flush=True)
    print(common.markdown_table(records, COLUMNS))
    print(f"records appended to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

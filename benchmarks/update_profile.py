"""Where one update's time on the card goes: a profiler trace of a few ``Agent.update`` calls, each
kernel's time summed by the piece of the update it belongs to.

    python -m benchmarks.update_profile --out DIR [--env=blind_cube] [--method=scaffolder] \
        [--size=large] [--seeds=1] [--iters=5] [--precision=bfloat16] [--top=25] \
        [--agent.rssm.unroll=4 ...] [--keep_trace]
    python -m benchmarks.update_profile --from_trace FILE.xplane.pb.gz --iters=5 [--hlo FILE]

``throughput.py`` says how fast an update is and ``update_flops.py`` how much matmul work it
holds; neither says where the rest of the time goes. This script compiles the update as
``agent_update.py`` does (random replay data of the env's spec), runs it twice, then traces
``--iters`` updates with ``jax.profiler`` and reads the trace back (``jax.profiler.ProfileData``,
no TensorBoard needed). Each device kernel (on CPU: each XLA thunk) is matched to the HLO
instruction it ran, and through that instruction's ``op_name`` metadata to the update's named
scopes (``agent.UPDATE_PHASES``: world_models/observe, actors/imagine, critic, ...), forward or
backward (a ``transpose`` in the name stack is a backward pass). ``--agent.<field>=<value>``
overrides change the agent's config as experiments.run's do.

Per configuration, one JSON record: ``wall_ms`` (one traced update, host clock;
``untraced_ms`` the same without the profiler), ``device_ms`` (kernel
time per update, summed), ``busy_ms`` (the union of kernel intervals: time the device was doing
anything), ``kernels`` per update, ``matmul_ms`` (kernels of gemm/convolution instructions),
``phases`` (per scope path and direction: ms, kernels, matmul ms) and ``top`` (the ``--top``
instructions by time, with op, op_name and kind). A markdown table of the phases is printed.
``busy_ms`` well under ``wall_ms`` means the device waits (launches, host); ``matmul_ms`` well
under ``device_ms`` means elementwise and reduction kernels, not matmuls, decide the time.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import os
import re
import shutil
import sys
import tempfile
import time

import jax

from benchmarks import common
from benchmarks.agent_update import compiled_update
from scaffolder_jax.dreamer.update import UPDATE_PHASES

COLUMNS = ["phase", "direction", "ms", "share", "kernels", "matmul_ms"]
# "  %name = type opcode(...), ..., metadata={op_name="..." ...}": one instruction of HLO text
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s+=\s+.*?\s([a-z][\w\-]*)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_CUSTOM_TARGET = re.compile(r'custom_call_target="([^"]*)"')
_MATMUL_TARGET = re.compile(r"gemm|matmul|cublas|cudnn\$conv|triton_gemm", re.IGNORECASE)
# "%fused_computation.3 (param_0: f32[8]) -> f32[8] {" or "ENTRY %main.5 (...) -> ... {"
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s+\(.*\{\s*$")
_CALLS = re.compile(r"calls=%?([\w.\-]+)")
_HLO_OP_STAT = re.compile(r"hlo_op=([^,#\s]+)")
_WRAPPER = re.compile(r"^[\w.\-]+\((.*)\)$")   # "vmap(jvp(observe))" -> "jvp(observe)"


def scope_path(op_name: str, phases=UPDATE_PHASES) -> tuple[str, str]:
    """(the update scopes in ``op_name``, outermost first, joined by "/"; "forward" or
    "backward"). "jit(update)/vmap(transpose(jvp(actor)))/imagine/while/body/dot_general" ->
    ("actor/imagine", "backward"). Scopes not in ``phases`` (flax modules, primitives) drop out;
    an op in no scope is "other"."""
    found, backward = [], "transpose(" in op_name
    for part in op_name.split("/"):
        while (match := _WRAPPER.match(part)) is not None:
            part = match.group(1)
        if part in phases and part not in found:  # a transpose repeats the stack
            found.append(part)
    return "/".join(found) or "other", "backward" if backward else "forward"


def hlo_instructions(hlo_text: str) -> dict:
    """{instruction name: {"opcode", "op_name", "matmul"}} of every instruction in optimised
    HLO text. An instruction is a matmul if it is a dot or convolution, a custom call to a
    gemm/matmul/convolution library (cuBLAS), or a fusion whose fused computation holds one
    (Triton gemms; XNNPACK's on CPU)."""
    table, calls, computation_has_matmul, computation = {}, {}, {}, None
    for line in hlo_text.splitlines():
        if (head := _COMPUTATION.match(line)) is not None:
            computation = head.group(1)
            continue
        match = _INSTRUCTION.match(line)
        if match is None:
            continue
        name, opcode = match.groups()
        op_name = _OP_NAME.search(line)
        target = _CUSTOM_TARGET.search(line)
        matmul = (opcode in ("dot", "convolution")
                  or (target is not None and _MATMUL_TARGET.search(target.group(1)) is not None))
        if matmul and computation is not None:
            computation_has_matmul[computation] = True
        if opcode == "fusion" and (called := _CALLS.search(line)) is not None:
            calls[name] = called.group(1)
        table[name] = {"opcode": opcode, "op_name": op_name.group(1) if op_name else "",
                       "matmul": matmul}
    for name, called in calls.items():
        table[name]["matmul"] = computation_has_matmul.get(called, False)
    return table


def _stats(event) -> dict:
    return {str(name): value for name, value in event.stats}


def kernel_leaves(events: list) -> list:
    """The events of one timeline that contain no other event: a CPU trace nests a while
    loop's body thunks inside the loop's own event, which would count their time twice.

    Only containment drops an event, not overlap: on a GPU the kernels of one CUDA graph
    (XLA's command buffers) are stamped so that each starts a fraction of a microsecond before
    the previous one ends, and most of them overlap their successor that way."""
    ordered = sorted(events, key=lambda e: (e["start_ns"], -e["duration_ns"]))

    def contains(event, after) -> bool:
        end = event["start_ns"] + event["duration_ns"]
        return after["start_ns"] < end and after["start_ns"] + after["duration_ns"] <= end

    return [event for event, after in zip(ordered, ordered[1:] + [None])
            if after is None or not contains(event, after)]


# Kernel families by name, first match wins: what kind of work the kernels spend their time on,
# readable without the program's HLO (a saved trace alone).
KERNEL_KINDS = (
    ("library_gemm", re.compile(r"^(nvjet|sm\d+_xmma|cutlass|ampere_|sm90_|gemm_kernel|"
                                r"cublas)", re.IGNORECASE)),
    ("triton_gemm", re.compile(r"^(gemm_fusion|triton_gemm|cublas_gemm|.*_gemm_)")),
    ("reduction_fusion", re.compile(r"^input_")),
    ("elementwise_fusion", re.compile(r"^(loop_|wrapped_|fusion)")),
    ("softmax_fusion", re.compile(r"^triton_softmax")),
    ("copy_or_memset", re.compile(r"^(memcpy|Memcpy|Memset|memset|copy)")),
)


def kernel_kind(name: str) -> str:
    for kind, pattern in KERNEL_KINDS:
        if pattern.match(name):
            return kind
    return "other"


def kinds_table(kernels: list[dict], iters: int) -> list[dict]:
    """Per kernel family (``KERNEL_KINDS``): ms and kernels per update and the mean kernel's
    µs, largest first."""
    per_kind = collections.defaultdict(lambda: [0.0, 0])
    for kernel in kernels:
        entry = per_kind[kernel_kind(kernel["name"])]
        entry[0] += kernel["duration_ns"]
        entry[1] += 1
    return [{"kind": kind, "ms": ns / 1e6 / iters, "kernels": count / iters,
             "mean_us": ns / count / 1e3}
            for kind, (ns, count) in sorted(per_kind.items(), key=lambda kv: -kv[1][0])]


def _hlo_op(stats: dict) -> str | None:
    """The HLO instruction an event ran: an ``hlo_op`` stat, or "hlo_op=..." in a kernel
    annotation's text."""
    if "hlo_op" in stats:
        return str(stats["hlo_op"])
    for value in stats.values():
        if isinstance(value, str) and (found := _HLO_OP_STAT.search(value)):
            return found.group(1)
    return None


def _timeline_planes(profile) -> tuple[list, bool]:
    """(the planes whose events are kernels, whether they are device planes): a GPU (or TPU)
    trace's "/device:..." planes; a CPU trace has none, and its host planes stand in."""
    device_planes = [p for p in profile.planes if p.name.startswith("/device:")]
    if device_planes:
        return device_planes, True
    return [p for p in profile.planes if p.name.startswith("/host:")], False


def kernel_events(profile) -> list[dict]:
    """Every kernel the trace saw run: {"name", "hlo_op", "start_ns", "duration_ns"}.

    GPU (and TPU) traces have device planes ("/device:..."), whose events are the kernels.
    A CPU trace has none: its XLA thunks are the host events that name an HLO instruction
    (the others are Python, runtime and thread-pool markers). Zero-length markers and events
    that contain others are dropped."""
    planes, on_device = _timeline_planes(profile)
    kernels = []
    for plane in planes:
        for line in plane.lines:
            events = [{"name": event.name, "hlo_op": _hlo_op(_stats(event)),
                       "start_ns": event.start_ns, "duration_ns": event.duration_ns}
                      for event in line.events if event.duration_ns > 0]
            if not on_device:
                events = [event for event in events if event["hlo_op"] is not None]
            kernels.extend(kernel_leaves(events))
    return kernels


def sample_events(profile, count: int = 6) -> list[dict]:
    """The first ``count`` timed events of the device planes (a CPU trace: of its host
    planes), each with its plane, line and stats as text: what the trace carries, recorded so
    a profiler format the parser does not know can be read from the record."""
    samples = []
    for plane in _timeline_planes(profile)[0]:
        for line in plane.lines:
            for event in line.events:
                if event.duration_ns > 0 and len(samples) < count:
                    samples.append({"plane": plane.name, "line": line.name, "name": event.name,
                                    "duration_ns": event.duration_ns,
                                    "stats": {k: str(v)[:200] for k, v in _stats(event).items()}})
    return samples


def busy_ns(kernels: list[dict]) -> float:
    """The length of the union of the kernels' [start, start + duration) intervals."""
    total, end = 0.0, float("-inf")
    for kernel in sorted(kernels, key=lambda k: k["start_ns"]):
        start, stop = kernel["start_ns"], kernel["start_ns"] + kernel["duration_ns"]
        if stop > end:
            total += stop - max(start, end)
            end = stop
    return total


def attribute(kernels: list[dict], instructions: dict, iters: int, phases=UPDATE_PHASES,
              top: int = 25) -> dict:
    """Sum the kernels' time per update by phase and direction (see module docstring).
    A kernel without an ``hlo_op`` is matched by its name, which XLA's GPU backend derives
    from its fusion's ("loop_add_fusion_3" for loop_add_fusion.3). One whose instruction is
    still unknown (another program's, or a library's helper kernel) counts as "unmatched"."""
    per_phase = collections.defaultdict(lambda: {"ns": 0.0, "kernels": 0, "matmul_ns": 0.0})
    per_op = collections.defaultdict(lambda: {"ns": 0.0, "kernels": 0})
    by_kernel_name = {re.sub(r"[.\-]", "_", name): name for name in instructions}
    for kernel in kernels:
        if kernel["hlo_op"] not in instructions:
            kernel = {**kernel, "hlo_op": by_kernel_name.get(kernel["name"], kernel["hlo_op"])}
        info = instructions.get(kernel["hlo_op"] or "")
        if info is None:
            key, matmul = ("unmatched", "-"), False
        else:
            key, matmul = scope_path(info["op_name"], phases), info["matmul"]
        entry = per_phase[key]
        entry["ns"] += kernel["duration_ns"]
        entry["kernels"] += 1
        entry["matmul_ns"] += kernel["duration_ns"] if matmul else 0.0
        op = per_op[kernel["hlo_op"] or kernel["name"]]
        op["ns"] += kernel["duration_ns"]
        op["kernels"] += 1
    device_ns = sum(k["duration_ns"] for k in kernels)
    table = [{"phase": phase, "direction": direction, "ms": v["ns"] / 1e6 / iters,
              "share": v["ns"] / device_ns if device_ns else 0.0,
              "kernels": v["kernels"] / iters, "matmul_ms": v["matmul_ns"] / 1e6 / iters}
             for (phase, direction), v in sorted(per_phase.items(), key=lambda kv: -kv[1]["ns"])]
    top_ops = []
    for name, v in sorted(per_op.items(), key=lambda kv: -kv[1]["ns"])[:top]:
        info = instructions.get(name, {})
        top_ops.append({"hlo_op": name, "ms": v["ns"] / 1e6 / iters,
                        "kernels": v["kernels"] / iters, "opcode": info.get("opcode"),
                        "op_name": info.get("op_name"), "matmul": info.get("matmul")})
    return {"device_ms": device_ns / 1e6 / iters, "busy_ms": busy_ns(kernels) / 1e6 / iters,
            "kernels": len(kernels) / iters,
            "matmul_ms": sum(row["matmul_ms"] for row in table), "phases": table,
            "top": top_ops, "kinds": kinds_table(kernels, iters)}


def trace(fn, state, iters: int, keep_as: str | None = None):
    """Run ``state = fn(state)`` ``iters`` times under the profiler; returns (state, profile,
    wall seconds per call). ``keep_as``: a path to keep the trace at, gzipped, for reading it
    again later (:func:`from_trace`)."""
    folder = tempfile.mkdtemp(prefix="update_profile_")
    with jax.profiler.trace(folder):
        start = time.perf_counter()
        for _ in range(iters):
            state = jax.block_until_ready(fn(state))
        wall_s = (time.perf_counter() - start) / iters
    files = glob.glob(f"{folder}/**/*.xplane.pb", recursive=True)
    if len(files) != 1:
        raise RuntimeError(f"expected one .xplane.pb trace under {folder}, found {files}")
    if keep_as:
        with open(files[0], "rb") as source, gzip.open(keep_as, "wb") as kept:
            shutil.copyfileobj(source, kept)
    return state, jax.profiler.ProfileData.from_file(files[0]), wall_s


def kept_names(out: str, env_name: str, method: str, size: str) -> tuple[str, str]:
    """Where ``--keep_trace`` puts one configuration's trace and HLO text: flat files in the
    records' folder."""
    name = f"{common.utc_date()}-{common.card_name()}-{env_name}-{method}-{size}"
    stem = os.path.join(out, name)
    return stem + ".xplane.pb.gz", stem + ".hlo.txt.gz"


def measure(env_name, method, size, seeds, precision, iters, top, overrides=(), keep_in=None):
    _, config, _, update, (states, batch, keys, env_steps), compile_s = compiled_update(
        env_name, method, size, seeds, precision, overrides)
    hlo_text = update.as_text()
    instructions = hlo_instructions(hlo_text)
    trace_file = None
    if keep_in:
        trace_file, hlo_file = kept_names(keep_in, env_name, method, config.size)
        with gzip.open(hlo_file, "wt") as kept:
            kept.write(hlo_text)

    def run(states):
        return update(states, batch, keys, env_steps)[0]

    for _ in range(2):  # warm-up: first-run allocations and autotuning stay out of the trace
        states = jax.block_until_ready(run(states))
    start = time.perf_counter()
    for _ in range(iters):  # the update's time without the profiler's overhead
        states = jax.block_until_ready(run(states))
    untraced_s = (time.perf_counter() - start) / iters
    try:
        states, profile, wall_s = trace(run, states, iters, keep_as=trace_file)
    except Exception as error:  # noqa: BLE001 - a host without the profiler's libraries
        print(f"update_profile: no trace ({type(error).__name__}: {error})",
              file=sys.stderr, flush=True)
        profile, wall_s, summary = None, untraced_s, {"profile_error": str(error)[:500]}
    if profile is not None:
        kernels = kernel_events(profile)
        summary = attribute(kernels, instructions, iters, top=top)
        summary["sample_events"] = sample_events(profile)
    return {"env": env_name, "method": method, "size": config.size, "seeds": seeds,
            "precision": precision, "overrides": [f"--{k}={v}" for k, v in overrides],
            "iters": iters, "compile_s": compile_s,
            "wall_ms": 1e3 * wall_s, "untraced_ms": 1e3 * untraced_s, **summary,
            "hlo_instructions": len(instructions),
            "batch": [config.batch_size, config.batch_length],
            "imag_horizon": config.imag_horizon, "device": jax.devices()[0].device_kind,
            "date": common.utc_date(), "card": common.card_name(), "bench": "update_profile",
            "git_sha": common.git_sha(), "command": common.command_line()}


def from_trace(trace_path: str, iters: int, hlo_path: str | None = None, top: int = 25) -> dict:
    """The summary of a trace kept by ``--keep_trace`` (``iters`` updates traced): kernel time,
    busy time, kernel families and, given the program's kept HLO text, the phases."""
    opener = gzip.open if trace_path.endswith(".gz") else open
    with opener(trace_path, "rb") as kept:
        profile = jax.profiler.ProfileData.from_serialized_xspace(kept.read())
    instructions = {}
    if hlo_path:
        with (gzip.open if hlo_path.endswith(".gz") else open)(hlo_path, "rt") as kept:
            instructions = hlo_instructions(kept.read())
    return attribute(kernel_events(profile), instructions, iters, top=top)


def kinds_report(kinds: list[dict]) -> str:
    return common.markdown_table(kinds, ["kind", "ms", "kernels", "mean_us"])


def report(record: dict) -> str:
    changed = " ".join(record.get("overrides", []))
    if "profile_error" in record:
        return (f"{record['env']} {record['method']} {record['size']} {changed}: wall "
                f"{record['wall_ms']:.2f} ms an update, no trace: {record['profile_error']}")
    head = (f"{record['env']} {record['method']} {record['size']}, {record['seeds']} seed(s)"
            f"{' ' + changed if changed else ''}: "
            f"wall {record['wall_ms']:.2f} ms, device busy {record['busy_ms']:.2f} ms, "
            f"kernels {record['device_ms']:.2f} ms ({record['kernels']:.0f}), "
            f"matmul {record['matmul_ms']:.2f} ms")
    top = common.markdown_table(record["top"], ["hlo_op", "opcode", "ms", "kernels", "matmul",
                                                "op_name"])
    return "\n\n".join([head, kinds_report(record["kinds"]),
                         common.markdown_table(record["phases"], COLUMNS), top])


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.update_profile",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="", help="folder for the JSONL records (required "
                                                  "unless --from_trace)")
    parser.add_argument("--env", default="blind_cube")
    parser.add_argument("--method", default="scaffolder", help="comma list")
    parser.add_argument("--size", default="", help="comma list (default: the task's size)")
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--precision", default="bfloat16")
    parser.add_argument("--iters", type=int, default=5, help="traced updates")
    parser.add_argument("--top", type=int, default=25, help="instructions listed by time")
    parser.add_argument("--keep_trace", action="store_true",
                        help="also keep each trace and the program's HLO text (gzipped) in --out")
    parser.add_argument("--from_trace", default="",
                        help="read a kept trace instead of running anything (--iters: the "
                             "updates it holds); no record is written")
    parser.add_argument("--hlo", default="", help="with --from_trace: the kept HLO text")
    args, extra = common.parse_with_dotted(parser, argv)
    if args.iters < 1:
        parser.error(f"--iters must be at least 1, got {args.iters}")
    if args.from_trace:
        if not os.path.isfile(args.from_trace):
            parser.error(f"--from_trace: no file {args.from_trace!r}")
        summary = from_trace(args.from_trace, args.iters, args.hlo or None, args.top)
        print(f"busy {summary['busy_ms']:.2f} ms, kernels {summary['device_ms']:.2f} ms "
              f"({summary['kernels']:.0f}) an update\n\n{kinds_report(summary['kinds'])}\n\n"
              f"{common.markdown_table(summary['phases'], COLUMNS)}", flush=True)
        return [summary]
    if not args.out:
        parser.error("--out is required: the folder for the JSONL records")
    overrides = [tuple(e[2:].split("=", 1)) for e in extra]
    records = []
    for method in args.method.split(","):
        for size in (args.size.split(",") if args.size else [None]):
            record = measure(args.env, method, size, args.seeds, args.precision, args.iters,
                             args.top, overrides, keep_in=args.out if args.keep_trace else None)
            common.append_record(record, common.results_path(args.out))
            records.append(record)
            print(report(record), flush=True)
    return records


if __name__ == "__main__":
    main()

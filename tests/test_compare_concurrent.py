"""``experiments.compare --concurrent --wall_budget`` with real runs: two methods at the debug
size train at once; the command is killed mid-run (as when the machine it runs on goes away)
and still leaves curves and a summary up to the last evaluation; rerunning it resumes the runs
from their checkpoints.

Marked slow: two debug runs compile and train in subprocesses, twice (about 4 minutes on two
cores)."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from experiments import compare

ROOT = pathlib.Path(__file__).resolve().parents[1]
METHODS = ("dreamerv3", "dreamerv3_privileged")
EVAL_EVERY = 500


def command(out: pathlib.Path, wall_budget: int) -> list[str]:
    return [sys.executable, "-m", "experiments.compare", "--env=blind_nav",
            f"--methods={','.join(METHODS)}", "--seeds=1", "--concurrent",
            f"--wall_budget={wall_budget}", "--grace=60", "--summary_every=2", f"--out={out}",
            "--configs=debug", "--steps=200000", f"--run.eval_every={EVAL_EVERY}",
            "--run.save_every_steps=500", "--run.video=false",
            f"--compile_cache={out.parent / 'xla'}"]


def evaluated_steps(out: pathlib.Path, method: str) -> list[int]:
    path = out / "runs" / method / "scores.jsonl"
    if not path.exists():
        return []
    return sorted({json.loads(line)["step"] for line in path.read_text().splitlines()
                   if line.strip()})


def summary_steps(out: pathlib.Path) -> dict:
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return {name: result["step"] for name, result in summary["methods"].items()}


@pytest.mark.slow
def test_a_killed_comparison_leaves_curves_and_resumes(tmp_path):
    out = tmp_path / "cmp"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    log = (tmp_path / "first.log").open("w")
    # its own process group, so that killing the group takes the runs with it, like a host
    # that goes away
    process = subprocess.Popen(command(out, wall_budget=3600), cwd=ROOT, env=env, stdout=log,
                               stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 420
    try:
        while time.monotonic() < deadline:
            steps = summary_steps(out)
            if all((steps.get(method) or 0) >= 2 * EVAL_EVERY for method in METHODS):
                break
            assert process.poll() is None, (tmp_path / "first.log").read_text()[-3000:]
            time.sleep(1)
        else:
            pytest.fail("no summary with two evaluations per method in time:\n"
                        + (tmp_path / "first.log").read_text()[-3000:])
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    # what was written as it went survives the kill: curves, summary, and the runs' scores
    assert (out / "curves.png").stat().st_size > 0 and (out / "summary.md").exists()
    before = summary_steps(out)
    for method in METHODS:
        assert before[method] in evaluated_steps(out, method)
        assert before[method] >= 2 * EVAL_EVERY

    # The same command resumes both runs from their checkpoints; a short budget stops them.
    result = subprocess.run(command(out, wall_budget=150), cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    for method in METHODS:
        assert f"[{method}]" in result.stdout
        resumed = [line for line in result.stdout.splitlines()
                   if line.startswith(f"[{method}]") and "resumed from the checkpoint" in line]
        assert resumed, result.stdout[-3000:]
    assert "stopped at the wall-clock budget" in result.stdout
    after = summary_steps(out)
    assert all(after[method] >= before[method] for method in METHODS), (before, after)
    assert set(json.loads((out / "summary.json").read_text())["methods"]) == set(METHODS)
    assert compare.read_runs(out / "runs")

"""What a run prints: whole lines however many threads report at once, the progress line's
elapsed time and ETA, the main losses, a line per checkpoint, the start banner and the end
summary."""

import io
import re
import threading
import types

import numpy as np

from experiments import console
from scaffolder_jax.runtime import host_loop
from scaffolder_jax.runtime.logger import (Logger, clock, eta_seconds, losses_line,
                                           progress_line)
from tests.test_loop_host import budget, make_setup


class WriteRecorder(io.TextIOBase):
    """A stream that keeps each ``write`` call apart, to see how lines were written."""

    def __init__(self):
        self.writes, self._lock = [], threading.Lock()

    def write(self, text):
        with self._lock:
            self.writes.append(text)
        return len(text)


def test_each_message_is_one_whole_line_whatever_the_threads(tmp_path):
    stream = WriteRecorder()
    logger = Logger(tmp_path, seeds=(0,), tensorboard=False, stream=stream)

    def report(thread):
        for i in range(200):
            logger.print(f"thread {thread} message {i}")

    threads = [threading.Thread(target=report, args=(t,)) for t in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    # print() writes the text and its newline in two calls, so another thread's line can
    # land between them; every write here is one whole line
    assert len(stream.writes) == 8 * 200
    pattern = re.compile(r"\[\d\d:\d\d:\d\d\] thread \d message \d+\n")
    assert all(pattern.fullmatch(text) for text in stream.writes)


def test_clock_and_eta():
    assert clock(247) == "0:04:07"
    assert clock(3 * 3600 + 5) == "3:00:05"
    assert clock(-1) == "0:00:00"
    # 1,000 env steps in 10 s since the first timed chunk: 2,000 more take 20 s
    assert eta_seconds(step=1500, budget=3500, first_step=500, seconds_since_first=10) == 20
    assert eta_seconds(step=500, budget=3500, first_step=500, seconds_since_first=10) is None
    assert eta_seconds(step=4000, budget=3500, first_step=500, seconds_since_first=10) == 0


def test_progress_line_ends_with_elapsed_and_eta():
    line = progress_line(1000, 4000, 500, 100.0, 50.0, elapsed=70, eta=3725)
    assert line.endswith("| elapsed 0:01:10 | ETA 1:02:05")
    assert "elapsed" not in progress_line(1000, 4000, 500, 100.0, 50.0)


def test_losses_line_averages_the_main_losses_over_seeds():
    records = [{"loss/model": 1.0, "loss/actor": -0.5, "loss/dyn": 9.0,
                "train/target/score": 0.25},
               {"loss/model": 3.0, "loss/actor": 0.5, "loss/dyn": 9.0}]
    line = losses_line(records)
    assert line == ("losses (mean over seeds): model 2 | actor 0 | train target score 0.25")
    assert losses_line([{"loss/dyn": 1.0, "perf/updates_per_s": 3.0}]) is None
    # a seed whose loss went non-finite does not hide the others' value
    assert "model 2" in losses_line([{"loss/model": 2.0}, {"loss/model": float("nan")}])


def test_a_run_prints_elapsed_eta_losses_and_each_checkpoint(tmp_path):
    stream = io.StringIO()
    logger = Logger(tmp_path / "run", seeds=(0, 1), stream=stream)
    setup = make_setup(steps=budget(3), save_every=0.0, save_every_steps=1)
    host_loop.train(setup, tmp_path / "run", logger=logger)
    logger.close()
    lines = stream.getvalue().splitlines()
    progress = [line for line in lines if "updates/s per seed" in line]
    assert len(progress) == 3
    assert all(re.search(r"\| elapsed \d:\d\d:\d\d \| ETA \d:\d\d:\d\d$", p) for p in progress)
    assert progress[-1].endswith("ETA 0:00:00")
    # one line of losses every LOSSES_EVERY chunks from the first: one in 3 chunks; the fake
    # agent logs none of the main losses, but training episodes end in the first chunk
    losses = [line for line in lines if "losses (mean over seeds)" in line]
    assert host_loop.LOSSES_EVERY > 2 and len(losses) == 1
    assert "train target score" in losses[0] and "model" not in losses[0]
    assert lines.index(losses[0]) == lines.index(progress[0]) + 1
    saved = [int(m.group(1).replace(",", "")) for line in lines
             if (m := re.search(r"checkpoint at env step ([\d,]+) written in", line))]
    steps = sorted(int(p.name) for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert saved == [budget(1), budget(2), budget(3)] and steps == saved[-2:]  # the last 2 kept


def test_banner_names_what_trains_and_where():
    run = types.SimpleNamespace(seeds=(0, 1, 2, 3), steps=250_000, train_ratio=16.0,
                                eval_every=15_000)
    devices = [types.SimpleNamespace(device_kind="NVIDIA H100 80GB HBM3", platform="gpu")]
    lines = console.start_banner("blind_cube", "scaffolder", "large", "logs/x", run, 256,
                                 devices)
    assert "scaffolder on blind_cube, size large, 4 seeds (0-3) trained together" in lines[0]
    assert lines[1] == ("budget 250,000 env steps per seed, 256 envs per seed, train ratio 16, "
                        "evaluation every 15,000 env steps")
    assert "logdir logs/x" in lines[2]
    assert lines[3] == "devices 1 x NVIDIA H100 80GB HBM3 (gpu)"
    assert console.seeds_text((3, 7)) == "3, 7"
    assert console.devices_text([types.SimpleNamespace(device_kind="cpu", platform="cpu")] * 2) \
        == "2 x cpu"


def test_end_summary_gives_the_last_evaluation(tmp_path):
    records = [{"step": 0, "seed": s, "policy": "target", "episode_scores": [0.0, 0.0]}
               for s in (0, 1)]
    records += [{"step": 100, "seed": 1, "policy": "target", "episode_scores": [1.0, 1.0]},
                {"step": 100, "seed": 0, "policy": "target", "episode_scores": [0.0, 1.0]}]
    step, scores = console.final_scores(records)
    assert step == 100
    np.testing.assert_array_equal(scores["target"], [[0.0, 1.0], [1.0, 1.0]])
    with open(tmp_path / "scores.jsonl", "w") as f:
        import json
        f.writelines(json.dumps(r) + "\n" for r in records)
    lines = console.end_summary(tmp_path, 3725.0, "finished")
    assert lines[0] == "finished after 1:02:05 of wall time"
    # seed means 0.5 and 1.0: mean 0.75, standard error 0.354 / sqrt(2) = 0.25
    assert "target score 0.750 ± 0.250" in lines[1] and "at step 100" in lines[1]
    assert lines[2].startswith(f"logs in {tmp_path}")
    assert len(console.end_summary(tmp_path / "empty", 1.0, "finished")) == 2

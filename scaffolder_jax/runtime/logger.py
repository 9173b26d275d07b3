"""Host-side logging: ``metrics.jsonl``, ``scores.jsonl``, TensorBoard, progress lines, videos.

Files under the logdir:
- ``metrics.jsonl``: one line per chunk and seed: ``{"step", "seed", <metric>: value, ...}``.
- ``scores.jsonl``: one line per evaluation, policy and seed: ``{"step", "seed", "policy",
  "score", "return", "length", "episode_scores": [...]}`` (the mean over the eval episodes is
  computed here explicitly, docs/algorithm.md §5.5).
- ``tb/seed_<k>/`` and ``tb/mean/``: TensorBoard events per seed and averaged over seeds.
- ``videos/<policy>_<step>.gif``: evaluation videos (GIF: needs only Pillow), also in
  TensorBoard's images dashboard (``eval/<policy>``, animated).
- ``launches.jsonl``: one line per start or resume: the command, the git commit, jax, devices
  and time (``scaffolder_jax/runtime/tracking.py``); TensorBoard gets it and config.yaml as text
  (``run/launch``, ``run/config``) at the step the run starts from. Never cut back.
- ``wandb_id`` (and ``wandb/``, wandb's own files, unless ``WANDB_DIR`` says otherwise): the
  Weights & Biases run a resume continues, with ``--run.wandb=PROJECT``. The Logger feeds the
  tracker the same means over seeds as the ``mean`` writer, the scores and the videos.

On resume the jsonl files are cut back to the checkpoint's step (a line a kill left half
written goes too) and later videos are deleted, so that steps recomputed after the restore are
not logged twice. TensorBoard's event files are append-only: each writer then starts a new file
that opens with a purge marker (a restart marker at the checkpoint's step + 1), and TensorBoard
hides every older event from that step on. A run that starts from step 0 removes everything an
earlier attempt logged. Writers open on their first scalar, so a run stopped before it logs
anything leaves no event file.
"""

from __future__ import annotations

import json
import math
import pathlib
import shutil
import statistics
import sys
import threading
import time
import uuid

import imageio
import numpy as np

from scaffolder_jax.runtime import tracking


def _jsonable(value):
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else str(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        return [_jsonable(v) for v in value.tolist()] if value.ndim else _jsonable(value.item())
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _step_of(line: str) -> int | None:
    """The ``step`` of one jsonl line, or None for a line that does not parse (the last line
    of a file whose writer was killed mid-write)."""
    try:
        return json.loads(line)["step"]
    except (json.JSONDecodeError, KeyError, TypeError):
        return None


def _text_lines(raw: bytes) -> list[str]:
    """The lines of ``raw``; one that is not valid UTF-8 (a damaged file) becomes an empty
    line, which no parse accepts, so it is dropped like a torn one."""
    lines = []
    for line in raw.split(b"\n"):
        try:
            lines.append(line.decode("utf-8"))
        except UnicodeDecodeError:
            lines.append("\x00")
    return lines


def truncate_jsonl(path: pathlib.Path, max_step: int) -> int:
    """Drop lines whose ``step`` is above ``max_step``, and lines that do not parse (torn by a
    kill, or not UTF-8 or JSON at all); return how many were dropped."""
    if not path.exists():
        return 0
    lines = [line for line in _text_lines(path.read_bytes()) if line.strip()]
    kept = [line for line in lines if (step := _step_of(line)) is not None and step <= max_step]
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text("".join(line + "\n" for line in kept))
    tmp.replace(path)
    return len(lines) - len(kept)


def video_step(path: pathlib.Path) -> int | None:
    """The env step in a video's name (``<name>_<step>.gif``), or None for other files."""
    stem = path.stem.rsplit("_", 1)
    return int(stem[1]) if len(stem) == 2 and stem[1].isdigit() else None


def standard_error(values) -> float:
    """The standard error of a mean: the sample standard deviation (ddof=1) over sqrt(n); 0
    for a single value."""
    values = [float(v) for v in values]
    if len(values) < 2:
        return 0.0
    return statistics.stdev(values) / math.sqrt(len(values))


def seed_means(per_seed: list[dict]) -> dict[str, float]:
    """Each key's mean over the seeds that report it (an episode statistic is missing for a
    seed none of whose episodes ended in the chunk): what the ``mean`` writer logs."""
    keys = dict.fromkeys(key for values in per_seed for key in values)
    return {key: float(np.mean([float(v[key]) for v in per_seed if key in v])) for key in keys}


def read_jsonl(path: str | pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in pathlib.Path(path).read_text().splitlines() if line]


_CONSOLE_LOCK = threading.Lock()   # one for every logger: they share the console


class Logger:
    def __init__(self, logdir: str | pathlib.Path, seeds: tuple[int, ...],
                 tensorboard: bool = True, stream=None, tracker=None):
        self.logdir = pathlib.Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        self.seeds = tuple(seeds)
        self.stream = stream
        self.tensorboard = tensorboard
        self._writers = {}
        self._purge_from: int | None = None
        self.nonfinite_scalars = 0   # left out of TensorBoard (see _add_scalar)
        self.tracker = tracker       # tracking.WandbSink or None: fed what TensorBoard's mean gets
        self._start_texts: list[tuple[str, str, int]] = []   # written when the writers open

    def _open_writers(self, purge_from: int | None = None) -> dict:
        """One SummaryWriter per seed and one for the mean. ``purge_from``: TensorBoard hides
        the events of earlier files from this step on (the marker opens the new file)."""
        from tensorboardX import SummaryWriter

        # event files are named by the second they open in: a unique suffix keeps a writer
        # opened in the same second as an earlier one from overwriting its file
        suffix = f".{uuid.uuid4().hex[:8]}"
        if purge_from is not None:
            suffix += f".resumed_at_{purge_from}"
        names = [f"seed_{s}" for s in self.seeds] + ["mean"]
        writers = {n: SummaryWriter(str(self.logdir / "tb" / n), purge_step=purge_from,
                                    filename_suffix=suffix) for n in names}
        for tag, text, step in self._start_texts:   # after the purge marker: kept visible
            writers["mean"].add_text(tag, text, step)
        return writers

    # -- resume ---------------------------------------------------------------------------

    def _remove_empty_event_files(self) -> None:
        """A writer killed before its first flush leaves a zero-byte event file."""
        for path in (self.logdir / "tb").rglob("events.out.tfevents.*"):
            if path.is_file() and path.stat().st_size == 0:
                path.unlink()

    def truncate_after(self, step: int) -> None:
        """Forget everything logged after ``step`` (the checkpoint a run resumes from)."""
        for name in ("metrics.jsonl", "scores.jsonl"):
            dropped = truncate_jsonl(self.logdir / name, step)
            if dropped:
                self.print(f"resume: dropped {dropped} line(s) of {name} after step {step} "
                           f"or unreadable (torn, not UTF-8 or not JSON)")
        for path in sorted((self.logdir / "videos").glob("*.gif")):
            if (video := video_step(path)) is not None and video > step:
                path.unlink()
        self._remove_empty_event_files()
        self.close()
        self._purge_from = step + 1   # the next writers hide older events from here on

    def start_over(self) -> None:
        """Remove what an earlier attempt at this run logged before it had a checkpoint."""
        self.close()
        for name in ("metrics.jsonl", "scores.jsonl"):
            (self.logdir / name).unlink(missing_ok=True)
        for folder in ("tb", "videos"):
            shutil.rmtree(self.logdir / folder, ignore_errors=True)
        self._purge_from = None

    # -- records --------------------------------------------------------------------------

    def _append(self, name: str, records: list[dict]) -> None:
        with open(self.logdir / name, "a") as f:
            for record in records:
                f.write(json.dumps({k: _jsonable(v) for k, v in record.items()}) + "\n")

    def _scalars(self, step: int, per_seed: list[dict], prefix: str = "") -> None:
        if not self.tensorboard:
            return
        if not self._writers:
            self._writers = self._open_writers(self._purge_from)
        for seed, values in zip(self.seeds, per_seed):
            for key, value in values.items():
                self._add_scalar(f"seed_{seed}", prefix + key, float(value), step)
        for key, mean in seed_means(per_seed).items():
            self._add_scalar("mean", prefix + key, mean, step)

    def _add_scalar(self, writer: str, tag: str, value: float, step: int) -> None:
        """One TensorBoard scalar. A non-finite one is left out and counted: tensorboardX
        would print a warning for each (a thousand lines once a loss goes NaN), and
        metrics.jsonl keeps the value ("nan") anyway."""
        if math.isfinite(value):
            self._writers[writer].add_scalar(tag, value, step)
            return
        if not self.nonfinite_scalars:
            self.print(f"warning: non-finite values ({tag} = {value} at step {step:,}) are "
                       f"left out of TensorBoard; metrics.jsonl keeps them")
        self.nonfinite_scalars += 1

    def write_metrics(self, step: int, per_seed: list[dict]) -> None:
        """``per_seed[k]``: flat dict of floats for ``seeds[k]``."""
        self._append("metrics.jsonl", [{"step": step, "seed": seed, **values}
                                       for seed, values in zip(self.seeds, per_seed)])
        self._scalars(step, per_seed)
        self._track(step, per_seed)
        self.flush()  # a chunk's events on disk: a kill loses nothing already logged

    def write_scores(self, step: int, policy: str, per_seed: list[dict]) -> None:
        """``per_seed[k]``: ``{"score": (E,), "return": (E,), "length": (E,)}`` per episode."""
        records, means = [], []
        for seed, episodes in zip(self.seeds, per_seed):
            mean = {key: float(np.mean(episodes[key])) for key in ("score", "return", "length")}
            records.append({"step": step, "seed": seed, "policy": policy, **mean,
                            "episode_scores": np.asarray(episodes["score"])})
            means.append(mean)
        self._append("scores.jsonl", records)
        prefix = "eval_episode/" if policy == "target" else f"{policy}_eval_episode/"
        self._scalars(step, means, prefix)
        self._track(step, means, prefix)

    def write_video(self, name: str, step: int, frames: np.ndarray, fps: int = 20) -> str:
        """``frames``: (T, H, W, 3) uint8. Returns the file written."""
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"video frames must be uint8 (T, H, W, 3), got {frames.dtype}"
                             f"{list(frames.shape)}")
        path = self.logdir / "videos" / f"{name}_{step:09d}.gif"
        path.parent.mkdir(parents=True, exist_ok=True)
        imageio.mimsave(path, list(frames), duration=1000.0 / fps, loop=0)
        if self.tensorboard:   # the same GIF, animated in TensorBoard's images dashboard
            if not self._writers:
                self._writers = self._open_writers(self._purge_from)
            summary = tracking.gif_summary(f"eval/{name}", path.read_bytes(), *frames.shape[1:3])
            self._writers["mean"].file_writer.add_summary(summary, step)
            self._writers["mean"].flush()
        if self.tracker is not None:
            self.tracker.log_video(f"eval/{name}", step, path)
        return str(path)

    # -- tracking -------------------------------------------------------------------------

    def write_start(self, step: int, config_text: str | None, launch: dict | None) -> None:
        """The run's config.yaml text and its launch's provenance at the step it starts (or
        resumes) from: TensorBoard text on the mean writer (once the writers open, after any
        purge marker) and the tracker's start. Called once the logs are cut back or cleared."""
        texts = tracking.start_texts(config_text, launch)
        self._start_texts = [(tag, text, step) for tag, text in texts.items()]
        if self._writers:
            for tag, text in texts.items():
                self._writers["mean"].add_text(tag, text, step)
        if self.tracker is not None:
            self.tracker.start(step, config_text, launch, report=self.print)

    def _track(self, step: int, per_seed: list[dict], prefix: str = "") -> None:
        if self.tracker is not None:
            self.tracker.log(step, {prefix + k: v for k, v in seed_means(per_seed).items()})

    # -- console --------------------------------------------------------------------------

    def print(self, message: str) -> None:
        """One whole line per message: the compile threads report while the main thread
        prints, and ``print()`` writes a message and its newline separately."""
        line = f"[{time.strftime('%H:%M:%S')}] {message}\n"
        stream = self.stream or sys.stdout
        with _CONSOLE_LOCK:
            stream.write(line)
            stream.flush()

    def flush(self) -> None:
        for writer in self._writers.values():
            writer.flush()

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers = {}
        if self.tracker is not None:
            self.tracker.finish()


def clock(seconds: float) -> str:
    """``0:04:07``: hours, minutes and seconds of a duration."""
    whole = max(int(round(seconds)), 0)
    return f"{whole // 3600}:{whole % 3600 // 60:02d}:{whole % 60:02d}"


def eta_seconds(step: int, budget: int, first_step: int, seconds_since_first: float) -> float | None:
    """Seconds to the budget at the pace of the env steps since ``first_step`` (evaluations
    and checkpoints included, so it is the wall-clock pace); None before any step is timed."""
    done = step - first_step
    if done <= 0 or seconds_since_first <= 0:
        return None
    return max(budget - step, 0) * seconds_since_first / done


def progress_line(step: int, budget: int, updates: int, env_rate: float, update_rate: float,
                  num_seeds: int = 1, extra: dict | None = None, elapsed: float | None = None,
                  eta: float | None = None) -> str:
    """``step 12,000/250,000 (4.8%) | updates 5,000 per seed | 1,234 env steps/s per seed
    (4,936 total) | 456.0 updates/s per seed | elapsed 0:03:10 | ETA 1:02:55``: every seed
    steps and updates in lockstep, so a seed's rate times the seed count is the run's."""
    parts = [f"step {step:,}/{budget:,} ({100.0 * step / max(budget, 1):.1f}%)",
             f"updates {updates:,} per seed", f"{env_rate:,.0f} env steps/s per seed"
             + (f" ({env_rate * num_seeds:,.0f} total)" if num_seeds > 1 else ""),
             f"{update_rate:,.1f} updates/s per seed"]
    parts += [f"{key} {value}" for key, value in (extra or {}).items()]
    if elapsed is not None:
        parts.append(f"elapsed {clock(elapsed)}")
    if eta is not None:
        parts.append(f"ETA {clock(eta)}")
    return " | ".join(parts)


# the losses a console line shows, where the method logs them: the world model's total, each
# actor's and critic's (Dreamer family, the o+ side's as full_*), PPO's and the adaptation's
MAIN_LOSSES = ("loss/model", "loss/actor", "loss/critic", "loss/full_actor", "loss/full_critic",
               "loss/bc", "ppo/policy_loss", "ppo/value_loss", "ppo/entropy", "adapt/loss")
TRAIN_SCORES = ("train/target/score", "train/explore/score")


def losses_line(per_seed: list[dict]) -> str | None:
    """``losses (mean over seeds): model 1.234 | actor -0.012 | ... | train target score
    0.310``: the main losses of a chunk's records, and the scores of the training episodes
    that ended in it; None where the records hold none of them."""
    parts = []
    for key in MAIN_LOSSES + TRAIN_SCORES:
        values = [float(r[key]) for r in per_seed if key in r]
        values = [v for v in values if math.isfinite(v)] or values
        if not values:
            continue
        name = key.split("/", 1)[1] if key.startswith(("loss/", "ppo/")) else key
        name = name.replace("train/", "train ").replace("/", " ")
        parts.append(f"{name} {np.mean(values):.4g}")
    if not parts:
        return None
    return "losses (mean over seeds): " + " | ".join(parts)

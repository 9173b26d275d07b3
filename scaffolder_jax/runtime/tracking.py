"""Experiment tracking: where a run came from, and the sinks beyond the logdir's own files.

- Provenance: the command, the git commit of the code that runs (and whether its tracked files
  differ from that commit), the jax version, the devices and the start time. ``launches.jsonl``
  in the logdir gets one line per start or resume, so a resumed run keeps the history of the
  commands and commits that trained it. None of it goes into ``config.yaml``: that file is the
  run's resume identity (each checkpoint records its text), so a resume at another commit or
  with another spelling of the command must still match it.
- TensorBoard: the config and the provenance as text at the step a run starts (or resumes)
  from, and the evaluation GIFs as image summaries (TensorBoard's images dashboard animates a
  GIF; tensorboardX's ``add_video`` would need moviepy).
- Weights & Biases (``--run.wandb=PROJECT``, ``pip install -e .[wandb]``): a sink the
  :class:`~scaffolder_jax.runtime.logger.Logger` feeds with the same means over seeds as
  TensorBoard's ``mean`` writer, the evaluation scores and videos, and the config with the
  provenance. ``wandb`` is imported only when that setting is on. The wandb run id is kept in
  ``logdir/wandb_id``, so a resume continues the same wandb run; ``WANDB_MODE``,
  ``WANDB_ENTITY`` and the rest of wandb's own environment variables apply as usual.
"""

from __future__ import annotations

import collections
import datetime
import json
import pathlib
import socket
import subprocess
import sys
import uuid

import yaml

UNKNOWN = "unknown"
GIT_TIMEOUT = 5.0          # seconds per git call: provenance must never hold a run up
PACKAGE_DIR = pathlib.Path(__file__).resolve().parents[1]   # the scaffolder_jax package
LAUNCHES = "launches.jsonl"
WANDB_ID = "wandb_id"
INSTALL_HINT = "pip install -e .[wandb]"


# --------------------------------------------------------------------------------------------
# Provenance
# --------------------------------------------------------------------------------------------


def git_state(directory: str | pathlib.Path = PACKAGE_DIR) -> tuple[str, bool | None]:
    """``(sha, dirty)`` of the git checkout holding ``directory``: the code a run executes is
    the package's, not the working directory's, so git runs there. ``dirty``: whether tracked
    files differ from the commit (untracked files, such as logs or a virtual environment, do
    not make the code differ). ``("unknown", None)`` outside a checkout, without git, or when
    git fails or is slow: provenance is a record, never a reason for a run to fail."""
    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args], cwd=directory, capture_output=True, text=True,
                              timeout=GIT_TIMEOUT, stdin=subprocess.DEVNULL)

    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0 or not head.stdout.strip():
            return UNKNOWN, None
        status = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return UNKNOWN, None
    dirty = bool(status.stdout.strip()) if status.returncode == 0 else None
    return head.stdout.strip(), dirty


def device_summary() -> str:
    """``"gpu: 8 x NVIDIA H100 80GB HBM3"``: the backend and how many devices of each kind
    (every process's, for a multi-host run); "unknown" where the backend cannot say."""
    try:
        import jax

        kinds = collections.Counter(device.device_kind for device in jax.devices())
        backend = jax.default_backend()
    except Exception:  # a record of the devices, never a reason to fail
        return UNKNOWN
    return f"{backend}: " + ", ".join(f"{count} x {kind}" for kind, count in kinds.items())


def jax_version() -> str:
    try:
        import jax
    except ImportError:
        return UNKNOWN
    return jax.__version__


def provenance(command: str, directory: str | pathlib.Path = PACKAGE_DIR) -> dict:
    """Where a launch came from: the command, the code's commit, jax, devices, host, time."""
    sha, dirty = git_state(directory)
    return {"command": command, "git_sha": sha, "git_dirty": dirty, "jax": jax_version(),
            "python": sys.version.split()[0], "devices": device_summary(),
            "host": socket.gethostname(),
            "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}


def record_launch(logdir: str | pathlib.Path, command: str,
                  resume_from: int | None = None) -> dict:
    """Append this launch's provenance (and the checkpoint step it resumes from, None for a
    fresh start) to ``logdir/launches.jsonl``; returns the record. The file is never cut back
    on a resume or a start-over: it is the run's history, not a log of its steps."""
    record = {**provenance(command), "resume_from": resume_from}
    with open(pathlib.Path(logdir) / LAUNCHES, "a") as f:
        f.write(json.dumps(record) + "\n")
    return record


def last_launch(logdir: str | pathlib.Path) -> dict | None:
    """The newest readable line of ``launches.jsonl`` (None where there is none: a run that
    a script trained without the run command)."""
    path = pathlib.Path(logdir) / LAUNCHES
    if not path.is_file():
        return None
    for line in reversed(path.read_text(errors="replace").splitlines()):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue   # a line a kill tore
        if isinstance(record, dict):
            return record
    return None


# --------------------------------------------------------------------------------------------
# TensorBoard
# --------------------------------------------------------------------------------------------


def launch_markdown(launch: dict) -> str:
    """The provenance as a two-column markdown table (TensorBoard's text dashboard renders
    markdown tables)."""
    rows = [f"| {key} | {str(value).replace('|', chr(92) + '|')} |"
            for key, value in launch.items()]
    return "\n".join(["| field | value |", "|---|---|", *rows])


def start_texts(config_text: str | None, launch: dict | None) -> dict[str, str]:
    """TensorBoard text (markdown) for a run's start: ``run/config`` (config.yaml in a fenced
    block, so YAML's indentation survives) and ``run/launch`` (the provenance table)."""
    texts = {}
    if config_text:
        texts["run/config"] = f"```yaml\n{config_text.rstrip()}\n```"
    if launch:
        texts["run/launch"] = launch_markdown(launch)
    return texts


def gif_summary(tag: str, gif: bytes, height: int, width: int):
    """A TensorBoard image summary whose encoded image is a whole GIF: the images dashboard
    shows it animated, with no video encoder (moviepy) needed to write it."""
    from tensorboardX.proto.summary_pb2 import Summary

    image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif)
    return Summary(value=[Summary.Value(tag=tag, image=image)])


# --------------------------------------------------------------------------------------------
# Weights & Biases
# --------------------------------------------------------------------------------------------


class TrackerUnavailable(RuntimeError):
    """A tracker was asked for whose package is not installed (bad input: exit code 2)."""


def require_wandb(project: str) -> None:
    """Import wandb now where ``project`` asks for it, so that a missing install is one
    message before anything compiles rather than a traceback after."""
    if not project:
        return
    try:
        import wandb  # noqa: F401
    except ImportError as error:
        raise TrackerUnavailable(
            f"--run.wandb={project} needs the wandb package, which is not installed "
            f"({error}); install it with `{INSTALL_HINT}`, or leave --run.wandb out") from None


def wandb_run_id(logdir: str | pathlib.Path, fresh: bool) -> str:
    """The wandb run id of this logdir: the stored one for a resume, so that it continues the
    same wandb run; a new one (stored) for a run that starts from step 0, since steps it logs
    again could not go into a wandb run that already has later ones."""
    path = pathlib.Path(logdir) / WANDB_ID
    if not fresh and path.is_file() and (stored := path.read_text().strip()):
        return stored
    run_id = uuid.uuid4().hex[:16]
    tmp = path.with_name(f"{WANDB_ID}.tmp")
    tmp.write_text(run_id + "\n")
    tmp.replace(path)
    return run_id


def wandb_config(config_text: str | None, launch: dict | None) -> dict:
    """The run's config (config.yaml, parsed) with the launch's provenance under ``launch``."""
    config = yaml.safe_load(config_text) if config_text else {}
    config = config if isinstance(config, dict) else {}
    return {**config, "launch": launch or {}}


class WandbSink:
    """Sends what the Logger logs to one wandb run. Created inert; ``start`` imports wandb
    and opens the run once the logger knows the step the run starts from.

    A resume recomputes the steps after its checkpoint, which the interrupted attempt may
    already have sent; wandb refuses steps below its run's current one, so those are not sent
    again (a resume is bit-identical, so the values already there are the same, rates
    aside)."""

    def __init__(self, project: str, logdir: str | pathlib.Path):
        self.project = project
        self.logdir = pathlib.Path(logdir)
        self.run = None
        self.first_step = 0   # steps below this one are already in the wandb run

    def start(self, step: int, config_text: str | None, launch: dict | None,
              report=print) -> None:
        """Open (or, resuming, reopen) the wandb run. A failure (no login, no network for an
        online run) is reported in one line and the run trains on with its other logs:
        tracking is never a reason to lose a training run."""
        import os

        import wandb

        try:
            self.run = wandb.init(
                project=self.project, id=wandb_run_id(self.logdir, fresh=step == 0),
                resume="allow", name=self.logdir.name,
                dir=None if os.environ.get("WANDB_DIR") else str(self.logdir),
                config=wandb_config(config_text, launch))
        except Exception as error:  # wandb raises many kinds
            report(f"warning: wandb.init failed ({type(error).__name__}: {error}); training "
                   f"goes on without wandb (the logdir's files and TensorBoard log as usual)")
            self.run = None
            return
        self.first_step = int(self.run.step or 0)

    def log(self, step: int, values: dict) -> None:
        """Scalars at env step ``step`` (what wandb plots them against)."""
        if self.run is not None and step >= self.first_step and values:
            self.run.log({key: float(value) for key, value in values.items()}, step=step)

    def log_video(self, tag: str, step: int, path: str | pathlib.Path) -> None:
        """A GIF written to the logdir (wandb copies the file; no encoder needed)."""
        if self.run is not None and step >= self.first_step:
            import wandb

            self.run.log({tag: wandb.Video(str(path), format="gif")}, step=step)

    def finish(self) -> None:
        if self.run is not None:
            self.run.finish()
            self.run = None


def make_tracker(project: str, logdir: str | pathlib.Path) -> WandbSink | None:
    """The Logger's tracker for ``--run.wandb=project``: None when the setting is off, and on
    processes other than the first of a multi-host run (one copy of the run is tracked)."""
    if not project:
        return None
    from scaffolder_jax.runtime import distributed

    return WandbSink(project, logdir) if distributed.is_main_process() else None

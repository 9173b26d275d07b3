"""Experiment tracking: provenance (git commit, command) in launches.jsonl and TensorBoard,
config and videos in TensorBoard, and the optional Weights & Biases sink, offline only: a fake
wandb module records exactly what the sink sends, and one real offline run shows that the
calls work with the pinned wandb. Nothing here reaches the network."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import textwrap
import time
import types

import numpy as np
import pytest
import yaml
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from experiments import run as cli
from scaffolder_jax.runtime import checkpoint as checkpoint_lib
from scaffolder_jax.runtime import host_loop, tracking
from scaffolder_jax.runtime.logger import Logger, read_jsonl, seed_means
from tests.cli_calls import exit_code, must_not_train
from tests.test_layout import ROOT

NAV = ["--env=blind_nav", "--configs=debug", "--compile_cache=none"]
CONFIG = "env: blind_nav\nrun:\n  steps: 110\n  seeds:\n  - 0\n  - 1\n"


def git(*args, cwd) -> str:
    return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@example.org", *args],
                          cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def accumulator(folder) -> EventAccumulator:
    """Every event file in ``folder``, read the way TensorBoard reads them (purges applied)."""
    events = EventAccumulator(str(folder), size_guidance={"tensors": 0, "images": 0,
                                                           "scalars": 0})
    events.Reload()
    return events


def texts(events: EventAccumulator, tag: str) -> list[tuple[int, str]]:
    return [(e.step, e.tensor_proto.string_val[0].decode())
            for e in events.Tensors(f"{tag}/text_summary")]


def frames_of(count: int, height: int, width: int) -> np.ndarray:
    """Distinct frames (a GIF writer merges identical neighbours)."""
    frames = np.zeros((count, height, width, 3), np.uint8)
    for t in range(count):
        frames[t, :, t % width] = (255, 40 * t % 256, 0)
    return frames


# --------------------------------------------------------------------------------------------
# Provenance
# --------------------------------------------------------------------------------------------


def test_provenance_names_the_checkouts_commit_and_unknown_outside_one(tmp_path, monkeypatch):
    sha, dirty = tracking.git_state(ROOT)
    assert sha == git("rev-parse", "HEAD", cwd=ROOT) and isinstance(dirty, bool)
    assert tracking.git_state(tmp_path) == ("unknown", None)   # not a git checkout

    repo = tmp_path / "repo"
    repo.mkdir()
    git("init", "-q", cwd=repo)
    (repo / "code.py").write_text("x = 1\n")
    git("add", "code.py", cwd=repo)
    git("commit", "-q", "-m", "one", cwd=repo)
    (repo / "untracked.log").write_text("logs do not change the code\n")
    assert tracking.git_state(repo) == (git("rev-parse", "HEAD", cwd=repo), False)
    (repo / "code.py").write_text("x = 2\n")
    assert tracking.git_state(repo)[1] is True

    record = tracking.provenance("python -m experiments.run --env=x", repo)
    assert record["command"] == "python -m experiments.run --env=x"
    assert record["git_sha"] == git("rev-parse", "HEAD", cwd=repo) and record["git_dirty"]
    import jax
    assert record["jax"] == jax.__version__ and record["devices"].startswith("cpu: ")

    monkeypatch.setenv("PATH", str(tmp_path / "no_git_here"))   # git missing
    assert tracking.git_state(repo) == ("unknown", None)


def test_the_run_command_appends_a_launch_line_per_start(tmp_path, monkeypatch):
    logdir = tmp_path / "run"
    trained = []
    monkeypatch.setattr(host_loop, "train", lambda setup, logdir, **_: trained.append(logdir))
    argv = [*NAV, "--steps=110", f"--logdir={logdir}"]
    assert cli.main(argv) == 0
    # as if the first start had saved a checkpoint at step 78
    (logdir / "checkpoints" / "78").mkdir(parents=True)
    checkpoint_lib.write_record(logdir / "checkpoints" / "78", (logdir / "config.yaml").read_text())
    assert cli.main(argv) == 0
    assert len(trained) == 2
    launches = read_jsonl(logdir / "launches.jsonl")
    assert [line["resume_from"] for line in launches] == [None, 78]
    sha = git("rev-parse", "HEAD", cwd=ROOT)
    for line in launches:
        assert line["command"] == "python -m experiments.run " + " ".join(argv)
        assert line["git_sha"] == sha
    # config.yaml, the resume identity, holds neither the commit nor the command
    config = (logdir / "config.yaml").read_text()
    assert sha not in config and "experiments.run" not in config
    assert tracking.last_launch(logdir) == launches[-1]


def test_a_torn_last_launch_line_is_skipped(tmp_path):
    tracking.record_launch(tmp_path, "python -m experiments.run --env=a")
    with open(tmp_path / "launches.jsonl", "a") as f:
        f.write('{"command": "python -m exp')
    assert tracking.last_launch(tmp_path)["command"] == "python -m experiments.run --env=a"
    assert tracking.last_launch(tmp_path / "none") is None


# --------------------------------------------------------------------------------------------
# TensorBoard: config and provenance as text, videos as animated images
# --------------------------------------------------------------------------------------------


def test_tensorboard_gets_the_config_and_commit_at_each_start(tmp_path):
    launch = tracking.record_launch(tmp_path, "python -m experiments.run --env=blind_nav")
    logger = Logger(tmp_path, seeds=(0, 1))
    logger.start_over()
    logger.write_start(0, CONFIG, launch)
    for step in (10, 20, 30):
        logger.write_metrics(step, [{"loss": step + 0.0}, {"loss": step + 2.0}])
    logger.close()

    # event files are read in the order of their names, which start with the second they
    # open in: a resume opens its own at least a second later (a restore and a compile)
    time.sleep(1.01 - time.time() % 1)
    resumed_launch = tracking.record_launch(tmp_path, "python -m experiments.run --env=blind_nav",
                                            resume_from=20)
    resumed = Logger(tmp_path, seeds=(0, 1))
    resumed.truncate_after(20)
    resumed.write_start(20, CONFIG, resumed_launch)
    resumed.write_metrics(30, [{"loss": 300.0}, {"loss": 302.0}])
    resumed.close()

    assert len(read_jsonl(tmp_path / "launches.jsonl")) == 2
    events = accumulator(tmp_path / "tb" / "mean")
    config = texts(events, "run/config")
    assert [step for step, _ in config] == [0, 20]
    assert all(text == f"```yaml\n{CONFIG.rstrip()}\n```" for _, text in config)
    launches = texts(events, "run/launch")
    assert [step for step, _ in launches] == [0, 20]
    assert f"| git_sha | {launch['git_sha']} |" in launches[0][1]
    assert "| resume_from | 20 |" in launches[1][1]
    # the scalars beside them: the mean over seeds, the resumed step once, after the purge
    assert [(e.step, e.value) for e in events.Scalars("loss")] == [(10, 11.0), (20, 21.0),
                                                                   (30, 301.0)]
    # the per-seed writers get no text
    assert not accumulator(tmp_path / "tb" / "seed_0").Tags()["tensors"]


def test_videos_reach_tensorboard_as_animated_gifs(tmp_path):
    logger = Logger(tmp_path, seeds=(0,))
    frames = frames_of(7, 12, 20)
    path = logger.write_video("eval_target", 40, frames, fps=10)
    logger.close()
    images = accumulator(tmp_path / "tb" / "mean").Images("eval/eval_target")
    assert [(i.step, i.height, i.width) for i in images] == [(40, 12, 20)]
    gif = images[0].encoded_image_string
    assert gif.startswith(b"GIF8") and gif == open(path, "rb").read()
    decoded = Image.open(io.BytesIO(gif))
    assert decoded.n_frames == 7 and decoded.size == (20, 12)
    decoded.seek(3)
    np.testing.assert_array_equal(np.asarray(decoded.convert("RGB")), frames[3])


def test_no_tensorboard_no_event_files(tmp_path):
    logger = Logger(tmp_path, seeds=(0,), tensorboard=False)
    logger.write_start(0, CONFIG, {"git_sha": "abc"})
    logger.write_video("eval_target", 0, frames_of(2, 4, 4))
    logger.close()
    assert not (tmp_path / "tb").exists()


# --------------------------------------------------------------------------------------------
# Weights & Biases
# --------------------------------------------------------------------------------------------


class FakeRun:
    def __init__(self, module, run_id: str, step: int):
        self.module, self.id, self.step, self.finished = module, run_id, step, False

    def log(self, values: dict, step: int):
        self.module.logged.append((self.id, step, values))

    def finish(self):
        self.finished = True


def fake_wandb() -> types.ModuleType:
    """A stand-in for the wandb module with its resume rule: a run reopened with its id
    starts at the step after the last one logged to it."""
    module = types.ModuleType("wandb")
    module.inits, module.logged, module.runs = [], [], []

    def init(**kwargs):
        module.inits.append(kwargs)
        done = [step for run_id, step, _ in module.logged if run_id == kwargs["id"]]
        module.runs.append(FakeRun(module, kwargs["id"], max(done) + 1 if done else 0))
        return module.runs[-1]

    module.init = init
    module.Video = lambda path, format: ("video", path, format)
    return module


def test_the_logger_sends_wandb_the_mean_over_seeds_scores_and_videos(tmp_path, monkeypatch):
    wandb = fake_wandb()
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    monkeypatch.delenv("WANDB_DIR", raising=False)
    launch = {"command": "python -m experiments.run --env=blind_nav", "git_sha": "abc123"}
    logger = Logger(tmp_path, seeds=(0, 1), tracker=tracking.make_tracker("proj", tmp_path))
    logger.write_start(0, CONFIG, launch)
    per_seed = [{"loss": 1.0, "train/target/score": 0.5}, {"loss": 3.0}]
    logger.write_metrics(10, per_seed)
    logger.write_scores(10, "target", [{"score": np.array([1.0, 0.0]), "return": np.ones(2),
                                        "length": np.full(2, 4.0)},
                                       {"score": np.array([0.0, 0.0]), "return": np.zeros(2),
                                        "length": np.full(2, 6.0)}])
    video = logger.write_video("eval_target", 10, frames_of(3, 4, 4))
    logger.close()

    (init,) = wandb.inits
    run_id = (tmp_path / "wandb_id").read_text().strip()
    assert init["project"] == "proj" and init["id"] == run_id and init["resume"] == "allow"
    assert init["dir"] == str(tmp_path) and init["name"] == tmp_path.name
    assert init["config"] == {**yaml.safe_load(CONFIG), "launch": launch}
    assert wandb.logged == [
        (run_id, 10, {"loss": 2.0, "train/target/score": 0.5}),   # TensorBoard's mean
        (run_id, 10, {"eval_episode/score": 0.25, "eval_episode/return": 0.5,
                      "eval_episode/length": 5.0}),
        (run_id, 10, {"eval/eval_target": ("video", video, "gif")}),
    ]
    assert seed_means(per_seed) == wandb.logged[0][2]
    assert wandb.runs[0].finished


def test_a_resumed_run_continues_its_wandb_run_and_skips_steps_it_already_sent(
        tmp_path, monkeypatch):
    """The host loop end to end with the stand-in agent: evaluations at 0 and at the end."""
    from tests.test_loop_host import budget, make_setup

    wandb = fake_wandb()
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    logdir = tmp_path / "run"
    logdir.mkdir()
    (logdir / "config.yaml").write_text(CONFIG)
    tracking.record_launch(logdir, "python -m experiments.run --first")
    host_loop.train(make_setup(steps=budget(2), wandb="proj"), logdir)
    first = read_jsonl(logdir / "metrics.jsonl")
    run_id = wandb.inits[0]["id"]
    assert (logdir / "wandb_id").read_text().strip() == run_id
    assert wandb.inits[0]["config"]["launch"]["command"] == "python -m experiments.run --first"
    assert wandb.inits[0]["config"]["run"] == yaml.safe_load(CONFIG)["run"]
    chunks = {step: values for _, step, values in wandb.logged if "counters/env_steps" in values}
    assert sorted(chunks) == [budget(1), budget(2)] == sorted({r["step"] for r in first})
    for step, sent in chunks.items():   # exactly TensorBoard's mean: over the seeds' lines
        lines = [{k: v for k, v in r.items() if k not in ("step", "seed")}
                 for r in first if r["step"] == step]
        assert sent == pytest.approx(seed_means(lines))
    evaluations = [step for _, step, values in wandb.logged if "eval/eval_target" in values]
    assert evaluations == [0, budget(2)]

    # killed after logging chunk 2 but before its checkpoint; resumed with a 3-chunk budget
    import shutil
    shutil.rmtree(logdir / "checkpoints" / str(budget(2)))
    tracking.record_launch(logdir, "python -m experiments.run --second", resume_from=budget(1))
    sent_before = len(wandb.logged)
    time.sleep(1.01 - time.time() % 1)   # as above: the resume's event files sort after
    host_loop.train(make_setup(steps=budget(3), wandb="proj"), logdir)
    assert [i["id"] for i in wandb.inits] == [run_id, run_id]
    assert wandb.runs[1].step == budget(2) + 1 and all(run.finished for run in wandb.runs)
    # chunk 2, recomputed, is already in the wandb run: only chunk 3 and its evaluation go
    resumed = wandb.logged[sent_before:]
    assert {step for _, step, _ in resumed} == {budget(3)} and len(resumed) == 4
    assert wandb.inits[1]["config"]["launch"]["resume_from"] == budget(1)

    events = accumulator(logdir / "tb" / "mean")
    assert [step for step, _ in texts(events, "run/config")] == [0, budget(1)]
    assert "--second" in texts(events, "run/launch")[-1][1]
    # the first attempt's video at budget(2) is hidden by the resume's purge marker
    assert [i.step for i in events.Images("eval/eval_target")] == [0, budget(3)]


def test_a_fresh_start_opens_a_new_wandb_run(tmp_path):
    first = tracking.wandb_run_id(tmp_path, fresh=True)
    assert tracking.wandb_run_id(tmp_path, fresh=False) == first
    assert tracking.wandb_run_id(tmp_path, fresh=True) != first


def test_a_failing_wandb_init_is_one_warning_and_training_goes_on(tmp_path, monkeypatch, capsys):
    wandb = fake_wandb()

    def refuse(**kwargs):
        raise RuntimeError("api_key not configured (no-tty)")

    wandb.init = refuse
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    logger = Logger(tmp_path, seeds=(0,), tracker=tracking.make_tracker("proj", tmp_path))
    logger.write_start(0, CONFIG, None)
    logger.write_metrics(5, [{"loss": 1.0}])
    logger.close()
    out = capsys.readouterr().out
    assert out.count("warning: wandb.init failed") == 1 and "api_key" in out
    assert read_jsonl(tmp_path / "metrics.jsonl")[0]["loss"] == 1.0


def test_the_real_wandb_writes_an_offline_run(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb_dir"))
    monkeypatch.setenv("WANDB_SILENT", "true")
    (tmp_path / "wandb_dir").mkdir()
    logdir = tmp_path / "run"
    logger = Logger(logdir, seeds=(0,), tracker=tracking.make_tracker("proj", logdir))
    logger.write_start(0, CONFIG, {"git_sha": "abc123"})
    logger.write_metrics(5, [{"loss": 1.5}])
    logger.write_video("eval_target", 5, frames_of(3, 8, 8))
    logger.close()
    run_id = (logdir / "wandb_id").read_text().strip()
    (run_dir,) = (tmp_path / "wandb_dir" / "wandb").glob(f"offline-run-*-{run_id}")
    assert (run_dir / f"run-{run_id}.wandb").stat().st_size > 0
    (gif,) = (run_dir / "files" / "media" / "videos" / "eval").glob("eval_target_5_*.gif")
    assert gif.read_bytes().startswith(b"GIF8")


def test_wandb_asked_for_but_not_installed_exits_2_with_the_install_hint(
        tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "wandb", None)   # `import wandb` raises ImportError
    monkeypatch.setattr(host_loop, "train", must_not_train)
    code = exit_code(lambda: cli.main([*NAV, "--run.wandb=proj", f"--logdir={tmp_path}"]))
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "pip install -e .[wandb]" in err and "--run.wandb=proj" in err
    assert not (tmp_path / "config.yaml").exists()


def test_the_wandb_setting_may_change_on_resume_and_names_no_logdir():
    from experiments import experiment as experiment_lib

    assert "run.wandb" in experiment_lib.RESUMABLE_CHANGES
    tree, default = (experiment_lib.parse_args([*NAV, *flag]) for flag in (["--run.wandb=proj"],
                                                                             []))
    assert (tree.run.wandb, default.run.wandb) == ("proj", "")
    assert tree.logdir == default.logdir


def test_training_with_wandb_off_never_imports_it(tmp_path):
    """A subprocess (this one may have imported wandb already): a whole fake-agent run."""
    script = textwrap.dedent(f"""
        import sys
        import tests.conftest  # noqa: F401  (CPU, the test compilation cache)
        from scaffolder_jax.runtime import host_loop
        from tests.test_loop_host import budget, make_setup
        host_loop.train(make_setup(steps=budget(1), eval_every=budget(1)), {str(tmp_path)!r})
        print(sorted(name for name in sys.modules if name.split(".")[0] == "wandb"))
    """)
    result = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().splitlines()[-1] == "[]"
    assert json.loads((tmp_path / "scores.jsonl").read_text().splitlines()[0])["step"] == 0


def test_the_run_command_feeds_its_logger_to_wandb_only_when_asked(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", fake_wandb())
    trackers = []
    monkeypatch.setattr(host_loop, "train",
                        lambda setup, logdir, logger: trackers.append(logger.tracker))
    assert cli.main([*NAV, "--steps=110", f"--logdir={tmp_path / 'off'}"]) == 0
    assert cli.main([*NAV, "--steps=110", f"--logdir={tmp_path / 'on'}",
                     "--run.wandb=proj"]) == 0
    assert trackers[0] is None and isinstance(trackers[1], tracking.WandbSink)

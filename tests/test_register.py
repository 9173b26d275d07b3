"""Tasks of the user's own: ``envs_mjx.register``, and ``--import_module`` of the run command
and the comparison, with the worked example ``examples/my_task.py`` (task ``point_goal``)."""

import dataclasses
import importlib
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

import envs_mjx
from envs_mjx import core, registry
from experiments import compare, settings, summarize
from experiments import experiment as experiment_lib
from experiments import run as cli
from scaffolder_jax.runtime import host_loop
from tests.cli_calls import exit_code, must_not_train

REPO = pathlib.Path(__file__).resolve().parent.parent
EXAMPLE = "examples.my_task"
# prefill (46 env steps at the debug config) + one 32-step chunk: the shortest run that trains
STEPS = 78


@pytest.fixture(autouse=True)
def forget_registrations():
    """Every test starts and ends with the built-in tasks only: a registration (or the example
    module, which registers on import) must not leak into other test modules, whose
    parametrisations list the envs."""
    before = set(sys.modules)
    yield
    for name in registry.list_envs():
        if registry.is_registered(name):
            registry.unregister(name)
    for module in set(sys.modules) - before:
        if module.startswith(("examples", "user_tasks")):
            del sys.modules[module]


def point_goal_class():
    return importlib.import_module(EXAMPLE).PointGoal


def one_error_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


# --------------------------------------------------------------------------------------------
# envs_mjx.register
# --------------------------------------------------------------------------------------------


def test_a_registered_class_is_listed_made_and_overridden():
    cls = point_goal_class()
    envs_mjx.register("my_point", cls)
    assert "my_point" in envs_mjx.list_envs()
    assert envs_mjx.list_envs() == sorted(envs_mjx.list_envs())
    env = envs_mjx.make("my_point", max_move=0.25)
    assert type(env) is cls and env.config == cls.Config(max_move=0.25)
    assert registry.task_class("my_point") is cls
    with pytest.raises(ValueError, match="unknown override"):
        envs_mjx.make("my_point", speed=1.0)
    with pytest.raises(TypeError, match="expected int"):
        envs_mjx.make("my_point", episode_length="long")


def test_a_factory_becomes_a_task_whose_parameters_are_its_config():
    cls = point_goal_class()

    def short_point(episode_length: int = 20, goal_radius=0.05):
        return cls(cls.Config(episode_length=episode_length, goal_radius=goal_radius))

    envs_mjx.register("short_point", short_point)
    config = registry.default_config("short_point")
    assert dataclasses.asdict(config) == {"episode_length": 20, "goal_radius": 0.05}
    env = envs_mjx.make("short_point", goal_radius=0.2)
    assert env.episode_length == 20 and env.config.goal_radius == 0.2
    with pytest.raises(TypeError, match="expected float"):   # typed from the default
        envs_mjx.make("short_point", goal_radius="wide")
    # the run command sees the factory's parameters as --task.<field>, typed
    tree = experiment_lib.parse_args(["--env=short_point", "--task.episode_length=7"])
    assert tree.task.episode_length == 7 and tree.task.goal_radius == 0.05
    assert registry.task_class("short_point") is cls


def test_a_factory_that_returns_no_env_is_refused_when_made():
    envs_mjx.register("not_an_env", lambda: "a string")
    with pytest.raises(TypeError, match="not an envs_mjx.core.Env"):
        envs_mjx.make("not_an_env")


@pytest.mark.parametrize("name", ["blind_nav", "car_flag", "probe_sign"])
def test_a_built_in_name_is_refused_even_with_replace(name):
    for replace in (False, True):
        with pytest.raises(ValueError, match=f"'{name}' is taken by a built-in task"):
            envs_mjx.register(name, point_goal_class(), replace=replace)
    assert not registry.is_registered(name)


def test_a_registered_name_is_refused_unless_replaced():
    cls = point_goal_class()
    envs_mjx.register("twice", cls)
    with pytest.raises(ValueError, match="'twice' is already registered.*replace=True"):
        envs_mjx.register("twice", cls)

    def wide(episode_length: int = 9):
        return cls(cls.Config(episode_length=episode_length))

    envs_mjx.register("twice", wide, replace=True)
    assert envs_mjx.make("twice").episode_length == 9   # the replacement is what is made


@pytest.mark.parametrize("name", ["", "Point", "2d_point", "my-task", "my task", "_hidden",
                                  "point.goal", None, 3])
def test_a_bad_name_is_refused(name):
    with pytest.raises(ValueError, match="is not valid"):
        envs_mjx.register(name, point_goal_class())
    assert set(registry.list_envs()) == set(settings.TASK_SETTINGS) | {"point_goal"}


class NotATask:
    pass


class LooseConfig(core.Env):
    @dataclasses.dataclass          # not frozen
    class Config:
        size: int = 3


def needs_an_argument(size):
    return None


@pytest.mark.parametrize("make_fn, message", [
    (NotATask, "not a subclass of envs_mjx.core.Env"),
    (LooseConfig, "must be frozen"),
    (needs_an_argument, "parameter 'size' must be a keyword parameter with a default"),
    (lambda *sizes: None, "parameter 'sizes'"),
    (lambda items=[1]: None, "mutable default"),
    (42, "an Env subclass or a factory"),
])
def test_a_make_fn_of_neither_form_is_refused(make_fn, message):
    with pytest.raises(TypeError, match=message):
        envs_mjx.register("odd_task", make_fn)
    assert not registry.is_registered("odd_task")


def test_settings_must_be_task_settings():
    with pytest.raises(TypeError, match="TaskSettings or None, got dict"):
        envs_mjx.register("odd_task", point_goal_class(), settings={"size": "xsmall"})

    @dataclasses.dataclass(frozen=True)
    class Other:
        size: str = "xsmall"

    envs_mjx.register("odd_task", point_goal_class(), settings=Other())
    with pytest.raises(ValueError, match="settings of type Other"):
        settings.task_settings("odd_task")


def test_the_registry_layer_imports_no_layer_above_it():
    """envs_mjx keeps registered settings opaque: importing it alone loads no experiments
    (nor learner) module."""
    probe = ("import sys, envs_mjx; envs_mjx.register('probe_only', lambda: None, "
             "settings=None); print(sorted({m.split('.')[0] for m in sys.modules} & "
             "{'experiments', 'scaffolder_jax'}))")
    result = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True,
                            text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "[]"


# --------------------------------------------------------------------------------------------
# The example task and its settings
# --------------------------------------------------------------------------------------------


def test_the_example_keeps_the_task_contract_and_can_be_solved():
    importlib.import_module(EXAMPLE)
    env = core.wrap_for_training(envs_mjx.make("point_goal"), num_envs=3)
    state = jax.jit(env.reset)(jax.random.key(0))
    env.obs_spec.check(state.obs, env.batch_shape)
    goal = np.asarray(state.obs["privileged"]["goal"][:, 0])
    assert np.all((0.3 <= np.abs(goal)) & (np.abs(goal) <= 1.0))
    assert state.info["sim_state"].shape == (3, 2)
    # moving straight at the goal (what a policy that sees it can do) reaches it in <= 10 steps
    step = jax.jit(env.step)
    toward = jnp.sign(state.obs["privileged"]["goal"])
    reached = np.zeros(3, bool)
    for _ in range(10):
        state = step(state, toward)
        env.obs_spec.check(state.obs, env.batch_shape)
        reached |= np.asarray(state.terminated & (state.reward == 1.0))
    assert reached.all()


def test_registered_settings_are_the_runs_defaults():
    tree = experiment_lib.parse_args([f"--import_module={EXAMPLE}", "--env=point_goal"])
    own = importlib.import_module(EXAMPLE).SETTINGS
    assert settings.task_settings("point_goal") is own
    assert (tree.env, tree.size, tree.run.steps, tree.run.eval_every) == (
        "point_goal", own.size, own.budget, own.eval_every)
    assert tree.run.train_ratio == own.train_ratio and tree.agent.budget == own.budget
    assert "point_goal" in settings.tasks_with_settings()
    paper = experiment_lib.parse_args(["--env=point_goal", "--configs=paper_envs"])
    assert paper.run.num_envs == own.paper_num_envs


def test_a_task_registered_without_settings_gets_the_default_ones():
    envs_mjx.register("plain_point", point_goal_class())
    tree = experiment_lib.parse_args(["--env=plain_point"])
    default = settings.DEFAULT_TASK_SETTINGS
    assert (tree.size, tree.run.steps, tree.run.train_ratio) == (
        default.size, default.budget, default.train_ratio)
    assert default == settings.TASK_SETTINGS["blind_nav"]   # the small tasks' settings


# --------------------------------------------------------------------------------------------
# --import_module
# --------------------------------------------------------------------------------------------


def test_the_help_lists_the_tasks_its_import_module_registers(capsys):
    assert exit_code(lambda: experiment_lib.parse_args(["--help"])) == 0
    envs_line = next(line for line in capsys.readouterr().out.splitlines()
                     if line.startswith("envs:"))
    assert "point_goal" not in envs_line and "blind_nav" in envs_line
    assert exit_code(lambda: experiment_lib.parse_args([f"--import_module={EXAMPLE}",
                                                        "--help"])) == 0
    out = capsys.readouterr().out
    assert "--import_module" in out
    envs_line = next(line for line in out.splitlines() if line.startswith("envs:"))
    assert "point_goal" in envs_line.split(": ", 1)[1].split(", ")


def test_an_env_without_its_module_names_the_flag(capsys):
    assert exit_code(lambda: experiment_lib.parse_args(["--env=point_goal"])) == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'point_goal'" in err and "--import_module=MODULE" in err


BROKEN = "import envs_mjx\nraise RuntimeError('the task is broken\\non two lines')\n"


@pytest.mark.parametrize("module, expected", [
    ("examples.no_such_task", "ModuleNotFoundError: No module named 'examples.no_such_task'"),
    ("user_tasks_broken", "RuntimeError: the task is broken on two lines"),
])
def test_a_module_that_fails_to_import_exits_2_with_one_line(module, expected, tmp_path,
                                                              monkeypatch, capsys):
    (tmp_path / "user_tasks_broken.py").write_text(BROKEN)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(host_loop, "train", must_not_train)
    argv = [f"--import_module={EXAMPLE},{module}", "--env=point_goal", "--configs=debug",
            f"--logdir={tmp_path / 'run'}"]
    assert exit_code(lambda: cli.main(argv)) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"--import_module={module}: importing {module} failed" in line
    assert expected in line
    assert not (tmp_path / "run").exists()


def test_a_module_that_registers_a_taken_name_is_reported(tmp_path, monkeypatch, capsys):
    (tmp_path / "user_tasks_dup.py").write_text(
        "import envs_mjx\nfrom examples.my_task import PointGoal\n"
        "envs_mjx.register('blind_nav', PointGoal)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert exit_code(lambda: experiment_lib.parse_args(
        ["--import_module=user_tasks_dup", "--env=blind_nav"])) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "user_tasks_dup" in line and "'blind_nav' is taken by a built-in task" in line


def test_compare_imports_the_module_and_reports_a_bad_one(capsys):
    args, passthrough = compare.parse([f"--import_module={EXAMPLE}", "--env=point_goal",
                                       "--methods=dreamerv3", "--seeds=1", "--configs=debug"])
    assert args.env == "point_goal" and passthrough == ["--configs=debug"]
    assert compare.main(["--import_module=examples.no_such_task", "--env=point_goal",
                         "--methods=dreamerv3", "--seeds=1"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "--import_module=examples.no_such_task" in line


# --------------------------------------------------------------------------------------------
# End to end: train the example through the run command, then summarize and compare it
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    logdir = tmp_path_factory.mktemp("own_task") / "run"
    command = [sys.executable, "-m", "experiments.run", f"--import_module={EXAMPLE}",
               "--env=point_goal", "--configs=debug", f"--steps={STEPS}", f"--logdir={logdir}"]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"})
    return logdir, result


def test_the_run_command_trains_the_example_and_records_its_config(trained):
    logdir, result = trained
    assert result.returncode == 0, result.stderr[-3000:]
    config = yaml.safe_load((logdir / "config.yaml").read_text())
    assert (config["env"], config["method"], config["size"]) == ("point_goal", "scaffolder",
                                                                 "debug")
    assert config["run"]["steps"] == STEPS
    assert config["task"] == {"episode_length": 50, "max_move": 0.1, "goal_radius": 0.1}
    scores = summarize.read_jsonl(logdir / "scores.jsonl")
    assert {(s["step"], s["policy"]) for s in scores} >= {(0, "target"), (STEPS, "target")}
    assert (logdir / "checkpoints" / str(STEPS)).is_dir()


def test_summarize_shows_the_registered_env_and_its_size(trained):
    logdir, result = trained
    assert result.returncode == 0, result.stderr[-3000:]
    text = summarize.summarize([logdir.parent])
    assert "| scaffolder | point_goal | debug | 1 | 2 |" in text
    assert f"| {STEPS} |" in text


def test_compare_passes_the_module_to_every_run(trained, tmp_path, capsys):
    logdir, result = trained
    assert result.returncode == 0, result.stderr[-3000:]
    commands = []

    def launch(method, command, extra_env):
        """Stands in for the run: records its command and copies the real run there."""
        commands.append(command)
        shutil.copytree(logdir, next(a.split("=", 1)[1] for a in command
                                     if a.startswith("--logdir=")))
        return type("Finished", (), {"poll": lambda self: 0, "wait": lambda self: 0})()

    code = compare.main([f"--import_module={EXAMPLE}", "--env=point_goal",
                         "--methods=scaffolder", "--seeds=1", "--configs=debug",
                         f"--out={tmp_path}"], launch=launch)
    assert code == 0, capsys.readouterr().err
    assert len(commands) == 1 and f"--import_module={EXAMPLE}" in commands[0]
    assert commands[0][2:4] == ["experiments.run", "--env=point_goal"]
    summary = (tmp_path / "summary.md").read_text()
    assert "# point_goal" in summary and "success rate" in summary  # the task's score_name

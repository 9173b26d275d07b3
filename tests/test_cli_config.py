"""The run command's config forms: ``--key value``, ``--help-all``, ``--config FILE.yaml`` and
the default logdir of a variation."""

from __future__ import annotations

import pathlib

import pytest
import yaml

from experiments import experiment as experiment_lib
from experiments import run as cli
from scaffolder_jax.runtime import host_loop
from tests.cli_calls import exit_code, must_not_train

NAV = ["--env=blind_nav", "--configs=debug"]


def parse(argv: list[str]) -> experiment_lib.Experiment:
    return experiment_lib.parse_args(argv)


def refused(argv: list[str], capsys) -> str:
    """The one error line of ``argv``, which must exit with code 2."""
    with pytest.raises(SystemExit) as exit_info:
        parse(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


# --------------------------------------------------------------------------------------------
# --key value
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("spaced, joined", [
    (["--agent.actor_opt.lr", "1e-4"], ["--agent.actor_opt.lr=1e-4"]),
    (["--run.num_envs", "8", "--agent.rssm.deter", "64"],
     ["--run.num_envs=8", "--agent.rssm.deter=64"]),
    (["--agent.method.critic_inputs", "deter,stoch", "--method", "no_scaff_wm"],
     ["--agent.method.critic_inputs=deter,stoch", "--method=no_scaff_wm"]),
    (["--steps", "2000", "--seeds", "3,5", "--configs", "debug", "--task.grid_size", "5"],
     ["--steps=2000", "--seeds=3,5", "--configs=debug", "--task.grid_size=5"]),
])
def test_key_space_value_resolves_like_key_equals_value(spaced, joined):
    spaced_tree = parse(["--env", "blind_nav", *spaced])
    assert spaced_tree == parse(["--env=blind_nav", *joined])
    assert spaced_tree != parse(["--env=blind_nav"])   # the values were read, not dropped


def test_a_negative_number_is_a_value():
    assert parse(["--env=blind_nav", "--task.grid_size", "-1"]).task.grid_size == -1
    probe = parse(["--env=probe_constant", "--task.obs_scale", "-1e-3"])
    assert probe.task.obs_scale == -1e-3


@pytest.mark.parametrize("tail", [[], ["--steps=500"], ["--run.num_envs=4"]])
def test_a_dotted_key_without_a_value_is_refused_naming_it(tail, capsys):
    line = refused(["--env=blind_nav", "--agent.actor_opt.lr", *tail], capsys)
    assert "--agent.actor_opt.lr has no value" in line


# --------------------------------------------------------------------------------------------
# --help and --help-all
# --------------------------------------------------------------------------------------------


def help_all(argv: list[str], capsys) -> dict[str, str]:
    """``--help-all``'s lines by their setting's key; it must exit 0."""
    with pytest.raises(SystemExit) as exit_info:
        parse([*argv, "--help-all"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    return {line.split(":")[0].strip(): line for line in out.splitlines()
            if line.startswith("  ")} | {"": out}


def test_help_all_lists_every_setting_with_its_type_and_default(capsys):
    lines = help_all([], capsys)   # no --env: blind_cube's defaults, which the header says
    default = parse(["--env=blind_cube"])
    assert f"agent.rssm.deter: int = {default.agent.rssm.deter}" in lines["agent.rssm.deter"]
    assert "agent.actor_opt.lr: float = 3e-05" in lines["agent.actor_opt.lr"]
    assert "run.num_envs: int = 256" in lines["run.num_envs"]
    assert "parallel envs per seed" in lines["run.num_envs"]
    assert "task.episode_length: int" in lines["task.episode_length"]
    assert "no --env given: blind_cube" in lines[""]
    # every setting of the tree, from the dataclasses
    assert set(experiment_lib.settings_of(default)) <= set(lines)


def test_help_all_shows_the_defaults_of_the_given_env_method_and_blocks(capsys):
    lines = help_all(["--env=blind_nav", "--method", "dreamerv3", "--configs=debug"], capsys)
    assert "--env=blind_nav --method=dreamerv3 --size=debug --configs=debug" in lines[""]
    assert "run.num_envs: int = 2" in lines["run.num_envs"]
    assert "task.grid_size: int = 15" in lines["task.grid_size"]
    assert "agent.method.arch: str = single" in lines["agent.method.arch"]


def test_help_ends_naming_help_all(capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "run settings (--run.<field>=V):" in out and "num_envs (default 4)" in out
    assert out.strip().splitlines()[-1].startswith("--help-all lists every")


# --------------------------------------------------------------------------------------------
# --config FILE.yaml
# --------------------------------------------------------------------------------------------


def write(path: pathlib.Path, text: str) -> str:
    path.write_text(text)
    return str(path)


def test_a_config_file_sets_nested_overrides_and_plain_flags(tmp_path):
    config = write(tmp_path / "c.yaml", "env: blind_nav\nmethod: dreamerv3\nconfigs: [debug]\n"
                   "seeds: [0, 3]\nsteps: 5e4\n"
                   "agent: {actor_opt: {lr: 1.0e-4}, method: {critic_inputs: [deter, stoch]}}\n"
                   "run: {num_envs: 16}\ntask: {grid_size: 7}\n")
    from_file = parse(["--config", config])
    assert from_file == parse(["--env=blind_nav", "--method=dreamerv3", "--configs=debug",
                               "--seeds=0,3", "--steps=5e4", "--agent.actor_opt.lr=1e-4",
                               "--run.num_envs=16", "--task.grid_size=7"])
    assert from_file.agent.method.critic_inputs == ("deter", "stoch")


def test_the_command_line_wins_over_the_config_file(tmp_path):
    config = write(tmp_path / "c.yaml", "env: blind_nav\nseeds: 4\n"
                   "agent: {actor_opt: {lr: 1.0e-4}}\nrun: {num_envs: 16}\n")
    tree = parse(["--run.num_envs", "8", f"--config={config}", "--seeds=1", "--env=bumps_2d"])
    assert (tree.env, tree.run.num_envs, tree.run.seeds) == ("bumps_2d", 8, (0,))
    assert tree.agent.actor_opt.lr == 1e-4   # what the command line leaves alone stays


@pytest.mark.parametrize("text, expected", [
    ("agnt: {actor_opt: {lr: 1}}\n", "unknown key 'agnt'; valid keys: run, agent, task"),
    ("agent: {actor_opt: {lrr: 1}}\n", "unknown field 'lrr' in agent.actor_opt; valid fields: "
                                       "lr, eps, clip"),
    ("run: 5\n", "run is 5, not a mapping of run.* settings"),
    ("agent: {actor_opt: [1\n", "is not valid YAML"),
    ("- 1\n- 2\n", "holds a list, not a mapping"),
    ("resume_with_changes: true\n", "unknown key 'resume_with_changes'"),
    (None, "cannot be read (No such file or directory)"),
])
def test_a_bad_config_file_exits_2_naming_the_problem(text, expected, tmp_path, capsys):
    path = tmp_path / "c.yaml"
    if text is not None:
        path.write_text(text)
    assert expected in refused(["--env=blind_nav", "--config", str(path)], capsys)


def test_a_block_name_given_to_config_points_at_configs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)   # no file named debug here
    line = refused(["--env=blind_nav", "--config=debug"], capsys)
    assert "cannot be read" in line and "--configs=debug" in line


def test_a_bad_config_file_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)   # where a default logdir would go
    monkeypatch.setattr(host_loop, "train", must_not_train)
    config = write(tmp_path / "c.yaml", "run: {num_envs: four}\n")
    assert exit_code(lambda: cli.main([*NAV, f"--config={config}"])) == 2
    assert exit_code(lambda: cli.main([*NAV, "--config", str(tmp_path / "missing.yaml"),
                                       "--logdir", str(tmp_path / "run")])) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.yaml"]


# --------------------------------------------------------------------------------------------
# Default logdirs
# --------------------------------------------------------------------------------------------


def test_a_variation_names_its_own_default_logdir():
    default = parse(["--env=blind_cube"]).logdir
    assert default == "logs/blind_cube/scaffolder-large"
    lr = parse(["--env=blind_cube", "--agent.actor_opt.lr=1e-4"]).logdir
    assert lr == "logs/blind_cube/scaffolder-large,agent.actor_opt.lr=0.0001"
    assert parse(["--env=blind_cube", "--agent.actor_opt.lr", "0.0001"]).logdir == lr
    envs = parse(["--env=blind_cube", "--run.num_envs=16"]).logdir
    assert len({default, lr, envs}) == 3
    both = parse(["--env=blind_cube", "--run.num_envs=16", "--agent.actor_opt.lr=1e-4"])
    assert both.logdir == ("logs/blind_cube/scaffolder-large,agent.actor_opt.lr=0.0001,"
                           "run.num_envs=16")
    # a value equal to the default is no variation; config blocks are named
    assert parse(["--env=blind_cube", "--agent.actor_opt.lr=3e-5"]).logdir == default
    assert parse(["--env=blind_cube", "--configs=paper_envs"]).logdir == default + "+paper_envs"


def test_settings_a_resume_may_change_keep_the_logdir():
    default = parse(["--env=blind_cube"]).logdir
    assert parse(["--env=blind_cube", "--steps=1e7", "--eval_every=5000",
                  "--run.save_every=60"]).logdir == default
    # --resume_with_changes continues the run with another learning rate: the same folder
    assert parse(["--env=blind_cube", "--agent.actor_opt.lr=1e-4",
                  "--resume_with_changes"]).logdir == default


def test_a_value_unfit_for_a_folder_name_is_named_by_a_hash():
    one = parse(["--env=blind_nav", "--method=dreamerv3", "--agent.ignore_keys=a/b"]).logdir
    other = parse(["--env=blind_nav", "--method=dreamerv3", "--agent.ignore_keys=a/c"]).logdir
    assert one.startswith("logs/blind_nav/dreamerv3-xsmall,1-changes-") and one.count("/") == 2
    assert one != other
    assert one == parse(["--env=blind_nav", "--method=dreamerv3",
                         "--agent.ignore_keys", "a/b"]).logdir


def test_an_explicit_logdir_is_kept_as_given(tmp_path):
    logdir = str(tmp_path / "mine")
    assert parse(["--env=blind_cube", "--agent.actor_opt.lr=1e-4",
                  f"--logdir={logdir}"]).logdir == logdir


def _fake_checkpointed_run(logdir: pathlib.Path, argv: list[str]) -> None:
    """A logdir as a run of ``argv`` leaves it after a checkpoint (config and its record)."""
    text = yaml.safe_dump(cli.to_plain(parse([*argv, f"--logdir={logdir}"])), sort_keys=False)
    (logdir / "checkpoints" / "110").mkdir(parents=True)
    (logdir / "checkpoints" / "110" / "run_config.yaml").write_text(text)
    (logdir / "config.yaml").write_text(text)
    (logdir / "metrics.jsonl").write_text('{"step": 78, "seed": 0}\n')


def test_a_variation_beside_a_run_starts_its_own_and_the_same_command_resumes(
        tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    trained = []
    monkeypatch.setattr(host_loop, "train", lambda setup, logdir, **_: trained.append(str(logdir)))
    original = tmp_path / parse(NAV).logdir
    _fake_checkpointed_run(original, NAV)
    variation = [*NAV, "--agent.actor_opt.lr", "1e-3", "--compile_cache=none"]
    assert cli.main(variation) == 0                # not refused: a folder of its own
    assert cli.main([*NAV, "--compile_cache=none"]) == 0    # the original resumes
    assert cli.main([*variation, "--steps=200"]) == 0       # so does the variation
    assert trained == [parse(variation).logdir, parse(NAV).logdir, parse(variation).logdir]
    assert trained[0] == "logs/blind_nav/scaffolder-debug+debug,agent.actor_opt.lr=0.001"
    written = yaml.safe_load((tmp_path / trained[0] / "config.yaml").read_text())
    assert written["agent"]["actor_opt"]["lr"] == 1e-3
    # an explicit --logdir still refuses another config
    assert cli.main([*variation, f"--logdir={original}"]) == 2
    assert "agent.actor_opt.lr: 3e-05 -> 0.001" in capsys.readouterr().err

"""experiments/compare.py on hand-written run folders with known answers (nothing trains)."""

import json
import math
import pathlib
import signal
import sys

import numpy as np
import pytest
import yaml

from experiments import compare
from scaffolder_jax.runtime.device_turn import TURN_VARIABLE
from scaffolder_jax.runtime.logger import standard_error

SEEDS = (0, 1, 2)
# method -> step -> per-seed scores (None: that seed has not reached the step)
SCORES = {
    "dreamerv3": {0: [0.0, 0.1, 0.2], 1000: [0.1, 0.1, 0.1], 2000: [0.1, 0.2, 0.3]},
    "dreamerv3_privileged": {0: [0.1, 0.1, 0.1], 1000: [0.5, 0.5, 0.5],
                             2000: [0.6, 0.8, 1.0]},
    # seed 2 has not reached 2000 yet, so the final step is 1000
    "scaffolder": {0: [0.0, 0.0, 0.0], 1000: [0.1, 0.2, 0.6], 2000: [1.0, 1.0, None]},
}


def write_run(logdir, method, scores, episodes=4, eval_episodes=4, env="blind_nav"):
    """A run folder as experiments.run writes it; ``episodes=None`` leaves ``episode_scores``
    out of the records (older runs), so the config's ``run.eval_episodes`` counts."""
    logdir = pathlib.Path(logdir)
    logdir.mkdir(parents=True, exist_ok=True)
    config = {"env": env, "method": method, "size": "debug",
              "run": {"steps": 2000, "seeds": list(SEEDS), "eval_episodes": eval_episodes}}
    (logdir / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    lines = []
    for step, per_seed in scores.items():
        for seed, score in zip(SEEDS, per_seed):
            if score is None:
                continue
            record = {"step": step, "seed": seed, "policy": "target", "score": score,
                      "return": score, "length": 50.0}
            if episodes is not None:
                record["episode_scores"] = [score] * episodes
            lines.append(record)
            lines.append({**record, "policy": "explore", "score": 9.0})  # never compared
    (logdir / "scores.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return logdir


def _write_all(out):
    runs = out / "runs"
    write_run(runs / "dreamerv3", "dreamerv3", SCORES["dreamerv3"])
    write_run(runs / "dreamerv3_privileged", "dreamerv3_privileged",
               SCORES["dreamerv3_privileged"], episodes=None, eval_episodes=5)
    write_run(runs / "scaffolder", "scaffolder", SCORES["scaffolder"], episodes=6)
    # A resumed run evaluated step 2000 of dreamerv3's seed 0 again: the later line counts.
    with open(runs / "dreamerv3" / "scores.jsonl", "r+") as f:
        text = f.read()
        f.seek(0)
        f.write(json.dumps({"step": 2000, "seed": 0, "policy": "target", "score": 0.9,
                            "return": 0.9, "length": 50.0, "episode_scores": [0.9] * 4})
                + "\n" + text)
    return runs


def _se(values):
    mean = sum(values) / len(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1) / len(values))


def test_final_scores_normalisation_and_overlap_are_the_hand_computed_ones(tmp_path):
    runs = compare.read_runs(_write_all(tmp_path))
    assert [run.name for run in runs] == ["scaffolder", "dreamerv3", "dreamerv3_privileged"]
    results = compare.summarise(runs)
    low, high, scaff = (results[m] for m in ("dreamerv3", "dreamerv3_privileged", "scaffolder"))

    assert low["step"] == 2000 and high["step"] == 2000 and scaff["step"] == 1000
    assert low["mean"] == pytest.approx(0.2) and low["median"] == pytest.approx(0.2)
    assert low["se"] == pytest.approx(0.1 / math.sqrt(3))
    assert low["per_seed"] == pytest.approx({0: 0.1, 1: 0.2, 2: 0.3})
    assert high["mean"] == pytest.approx(0.8) and high["se"] == pytest.approx(0.2 / math.sqrt(3))
    assert scaff["mean"] == pytest.approx(0.3) and scaff["median"] == pytest.approx(0.2)
    assert scaff["se"] == pytest.approx(_se([0.1, 0.2, 0.6]))
    assert scaff["se"] == pytest.approx(math.sqrt(0.07 / 3))

    assert low["episodes_per_seed"] == {0: 4, 1: 4, 2: 4} and low["episodes"] == 12
    assert high["episodes_per_seed"] == {0: 5, 1: 5, 2: 5} and high["episodes"] == 15
    assert scaff["episodes"] == 18 and scaff["seeds"] == 3
    assert scaff["size"] == "debug" and scaff["run_steps"] == 2000

    # (score - 0.2) / (0.8 - 0.2), from the means and from the medians
    assert scaff["normalised"] == pytest.approx(1 / 6)
    assert scaff["normalised_median"] == pytest.approx(0.0)
    assert low["normalised"] == 0.0 and high["normalised"] == pytest.approx(1.0)
    assert high["normalised_median"] == pytest.approx(1.0)
    # scaffolder [0.147, 0.453] meets dreamerv3's [0.142, 0.258]; privileged [0.685, 0.915] not
    assert scaff["overlaps_dreamerv3"] is True
    assert high["overlaps_dreamerv3"] is False
    assert low["overlaps_dreamerv3"] is None


def test_curves_use_only_steps_every_seed_reached(tmp_path):
    runs = {run.name: run for run in compare.read_runs(_write_all(tmp_path))}
    steps, medians, errors = compare.curve(runs["scaffolder"])
    assert steps == [0, 1000]
    assert medians == pytest.approx([0.0, 0.2]) and errors == pytest.approx([0.0, _se([0.1, 0.2,
                                                                                         0.6])])
    assert standard_error([0.7]) == 0.0


def test_normalisation_needs_both_references_and_a_nonzero_gap(tmp_path):
    assert compare.normalise(0.5, 0.3, 0.3) is None
    assert compare.normalise(None, 0.0, 1.0) is None
    runs = _write_all(tmp_path)
    for path in (runs / "dreamerv3_privileged").iterdir():
        path.unlink()
    (runs / "dreamerv3_privileged").rmdir()
    results = compare.summarise(compare.read_runs(runs))
    assert set(results) == {"scaffolder", "dreamerv3"}
    assert results["scaffolder"]["normalised"] is None
    assert results["scaffolder"]["normalised_median"] is None
    assert results["scaffolder"]["overlaps_dreamerv3"] is True


def test_plot_only_writes_the_png_json_and_markdown(tmp_path, capsys):
    _write_all(tmp_path)
    argv = ["--env=blind_nav", "--plot_only", f"--out={tmp_path}"]
    assert compare.main(argv) == 0
    png = (tmp_path / "curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["env"] == "blind_nav"
    assert summary["command"] == f"python -m experiments.compare {' '.join(argv)}"
    assert list(summary["methods"]) == ["scaffolder", "dreamerv3", "dreamerv3_privileged"]
    assert summary["methods"]["scaffolder"]["normalised"] == pytest.approx(1 / 6)
    assert summary["methods"]["dreamerv3"]["normalised_median"] == 0.0
    assert summary["methods"]["dreamerv3"]["overlaps_dreamerv3"] is None
    markdown = (tmp_path / "summary.md").read_text()
    assert f"python -m experiments.compare {' '.join(argv)}" in markdown
    assert ("| scaffolder | debug | 2,000 | 1,000 | 3 | 6 / 18 | 0.200 [0.100, 0.600] | 0.000 | "
            "0.300 ± 0.153 [0.100, 0.600] | 0.167 | - | 0.900 | yes |") in markdown
    # 3 seeds against 3, every upper-bound seed above every dreamerv3 seed: the observed split
    # and its mirror are 2 of the C(6, 3) = 20, so p = 0.1
    assert summary["methods"]["dreamerv3_privileged"]["p_vs_dreamerv3"] == pytest.approx(0.1)
    assert ("| dreamerv3 | debug | 2,000 | 2,000 | 3 | 4 / 12 | 0.200 [0.100, 0.300] | 0.000 | "
            "0.200 ± 0.058 [0.100, 0.300] | 0.000 | - | - | - |") in markdown
    assert ("| dreamerv3_privileged | debug | 2,000 | 2,000 | 3 | 5 / 15 | 0.800 [0.600, 1.000] | "
            "1.000 | 0.800 ± 0.115 [0.600, 1.000] | 1.000 | - | 0.100 | no |") in markdown
    assert "| scaffolder |" in capsys.readouterr().out
    # --methods picks some of the runs
    assert compare.main(argv + ["--methods=scaffolder"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert list(summary["methods"]) == ["scaffolder"]
    assert summary["methods"]["scaffolder"]["normalised"] is None


def test_references_are_drawn_as_labelled_horizontal_lines(tmp_path):
    _write_all(tmp_path)
    runs = compare.read_runs(tmp_path / "runs")
    figure = compare.plot_curves(runs, "blind_nav", tmp_path / "curves.png",
                                 (("blind optimum", 0.833), ("random walk", 0.326)))
    lines = {line.get_label(): line for line in figure.axes[0].lines}
    for label, value in (("blind optimum (0.833)", 0.833), ("random walk (0.326)", 0.326)):
        ys = lines[label].get_ydata()
        assert list(ys) == [value, value]   # flat across the plot
    argv = ["--env=blind_nav", "--plot_only", f"--out={tmp_path}",
            "--reference=blind optimum=0.833"]
    assert compare.main(argv) == 0
    assert "--reference" in json.loads((tmp_path / "summary.json").read_text())["command"]


@pytest.mark.parametrize("text", ["0.8", "optimum=", "=0.5", "optimum=high", "optimum=nan"])
def test_a_bad_reference_exits_2_naming_the_flag(tmp_path, capsys, text):
    _write_all(tmp_path)
    assert compare.main(["--env=blind_nav", "--plot_only", f"--out={tmp_path}",
                         f"--reference={text}"]) == 2
    err = capsys.readouterr().err
    assert "--reference" in err and "LABEL=SCORE" in err and len(err.splitlines()) == 1


def test_plot_only_without_runs_exits_2(tmp_path, capsys):
    assert compare.main(["--env=blind_nav", "--plot_only", f"--out={tmp_path}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no run folder with a scores.jsonl") and str(tmp_path) in err
    assert not (tmp_path / "summary.json").exists()


@pytest.mark.parametrize("argv, names", [
    (["--env=nope", "--methods=scaffolder", "--seeds=1"], ["--env", "blind_nav", "blind_cube"]),
    (["--env=blind_nav", "--methods=scaffolder,bogus", "--seeds=1"],
     ["--methods", "bogus", "dreamerv3_privileged", "no_scaff_wm"]),
    (["--env=blind_nav", "--seeds=1"], ["--methods", "scaffolder"]),
    (["--env=blind_nav", "--methods=scaffolder"], ["--seeds"]),
    (["--methods=scaffolder", "--seeds=1"], ["--env"]),
    (["--env=blind_nav", "--methods=scaffolder", "--seeds=1", "--logdir=x"], ["--logdir", "--out"]),
])
def test_bad_input_exits_2_with_one_line_naming_the_valid_values(argv, names, tmp_path, capsys):
    calls = []
    code = compare.main(argv + [f"--out={tmp_path}"], launch=lambda *a: calls.append(a) or 0)
    err = capsys.readouterr().err
    assert code == 2 and not calls
    assert err.startswith("error: ") and err.count("\n") == 1
    for name in names:
        assert name in err


class _FinishedProcess:
    """A run that has already ended with ``code`` (the launcher did its work)."""

    def __init__(self, code: int):
        self.code, self.signals = code, []

    def poll(self):
        return self.code

    def wait(self):
        return self.code

    def send_signal(self, signum):
        self.signals.append(signum)

    def kill(self):
        self.signals.append("kill")


def _fake_launcher(calls, fail=(), codes=None):
    def launch(method, command, extra_env):
        calls.append((method, command))
        if method in fail:
            return _FinishedProcess((codes or {}).get(method, 1))
        logdir = next(a.split("=", 1)[1] for a in command if a.startswith("--logdir="))
        write_run(logdir, method, SCORES[method])
        return _FinishedProcess(0)
    return launch


def test_main_runs_each_method_with_its_logdir_and_the_passthrough(tmp_path, capsys):
    calls = []
    passthrough = ["--configs=debug", "--task.grid_size=5", "--size", "debug",
                   "--eval_every=500", "--compile_cache=none"]
    code = compare.main(["--env=blind_nav", "--methods=scaffolder,dreamerv3,dreamerv3_privileged",
                         "--seeds=3", "--steps", "2000", f"--out={tmp_path}", *passthrough],
                        launch=_fake_launcher(calls, fail=("dreamerv3_privileged",)))
    assert code == 1
    assert [method for method, _ in calls] == ["scaffolder", "dreamerv3", "dreamerv3_privileged"]
    for method, command in calls:
        assert command == [sys.executable, "-m", "experiments.run", "--env=blind_nav",
                           f"--method={method}", "--seeds=3",
                           f"--logdir={tmp_path / 'runs' / method}", "--steps=2000",
                           *passthrough]
    captured = capsys.readouterr()
    assert f"== method 2/3: dreamerv3 -> {tmp_path / 'runs' / 'dreamerv3'}" in captured.out
    assert "dreamerv3_privileged failed with exit code 1" in captured.out
    assert "dreamerv3_privileged (exit code 1)" in captured.err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert list(summary["methods"]) == ["scaffolder", "dreamerv3"]
    assert summary["methods"]["scaffolder"]["overlaps_dreamerv3"] is True
    assert (tmp_path / "curves.png").exists()


def test_a_usage_error_of_a_run_stops_at_once_with_2(tmp_path, capsys):
    calls = []
    launch = _fake_launcher(calls, fail=("scaffolder",), codes={"scaffolder": 2})
    assert compare.main(["--env=blind_nav", "--methods=scaffolder,dreamerv3", "--seeds=3",
                         f"--out={tmp_path}"], launch=launch) == 2
    assert [method for method, _ in calls] == ["scaffolder"]
    assert "scaffolder" in capsys.readouterr().err
    assert not (tmp_path / "summary.json").exists()


def test_run_method_streams_prefixed_lines_and_returns_the_exit_code(capsys):
    script = "import sys; print('step 1'); print('to stderr', file=sys.stderr); sys.exit(3)"
    assert compare.run_method("scaffolder", [sys.executable, "-c", script]) == 3
    out = capsys.readouterr().out.splitlines()
    assert out == ["[scaffolder] step 1", "[scaffolder] to stderr"]


class _LiveProcess:
    """A run that trains until a signal: SIGTERM ends it with 143 (its checkpoint written),
    unless it ignores SIGTERM; kill ends it with -9."""

    def __init__(self, ignores_sigterm=False):
        self.code, self.signals, self.ignores_sigterm = None, [], ignores_sigterm

    def poll(self):
        return self.code

    def wait(self):
        assert self.code is not None, "waited for a live run"
        return self.code

    def send_signal(self, signum):
        self.signals.append(signum)
        if not self.ignores_sigterm:
            self.code = 143

    def kill(self):
        self.signals.append("kill")
        self.code = -9


def _live_launcher(calls, processes, ignoring=()):
    def launch(method, command, extra_env):
        logdir = next(a.split("=", 1)[1] for a in command if a.startswith("--logdir="))
        write_run(logdir, method, SCORES[method])   # evaluations so far
        calls.append((method, extra_env, [m for m, p in processes.items() if p.code is None]))
        processes[method] = _LiveProcess(ignores_sigterm=method in ignoring)
        return processes[method]
    return launch


@pytest.fixture
def fast_polling(monkeypatch):
    monkeypatch.setattr(compare, "POLL_S", 0.01)


def test_concurrent_runs_start_together_and_stop_at_the_wall_budget(tmp_path, capsys,
                                                                      fast_polling):
    calls, processes = [], {}
    code = compare.main(["--env=blind_nav", "--methods=scaffolder,dreamerv3,dreamerv3_privileged",
                         "--seeds=3", f"--out={tmp_path}", "--concurrent", "--wall_budget=0.3",
                         "--summary_every=0.05"], launch=_live_launcher(calls, processes))
    assert code == 0
    # all three were started before any ended, each told to take a third of 90% of the memory
    assert [live for _, _, live in calls] == [[], ["scaffolder"], ["scaffolder", "dreamerv3"]]
    assert all(env["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.300" for _, env, _ in calls)
    assert all(p.signals == [signal.SIGTERM] for p in processes.values())
    out = capsys.readouterr().out
    assert "stopped at the wall-clock budget: scaffolder, dreamerv3, dreamerv3_privileged" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert list(summary["methods"]) == ["scaffolder", "dreamerv3", "dreamerv3_privileged"]


def test_take_turns_starts_every_run_at_once_with_the_whole_device(tmp_path, monkeypatch,
                                                                   fast_polling):
    for name in ("XLA_PYTHON_CLIENT_MEM_FRACTION", "XLA_PYTHON_CLIENT_PREALLOCATE"):
        monkeypatch.delenv(name, raising=False)
    calls, processes = [], {}
    code = compare.main(["--env=blind_nav", "--methods=dreamerv3,dreamerv3_privileged",
                         "--seeds=3", f"--out={tmp_path}", "--take_turns",
                         "--wall_budget=0.3", "--summary_every=0.05"],
                        launch=_live_launcher(calls, processes))
    assert code == 0
    assert [live for _, _, live in calls] == [[], ["dreamerv3"]]   # started together
    for _, env, _ in calls:
        assert env[TURN_VARIABLE] == str(tmp_path / compare.TURN_FILE)
        assert env["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"   # nothing taken before its turn
        assert env["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.900"   # each has all of it
    assert all(p.signals == [signal.SIGTERM] for p in processes.values())


def test_a_run_that_ignores_the_stop_is_killed_after_the_grace(tmp_path, capsys, fast_polling):
    calls, processes = [], {}
    code = compare.main(["--env=blind_nav", "--methods=scaffolder,dreamerv3", "--seeds=1",
                         f"--out={tmp_path}", "--concurrent", "--wall_budget=0.1",
                         "--grace=0.2"],
                        launch=_live_launcher(calls, processes, ignoring=("dreamerv3",)))
    assert code == 0
    assert processes["scaffolder"].signals == [signal.SIGTERM]
    assert processes["dreamerv3"].signals[0] == signal.SIGTERM
    assert processes["dreamerv3"].signals[-1] == "kill"


def test_one_after_the_other_the_budget_skips_the_methods_not_started(tmp_path, capsys,
                                                                       fast_polling):
    calls, processes = [], {}
    code = compare.main(["--env=blind_nav", "--methods=scaffolder,dreamerv3", "--seeds=1",
                         f"--out={tmp_path}", "--wall_budget=0.2"],
                        launch=_live_launcher(calls, processes))
    assert code == 0
    assert [method for method, _, _ in calls] == ["scaffolder"]
    assert "XLA_PYTHON_CLIENT_MEM_FRACTION" not in calls[0][1]
    assert "not started: dreamerv3" in capsys.readouterr().out


@pytest.mark.parametrize("flag", ["--wall_budget=-1", "--grace=nan", "--summary_every=0"])
def test_bad_budget_flags_exit_2(flag, tmp_path, capsys):
    assert compare.main(["--env=blind_nav", "--methods=scaffolder", "--seeds=1",
                         f"--out={tmp_path}", flag], launch=lambda *a: 0) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {flag.split('=')[0]}") and err.count("\n") == 1


def test_the_default_output_folder_is_not_the_committed_results(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    calls = []
    compare.main(["--env=blind_nav", "--methods=scaffolder", "--seeds=1"],
                 launch=_fake_launcher(calls))
    (method, command), = calls
    assert f"--logdir={pathlib.Path('logs/compare/blind_nav/runs/scaffolder')}" in command
    assert (tmp_path / "logs/compare/blind_nav/summary.json").exists()
    assert not (tmp_path / "experiments").exists()


def test_statistics_against_hand_checked_values():
    # exact permutation test: of the 20 ways to split {1..6} into two triples, only
    # {4,5,6}|{1,2,3} and its mirror are as far apart as observed
    assert compare.permutation_p_value([4, 5, 6], [1, 2, 3]) == pytest.approx(0.1)
    assert compare.permutation_p_value([1.0], [2.0, 3.0]) is None
    # the interquartile mean of 0..7 is the mean of 2, 3, 4, 5
    assert compare.iqm([0, 1, 2, 3, 4, 5, 6, 7]) == pytest.approx(3.5)
    # resampling two seeds (0 and 1) gives means 0, 0.5, 1 with chances 1/4, 1/2, 1/4: the
    # 2.5th and 97.5th percentiles are 0 and 1
    assert compare.bootstrap_interval([0.0, 1.0], np.mean) == [0.0, 1.0]
    assert compare.bootstrap_interval([0.5] * 4, np.mean) == [0.5, 0.5]
    assert compare.bootstrap_interval([0.5], np.mean) is None


def _run_of(name, per_seed):
    seeds = tuple(range(len(per_seed)))
    return compare.Run(name=name, logdir=pathlib.Path(name), config={}, seeds=seeds,
                       scores={0: dict(zip(seeds, per_seed))}, episodes={})


def test_iqm_needs_five_seeds():
    results = compare.summarise([_run_of("dreamerv3", [0.0, 0.1, 0.2, 0.3]),
                                 _run_of("scaffolder", [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])])
    assert results["dreamerv3"]["iqm"] is None and results["dreamerv3"]["iqm_ci"] is None
    assert results["scaffolder"]["iqm"] == pytest.approx(0.35)
    low, high = results["scaffolder"]["iqm_ci"]
    assert 0.0 <= low <= 0.35 <= high <= 0.7


def test_plots_and_tables_say_what_the_score_measures():
    assert compare.score_name("blind_nav") == "success rate"
    assert compare.score_name("car_flag") == "return"
    assert compare.score_name("blind_cube") == "success rate"
    assert compare.score_name("noisy_monkey") == "handholds reached"
    assert compare.needs_log_axis([16_000, 500_000]) and not compare.needs_log_axis([16_000, 20_000])


def test_the_summary_warns_when_the_upper_bound_has_not_learnt(tmp_path):
    runs = [_run_of("dreamerv3", [0.5, 0.6]), _run_of("dreamerv3_privileged", [0.4, 0.5]),
            _run_of("scaffolder", [0.9, 1.0])]
    markdown = compare.summary_markdown("car_flag", "cmd", compare.summarise(runs))
    assert ("**Warning**: the upper bound is not clearly above the lower bound "
            "(dreamerv3_privileged median 0.450") in markdown
    # above it, but within a standard error: still a warning
    close = [_run_of("dreamerv3", [0.4, 0.6]), _run_of("dreamerv3_privileged", [0.5, 0.7])]
    assert "Warning" in compare.summary_markdown("car_flag", "cmd", compare.summarise(close))
    learnt = [_run_of("dreamerv3", [0.40, 0.42]), _run_of("dreamerv3_privileged", [0.9, 0.92])]
    assert "Warning" not in compare.summary_markdown("car_flag", "cmd", compare.summarise(learnt))


def test_the_privileged_policy_is_drawn_where_the_run_evaluated_it(tmp_path):
    logdir = tmp_path / "scaffolder"
    write_run(logdir, "scaffolder", SCORES["scaffolder"])
    with open(logdir / "scores.jsonl", "a") as f:
        for seed, score in zip(SEEDS, (0.2, 0.4, 0.9)):
            f.write(json.dumps({"step": 1000, "seed": seed, "policy": "explore",
                                "score": score}) + "\n")
    # the fixture's runs evaluate π⁺ at 9.0 at every step; step 1000's later lines win
    run = compare.read_run(logdir)
    assert compare.explore_curve(run) == ([0, 1000], [9.0, 0.4])
    # a method without a privileged policy has no π⁺ curve
    target_only = tmp_path / "dreamerv3"
    target_only.mkdir()
    (target_only / "scores.jsonl").write_text(
        json.dumps({"step": 0, "seed": 0, "policy": "target", "score": 0.5}) + "\n")
    assert compare.explore_curve(compare.read_run(target_only)) == ([], [])

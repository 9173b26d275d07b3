"""experiments/summarize.py on hand-written run folders with known answers."""

import json

import pytest

from experiments import summarize


def write_run(folder, method, scores, metrics=()):
    folder.mkdir()
    (folder / "config.yaml").write_text(f"env: blind_nav\nmethod: {method}\n")
    lines = [json.dumps({"step": step, "seed": seed, "policy": policy, "score": score,
                         "return": score, "length": 50.0})
             for step, seed, policy, score in scores]
    (folder / "scores.jsonl").write_text("\n".join(lines) + "\n")
    (folder / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))
    return folder


def _chunk(step, seed, env_rate, update_rate, updates):
    return {"step": step, "seed": seed, "perf/env_steps_per_s": env_rate,
            "perf/updates_per_s": update_rate, "counters/env_steps": step,
            "counters/updates": updates}


def test_scores_are_averaged_over_seeds_and_incomplete_steps_left_out(tmp_path):
    scaffolder = write_run(tmp_path / "a", "scaffolder", [
        (0, 0, "target", 0.2), (0, 1, "target", 0.4), (0, 0, "explore", 1.0),
        (0, 1, "explore", 0.0),
        (5000, 0, "target", 0.6), (5000, 1, "target", 1.0),
        (10000, 0, "target", 0.9)])          # seed 1 never reached 10k: not shown
    dreamer = write_run(tmp_path / "b", "dreamerv3", [
        (0, 0, "target", 0.3), (0, 1, "target", 0.3), (5000, 0, "target", 0.5),
        (5000, 1, "target", 0.5), (10000, 0, "target", 0.7), (10000, 1, "target", 0.5)])
    text = summarize.summarize([scaffolder, dreamer])
    assert "| env step | scaffolder | dreamerv3 |" in text
    assert "| scaffolder | blind_nav | - | 2 | - |" in text
    assert "| 0 | 0.300 ± 0.100 (n=2) | 0.300 ± 0.000 (n=2) |" in text
    assert "| 5,000 | 0.800 ± 0.200 (n=2) | 0.500 ± 0.000 (n=2) |" in text
    assert "| 10,000 | - | 0.600 ± 0.100 (n=2) |" in text
    explore = summarize.summarize([scaffolder], policy="explore")
    assert "| 0 | 0.500 ± 0.500 (n=2) |" in explore


def test_a_resumed_evaluation_of_the_same_step_keeps_the_last():
    records = [{"step": 0, "seed": 0, "policy": "target", "score": 0.1},
               {"step": 0, "seed": 0, "policy": "target", "score": 0.7}]
    assert summarize.scores_by_step(records, "target") == {0: {0: 0.7}}


def test_speed_is_the_median_over_chunks_of_the_first_seed(tmp_path):
    metrics = [_chunk(1000, 0, 100.0, 3.0, 31), _chunk(1000, 1, 100.0, 3.0, 31),
               _chunk(2000, 0, 300.0, 9.0, 62), _chunk(2000, 1, 300.0, 9.0, 62),
               _chunk(3000, 0, 200.0, 6.0, 93), _chunk(3000, 1, 200.0, 6.0, 93)]
    run = write_run(tmp_path / "a", "dreamerv3", [(0, 0, "target", 0.0)], metrics)
    speed = summarize.speed_summary(summarize.read_jsonl(run / "metrics.jsonl"))
    assert speed == {"env_steps": 3000, "updates": 93, "env_steps_per_s": 200.0,
                     "updates_per_s": 6.0}
    assert "| dreamerv3 | 3,000 | 93 | 200.0 | 6.0 |" in summarize.summarize([run])


def test_two_runs_of_one_method_keep_apart_and_a_missing_folder_exits_2(tmp_path, capsys):
    first = write_run(tmp_path / "seed_a", "dreamerv3", [(0, 0, "target", 0.0)])
    second = write_run(tmp_path / "seed_b", "dreamerv3", [(0, 0, "target", 1.0)])
    assert "| env step | dreamerv3 | dreamerv3 (seed_b) |" in summarize.summarize([first,
                                                                                  second])
    with pytest.raises(SystemExit) as exit_info:
        summarize.main([str(tmp_path / "missing")])
    assert exit_info.value.code == 2 and "missing" in capsys.readouterr().err


def test_three_seeds_give_the_standard_error_and_the_episode_count(tmp_path):
    run = write_run(tmp_path / "a", "dreamerv3", [
        (0, 0, "target", 0.0), (0, 1, "target", 0.3), (0, 2, "target", 0.9)])
    records = summarize.read_jsonl(run / "scores.jsonl")
    for record in records:
        record["episode_scores"] = [record["score"]] * 8
    (run / "scores.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (run / "config.yaml").write_text("env: car_flag\nmethod: dreamerv3\nsize: debug\n")
    text = summarize.summarize([run])
    # sample standard deviation of (0, 0.3, 0.9) is 0.458; over sqrt(3): 0.265 (the population
    # deviation would give 0.216)
    assert "| 0 | 0.400 ± 0.265 (n=3) |" in text
    assert "| dreamerv3 | car_flag | debug | 3 | 8 |" in text


def test_a_folder_of_runs_is_read_and_a_folder_without_runs_exits_2(tmp_path, capsys):
    write_run(tmp_path / "runs" / "a" if (tmp_path / "runs").mkdir() else tmp_path / "runs" / "a",
               "dreamerv3", [(0, 0, "target", 0.5)])
    assert "| 0 | 0.500 ± 0.000 (n=1) |" in summarize.summarize([tmp_path / "runs"])
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    with pytest.raises(SystemExit) as exit_info:
        summarize.main([str(tmp_path / "empty")])
    assert exit_info.value.code == 2 and "holds no run" in capsys.readouterr().err


def test_runs_are_found_at_any_depth_and_not_inside_a_run(tmp_path):
    # experiments/results/<task>/ holds runs one and two levels down, as car_flag's does
    (tmp_path / "gamma98" / "runs").mkdir(parents=True)
    (tmp_path / "runs").mkdir()
    deep = write_run(tmp_path / "gamma98" / "runs" / "scaffolder", "scaffolder",
                      [(0, 0, "target", 0.25)])
    shallow = write_run(tmp_path / "runs" / "scaffolder", "scaffolder",
                         [(0, 0, "target", 0.75)])
    (deep / "tb" / "seed_0").mkdir(parents=True)   # a run's own folders are not runs
    write_run(deep / "tb" / "seed_0" / "nested", "dreamerv3", [(0, 0, "target", 0.5)])
    assert summarize.find_runs([tmp_path]) == [deep, shallow]
    text = summarize.summarize([tmp_path])
    assert "0.250 ± 0.000" in text and "0.750 ± 0.000" in text and "dreamerv3" not in text

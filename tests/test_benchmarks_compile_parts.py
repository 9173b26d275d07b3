"""benchmarks/compile_parts.py: the instruction count, --lower_only, bad input (the records at
the debug size are checked in test_benchmarks_suite.py)."""

import json

import jax
import pytest

from benchmarks import compile_parts

HLO_TEXT = """HloModule jit_f, entry_computation_layout={(f32[3]{0})->f32[3]{0}}

%fused_computation (param_0: f32[3]) -> f32[3] {
  %param_0 = f32[3]{0} parameter(0)
  %constant.1 = f32[] constant(2)
  %broadcast.2 = f32[3]{0} broadcast(f32[] %constant.1), dimensions={}
  ROOT %multiply.3 = f32[3]{0} multiply(f32[3]{0} %param_0, f32[3]{0} %broadcast.2)
}

ENTRY %main.4 (Arg_0.1: f32[3]) -> f32[3] {
  %Arg_0.1 = f32[3]{0} parameter(0)
  ROOT %fusion = f32[3]{0} fusion(f32[3]{0} %Arg_0.1), kind=kLoop, calls=%fused_computation
}
"""


class _Text:
    def __init__(self, text):
        self.text = text

    def as_text(self):
        return self.text


def test_instruction_count_counts_every_instruction_line_and_nothing_else():
    # 4 in the fused computation + 2 in the entry; the module and computation headers,
    # braces and blank lines are not instructions
    assert compile_parts.hlo_instructions(_Text(HLO_TEXT)) == 6
    assert compile_parts.hlo_instructions(_Text("")) is None


def test_lower_only_lowers_each_part_and_compiles_none(tmp_path, monkeypatch):
    def no_compile(self, *args, **kwargs):
        raise AssertionError("--lower_only compiled a part")

    monkeypatch.setattr(jax.stages.Lowered, "compile", no_compile)
    argv = ["--env=blind_nav", "--method=dreamerv3", "--configs=debug", "--parts=act,prefill",
            "--lower_only", f"--out={tmp_path}"]
    assert compile_parts.main(argv) == 0
    (path,) = tmp_path.glob("*.jsonl")
    records = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["part"] for r in records] == ["act", "prefill"]
    for record in records:
        assert record["lower_s"] > 0
        assert record["compile_s"] is None and record["hlo_instructions"] is None


def test_phase_runs_alone(capsys):
    for argv in (["--parts=phase,chunk"], ["--parts=phase", "--lower_only"]):
        with pytest.raises(SystemExit):
            compile_parts.main(["--env=blind_nav", *argv])
        assert "--parts=phase runs alone" in capsys.readouterr().err


def test_an_unknown_part_is_refused_naming_the_valid_ones(capsys):
    with pytest.raises(SystemExit) as exit_info:
        compile_parts.main(["--env=blind_nav", "--parts=update,backward"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "backward" in err and "env_step" in err and "evaluate" in err

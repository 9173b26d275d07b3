"""experiments/ablations.py on hand-written run folders (nothing trains)."""

import json

import pytest

from experiments import ablations, compare
from tests.test_compare import write_run

SCORES = {
    "dreamerv3": {0: [0.0, 0.0, 0.0], 1000: [0.0, 0.1, 0.2]},
    "dreamerv3_privileged": {0: [0.0, 0.0, 0.0], 1000: [1.0, 1.1, 1.2]},
    "scaffolder": {0: [0.0, 0.0, 0.0], 1000: [0.5, 0.6, 9.0]},
}


def _runs(tmp_path):
    return [f"{name}={write_run(tmp_path / 'somewhere' / name, name, scores)}"
            for name, scores in SCORES.items()]


def test_labels_seeds_normalisation_and_reference_test(tmp_path):
    out = tmp_path / "out"
    bc = write_run(tmp_path / "bc" / "runs" / "dreamerv3_bc", "dreamerv3_bc",
                    {0: [0.0] * 3, 1000: [0.3, 0.4, 0.5]})
    code = ablations.main(["--env=blind_nav", f"--out={out}", "--seeds=0,1", *_runs(tmp_path),
                           f"bc_0.1={bc}", f"missing={tmp_path / 'nothing'}"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    methods = summary["methods"]
    assert list(methods) == ["dreamerv3", "dreamerv3_privileged", "scaffolder", "bc_0.1"]
    assert summary["missing"] == ["missing"]
    # seed 2 (scaffolder's 9.0) is cut by --seeds
    assert methods["scaffolder"]["per_seed"] == {"0": 0.5, "1": 0.6}
    assert methods["scaffolder"]["median"] == pytest.approx(0.55)
    # (0.35 - 0.05) / (1.05 - 0.05)
    assert methods["bc_0.1"]["normalised_median"] == pytest.approx(0.3)
    assert methods["bc_0.1"]["p_vs_reference"] == pytest.approx(
        compare.permutation_p_value([0.3, 0.4], [0.5, 0.6]))
    assert methods["scaffolder"]["p_vs_reference"] is None
    table = (out / "summary.md").read_text()
    assert "| bc_0.1 | 0,1 | 1,000 |" in table and "Not run yet (no scores): missing." in table
    assert (out / "ablations.png").stat().st_size > 0 and (out / "curves.png").exists()


def test_a_seed_a_run_lacks_is_an_error(tmp_path):
    with pytest.raises(SystemExit, match="has no seeds \\[7\\]"):
        ablations.main(["--env=blind_nav", f"--out={tmp_path / 'out'}", "--seeds=0,7",
                        *_runs(tmp_path)])

"""benchmarks/update_flops.py: bad input (its records are checked in test_benchmarks_suite.py)."""

import pytest

from benchmarks import update_flops


def test_bad_method_exits_with_the_choices(capsys):
    with pytest.raises(SystemExit) as exit_info:
        update_flops.main(["--env=blind_nav", "--method=nope", "--configs=debug"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'nope'" in capsys.readouterr().err

"""The console scripts of an installed package: ``scaffolder-run``, ``scaffolder-compare``, ...

Each is one command-line program of this package, run as ``python -m <package>.<program>``
runs it: the same flags and exit codes, and for the commands that train or score
(``run``, ``evaluate``, ``td_lambda``) a Ctrl-C while their imports load exits quietly
(``quiet_interrupt`` is installed before the program's module is imported). The working
directory is searched, after the installed packages, for the modules that
``--import_module`` names, as it is under ``python -m``.
"""

from __future__ import annotations

import importlib
import os
import sys

from . import quiet_interrupt

# console script -> (program module of this package, whether Ctrl-C before training is quiet)
PROGRAMS = {
    "scaffolder-run": ("run", True),
    "scaffolder-compare": ("compare", False),
    "scaffolder-evaluate": ("evaluate", True),
    "scaffolder-summarize": ("summarize", False),
    "scaffolder-td-lambda": ("td_lambda", True),
    "scaffolder-monkey-controller": ("monkey_controller", False),
    "scaffolder-ablations": ("ablations", False),
    "scaffolder-blind-nav-bounds": ("blind_nav_bounds", False),
}


def launch(program: str, quiet: bool) -> int:
    """Run ``program``'s ``main`` on ``sys.argv[1:]``; its exit code (0 where it returns none,
    as ``evaluate``'s result does)."""
    if quiet:
        quiet_interrupt.install()
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    module = importlib.import_module(f"{__package__}.{program}")
    code = module.main()
    return code if isinstance(code, int) else 0


def run() -> int:
    return launch(*PROGRAMS["scaffolder-run"])


def compare() -> int:
    return launch(*PROGRAMS["scaffolder-compare"])


def evaluate() -> int:
    return launch(*PROGRAMS["scaffolder-evaluate"])


def summarize() -> int:
    return launch(*PROGRAMS["scaffolder-summarize"])


def td_lambda() -> int:
    return launch(*PROGRAMS["scaffolder-td-lambda"])


def monkey_controller() -> int:
    return launch(*PROGRAMS["scaffolder-monkey-controller"])


def ablations() -> int:
    return launch(*PROGRAMS["scaffolder-ablations"])


def blind_nav_bounds() -> int:
    return launch(*PROGRAMS["scaffolder-blind-nav-bounds"])

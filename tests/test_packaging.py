"""What an install of the package holds, and how its command-line programs are reached.

The wheel has two top-level packages, ``scaffolder_jax`` and ``envs_mjx``: the ``experiments/``
folder is shipped as ``scaffolder_jax.experiments`` (pyproject's ``package-dir``), so an install
never shadows a user's own ``experiments`` package, and the programs are console scripts
(``scaffolder-run``, ...). In a checkout the same files are the top-level ``experiments``
(``python -m experiments.run``), which works because they reach each other by relative imports
and build module names from ``__package__``. ``benchmarks/`` and the recorded runs are not in
the wheel.

The static checks are pure Python. The wheel test builds the wheel offline from a copy of the
checkout's files (``pip wheel --no-build-isolation``, setuptools from the dev extra) and imports
every console script's function from the unpacked wheel alone, in an isolated interpreter
(about 15 s).
"""

from __future__ import annotations

import ast
import configparser
import importlib.util
import json
import pathlib
import re
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
SCRIPTS = PYPROJECT["project"]["scripts"]
PROGRAMS_PACKAGE = "scaffolder_jax.experiments"
TOP_LEVEL = {"scaffolder_jax", "envs_mjx"}


def program_files() -> list[pathlib.Path]:
    return sorted((ROOT / "experiments").glob("*.py"))


def docstring_nodes(tree: ast.Module) -> set[int]:
    kinds = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)
    return {id(node.body[0].value) for node in ast.walk(tree)
            if isinstance(node, kinds) and node.body and isinstance(node.body[0], ast.Expr)
            and isinstance(node.body[0].value, ast.Constant)}


def absolute_self_references(source: str, where: str) -> list[str]:
    """Imports of ``experiments`` / ``experiments.x`` by absolute name, and module names or
    ``-m`` commands spelled ``experiments.x`` in code (docstrings may show the checkout's
    commands): installed as ``scaffolder_jax.experiments``, such a name would reach a user's
    own top-level ``experiments`` instead of this package."""
    tree = ast.parse(source, where)
    docs = docstring_nodes(tree)
    found = []
    for node in ast.walk(tree):
        names = ([alias.name for alias in node.names] if isinstance(node, ast.Import) else
                 [node.module] if isinstance(node, ast.ImportFrom) and node.module
                 and not node.level else [])
        found += [f"{where}:{node.lineno} import {name}" for name in names
                  if name == "experiments" or name.startswith("experiments.")]
        if (isinstance(node, ast.Constant) and isinstance(node.value, str)
                and id(node) not in docs and re.search(r"\bexperiments\.[a-z_]", node.value)):
            found.append(f"{where}:{node.lineno} {node.value!r}")
    return found


# --------------------------------------------------------------------------------------------
# Static checks: the programs' sources and pyproject.toml
# --------------------------------------------------------------------------------------------


def test_no_program_reaches_a_sibling_by_the_absolute_experiments_name():
    found = [hit for path in program_files()
             for hit in absolute_self_references(path.read_text(), f"experiments/{path.name}")]
    assert not found, ("use relative imports and f'{__package__}.x' module names inside "
                       "experiments/: " + ", ".join(found))


def test_the_self_reference_check_sees_each_form():
    sample = ('"""python -m experiments.run in a docstring is fine."""\n'
              "from experiments import settings\nimport experiments.run\n"
              "from experiments.settings import UsageError\nfrom . import run\n"
              "from .settings import UsageError\n"
              'command = [sys.executable, "-m", "experiments.run"]\n'
              'module = f"{__package__}.run"\nimport experimental\n')
    hits = absolute_self_references(sample, "sample.py")
    assert [hit.split(" ", 1)[1] for hit in hits] == [
        "import experiments", "import experiments.run", "import experiments.settings",
        "'experiments.run'"]


def test_the_package_list_names_every_package_folder_and_nothing_else():
    """``packages`` is an explicit list (the mapped ``scaffolder_jax.experiments`` cannot be
    discovered): a new package folder must be added to it."""
    expected = {".".join(init.parent.relative_to(ROOT).parts)
                for top in TOP_LEVEL for init in (ROOT / top).rglob("__init__.py")}
    assert (ROOT / "experiments" / "__init__.py").is_file()
    assert not [p for p in (ROOT / "experiments").rglob("__init__.py")
                if p.parent != ROOT / "experiments"], "experiments/ has subpackages to list"
    assert set(SETUPTOOLS["packages"]) == expected | {PROGRAMS_PACKAGE}
    assert SETUPTOOLS["package-dir"] == {PROGRAMS_PACKAGE: "experiments"}
    assert {name.split(".")[0] for name in SETUPTOOLS["packages"]} == TOP_LEVEL


def defines_main(path: pathlib.Path) -> bool:
    return any(isinstance(node, ast.FunctionDef) and node.name == "main"
               for node in ast.parse(path.read_text()).body)


def quiet_before_imports(path: pathlib.Path) -> bool:
    """Whether the module's first statements install ``quiet_interrupt`` under ``__main__``."""
    for node in ast.parse(path.read_text()).body[:4]:
        if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
            return "quiet_interrupt.install()" in ast.unparse(node)
    return False


def test_every_program_with_a_main_is_a_console_script():
    from experiments import scripts

    with_main = {path.stem for path in program_files() if defines_main(path)}
    assert {module for module, _ in scripts.PROGRAMS.values()} == with_main
    assert set(SCRIPTS) == set(scripts.PROGRAMS)
    for script, (module, quiet) in scripts.PROGRAMS.items():
        assert script == "scaffolder-" + module.replace("_", "-")
        assert SCRIPTS[script] == f"{PROGRAMS_PACKAGE}.scripts:{module}"
        assert callable(getattr(scripts, module))
        # the console script does what python -m does before the program's imports
        assert quiet == quiet_before_imports(ROOT / "experiments" / f"{module}.py"), module


@pytest.mark.parametrize("returned, code", [(0, 0), (2, 2), (130, 130), (None, 0),
                                            ({"results": {}}, 0)])
def test_a_console_script_exits_with_the_programs_code(monkeypatch, returned, code):
    """A program's integer result is the exit code; anything else (``evaluate`` returns its
    scores) exits 0."""
    from experiments import scripts, summarize

    installed = []
    monkeypatch.setattr(scripts.quiet_interrupt, "install", lambda: installed.append(True))
    monkeypatch.setattr(summarize, "main", lambda: returned)
    monkeypatch.setattr(sys, "path", list(sys.path))
    assert scripts.launch("summarize", quiet=True) == code
    assert installed == [True]


def test_a_console_script_finds_the_working_directorys_modules(monkeypatch, tmp_path):
    """``--import_module=my_tasks`` reaches ./my_tasks.py, as under ``python -m``; the
    working directory comes after the installed packages."""
    from experiments import scripts, summarize

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.setattr(summarize, "main", lambda: 0)
    before = list(sys.path)
    scripts.launch("summarize", quiet=False)
    assert sys.path == [*before, str(pathlib.Path.cwd())]


# --------------------------------------------------------------------------------------------
# The built wheel
# --------------------------------------------------------------------------------------------

# Run in the unpacked wheel's interpreter: sys.path is the stdlib, the unpacked wheel, a user's
# project folder and the dependencies' site-packages, nothing else (no .pth files are read, so
# no editable install of a checkout is seen).
PROBE = r"""
import contextlib, importlib, io, json, runpy, sys
unpacked, user, *site = sys.argv[1:]
sys.path[:0] = [unpacked, user]
sys.path += site
report = {}
import scaffolder_jax, envs_mjx, experiments
report["files"] = [scaffolder_jax.__file__, envs_mjx.__file__]
report["version"] = scaffolder_jax.__version__
report["user_experiments"] = experiments.__file__
report["benchmarks"] = importlib.util.find_spec("benchmarks") is not None
scripts = {}
for name, target in json.loads(sys.stdin.read()).items():
    module_name, function = target.split(":")
    module = importlib.import_module(module_name)
    scripts[name] = [module.__file__, callable(getattr(module, function, None))]
report["scripts"] = scripts
from scaffolder_jax.experiments import compare, experiment
from scaffolder_jax.experiments import scripts as programs
report["child"] = compare.child_command("blind_nav", "scaffolder", "0", "x", None, [])[1:3]
report["prog"] = experiment.PROG
out = io.StringIO()
for how in ("python -m", "console script"):
    sys.argv = ["scaffolder-run", "--help"]
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        if how == "python -m":
            runpy.run_module("scaffolder_jax.experiments.run", run_name="__main__")
        else:
            programs.run()
report["help"] = out.getvalue()
print(json.dumps(report))
"""


def checkout_files() -> list[str]:
    """The checkout's files as git sees them: tracked ones and new ones it does not ignore."""
    try:
        listing = subprocess.run(["git", "ls-files", "-z", "--cached", "--others",
                                  "--exclude-standard"], cwd=ROOT, capture_output=True,
                                 check=True).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        pytest.skip(f"the checkout's files need git: {error}")
    return [name for name in listing.decode().split("\0") if name and (ROOT / name).is_file()]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> pathlib.Path:
    if importlib.util.find_spec("setuptools") is None:
        pytest.skip("building the wheel offline needs setuptools in this environment "
                    "(the dev extra installs it)")
    base = tmp_path_factory.mktemp("packaging")
    source = base / "source"   # a copy: no build/ or .egg-info left in the checkout, no stale
    for name in checkout_files():   # build/lib of an older build in the wheel
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, source / name)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                            "--no-build-isolation", "--no-index", "-q", "-w", str(base / "dist"),
                            str(source)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stdout[-3000:] + built.stderr[-3000:]
    (path,) = (base / "dist").glob("*.whl")
    return path


def test_the_wheel_holds_the_two_packages_and_no_repository_files(wheel):
    version = PYPROJECT["project"]["version"]
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        top_level = archive.read(f"scaffolder_jax-{version}.dist-info/top_level.txt").decode()
        metadata = archive.read(f"scaffolder_jax-{version}.dist-info/METADATA").decode()
    assert {name.split("/")[0] for name in names} == TOP_LEVEL | {
        f"scaffolder_jax-{version}.dist-info"}
    assert set(top_level.split()) == TOP_LEVEL
    assert f"\nVersion: {version}\n" in metadata
    assert "scaffolder_jax/experiments/run.py" in names
    sources = {f"scaffolder_jax/experiments/{p.name}" for p in program_files()} | {
        p.relative_to(ROOT).as_posix() for top in TOP_LEVEL for p in (ROOT / top).rglob("*.py")}
    assert not sources - set(names), f"missing from the wheel: {sorted(sources - set(names))}"
    assert "envs_mjx/tasks/noisy_monkey_reference.npy" in names
    assert "envs_mjx/data/robopianist/left_hand.xml" in names
    assert not [n for n in names if "/results/" in n], "recorded runs are not package data"
    assert not [n for n in names if n.startswith("scaffolder_jax/experiments/")
                and not n.endswith(".py")], "only the programs' sources under experiments/"


def test_the_wheels_console_scripts_reach_its_own_programs(wheel, tmp_path):
    with zipfile.ZipFile(wheel) as archive:
        entry_points = configparser.ConfigParser()
        entry_points.read_string(archive.read(next(
            n for n in archive.namelist() if n.endswith(".dist-info/entry_points.txt"))).decode())
        archive.extractall(tmp_path / "unpacked")
    scripts = dict(entry_points["console_scripts"])
    assert scripts == SCRIPTS
    # a user's project folder with its own experiments package, which the install must not hide
    (tmp_path / "user" / "experiments").mkdir(parents=True)
    (tmp_path / "user" / "experiments" / "__init__.py").write_text("")
    paths = sysconfig.get_paths()
    site = sorted({paths["purelib"], paths["platlib"]})
    probe = subprocess.run([sys.executable, "-I", "-S", "-c", PROBE, str(tmp_path / "unpacked"),
                            str(tmp_path / "user"), *site], input=json.dumps(scripts),
                           capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert probe.returncode == 0, probe.stderr[-3000:]
    report = json.loads(probe.stdout.splitlines()[-1])
    unpacked = str(tmp_path / "unpacked")
    assert all(path.startswith(unpacked) for path in report["files"]), report["files"]
    assert report["version"] == PYPROJECT["project"]["version"]
    assert report["user_experiments"] == str(tmp_path / "user" / "experiments" / "__init__.py")
    assert not report["benchmarks"]
    for name, (path, is_callable) in report["scripts"].items():
        assert path.startswith(unpacked) and is_callable, (name, path)
    assert report["child"] == ["-m", "scaffolder_jax.experiments.run"]
    assert report["prog"] == "python -m scaffolder_jax.experiments.run"
    assert report["help"].count("usage: python -m scaffolder_jax.experiments.run") == 2

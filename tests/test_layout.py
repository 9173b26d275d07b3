"""The layout's two rules: modules reach each other through public names only, and no file of
the learning system grows past what one reader can hold."""

import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("scaffolder_jax", "envs_mjx", "experiments", "benchmarks", "tests")
MAX_LINES = 500


def python_files(*packages: str) -> list[pathlib.Path]:
    return sorted(p for package in packages for p in (ROOT / package).rglob("*.py"))


def is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def imported_module(node: ast.ImportFrom, where: str) -> str:
    """The absolute name of ``from M import ...`` in the file ``where`` (a path from the root):
    ``from . import settings`` in ``experiments/run.py`` is ``experiments``."""
    if not node.level:
        return node.module or ""
    package = pathlib.PurePosixPath(where).parent.parts
    package = package[:len(package) - (node.level - 1)]
    return ".".join([*package, *([node.module] if node.module else [])])


def project_module_aliases(tree: ast.Module, where: str = "") -> set[str]:
    """Names bound to a module of this project (``import a.b as c``, ``from a import b``,
    ``from . import b``)."""
    aliases = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in PACKAGES:
                    aliases.add(alias.asname or alias.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom) and (module := imported_module(node, where)):
            if module.split(".")[0] in PACKAGES:
                for alias in node.names:
                    if (ROOT / module.replace(".", "/") / f"{alias.name}.py").exists():
                        aliases.add(alias.asname or alias.name)
    return aliases


def private_reaches(source: str, where: str) -> list[str]:
    """``from m import _x`` and ``m._x`` for a project module ``m``, as ``file:line name``."""
    tree = ast.parse(source, where)
    modules = project_module_aliases(tree, where)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            found += [f"{where}:{node.lineno} {alias.name}" for alias in node.names
                      if is_private(alias.name)]
        elif (isinstance(node, ast.Attribute) and is_private(node.attr)
              and isinstance(node.value, ast.Name) and node.value.id in modules):
            found.append(f"{where}:{node.lineno} {node.value.id}.{node.attr}")
    return found


def test_no_module_reaches_another_modules_private_names():
    found = [hit for path in python_files(*PACKAGES)
             for hit in private_reaches(path.read_text(), str(path.relative_to(ROOT)))]
    assert not found, "private names used outside their module: " + ", ".join(found)


def test_no_file_of_the_learning_system_exceeds_500_lines():
    long = {str(p.relative_to(ROOT)): n for p in python_files("scaffolder_jax")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"files over {MAX_LINES} lines (split them by concern): {long}"


def test_the_private_name_check_sees_both_forms():
    sample = ("from scaffolder_jax.runtime import chunk\nfrom scaffolder_jax.nets import _hidden\n"
              "chunk._iteration\nchunk.__doc__\nlocal._allowed\n")
    hits = private_reaches(sample, "sample.py")
    assert [h.split(" ")[1] for h in hits] == ["_hidden", "chunk._iteration"]
    relative = "from . import settings\nfrom .run import main\nsettings._hidden\nmain._local\n"
    hits = private_reaches(relative, "experiments/sample.py")
    assert [h.split(" ")[1] for h in hits] == ["settings._hidden"]


def test_the_benchmarks_build_experiments_without_the_run_command():
    """The benchmarks start from ``experiments.experiment``, never from the CLI module."""
    found = []
    for path in python_files("benchmarks"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [f"{node.module}.{a.name}" for a in node.names]
                     if isinstance(node, ast.ImportFrom) and node.module else [])
            found += [f"{path.name}:{node.lineno}" for n in names
                      if n == "experiments.run" or n.startswith("experiments.run.")]
    assert not found, f"benchmarks importing experiments.run: {found}"


def imported_packages(source: str) -> set[str]:
    """The top-level packages a file imports, at module level or inside functions;
    ``scaffolder_jax.experiments`` (the installed name of ``experiments/``) counts as
    ``experiments``."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        names = ([alias.name for alias in node.names] if isinstance(node, ast.Import) else
                 [node.module] if isinstance(node, ast.ImportFrom) and node.module
                 and not node.level else [])
        if isinstance(node, ast.ImportFrom) and node.module == "scaffolder_jax":
            names += [f"scaffolder_jax.{alias.name}" for alias in node.names]
        found.update("experiments" if re.match(r"scaffolder_jax\.experiments\b", name)
                     else name.split(".")[0] for name in names)
    return found


def test_the_layer_check_sees_the_installed_name_of_the_experiments():
    for line in ("import experiments.run", "from experiments import settings",
                 "from scaffolder_jax.experiments import settings",
                 "import scaffolder_jax.experiments.run", "from scaffolder_jax import experiments"):
        assert "experiments" in imported_packages(line), line
    assert imported_packages("from scaffolder_jax import nets\nimport experimental") == {
        "scaffolder_jax", "experimental"}


def test_the_envs_are_the_lowest_layer():
    """envs_mjx imports neither the learners nor the experiments (a registered task's training
    settings pass through it untouched), and the learners never import the experiments."""
    rules = {"envs_mjx": {"scaffolder_jax", "experiments", "benchmarks"},
             "scaffolder_jax": {"experiments", "benchmarks"}}
    found = [f"{path.relative_to(ROOT)} imports {', '.join(sorted(hit))}"
             for package, above in rules.items() for path in python_files(package)
             if (hit := imported_packages(path.read_text()) & above)]
    assert not found, found

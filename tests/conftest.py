"""Shared test setup: CPU only, float32, a persistent compilation cache inside the checkout."""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# CPU tests are compile-bound: LLVM's backend optimisation roughly doubles compile time for no
# change in results, so it is turned down (subprocesses that set their own XLA_FLAGS keep theirs).
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               " --xla_backend_optimization_level=0").strip()
_ROOT = pathlib.Path(__file__).resolve().parent.parent
# The tests' subprocesses run `python -m experiments.run` and the like, which the checkout's
# root provides (an install has no top-level `experiments`): on their path wherever pytest runs.
os.environ["PYTHONPATH"] = os.pathsep.join(
    [str(_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
_CACHE = _ROOT / ".jax_cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _module_fixture_group(item) -> str | None:
    """The xdist group of a test that uses a module-scoped fixture of its own module: the
    module, plus the fixture's parameter where it has one. README runs pytest with
    ``--dist loadgroup``, which sends each group to one worker, so such a fixture (many take
    minutes: a compiled env or agent, a training subprocess) is built once, not once on each
    worker that gets one of its tests. Tests that share no fixture stay ungrouped and are
    spread one by one."""
    module = item.nodeid.split("::")[0]
    params = item.callspec.params if hasattr(item, "callspec") else {}
    shared = [name for name in item.fixturenames
              if (definitions := item._fixtureinfo.name2fixturedefs.get(name))
              and definitions[-1].scope == "module" and definitions[-1].baseid == module]
    if not shared:
        return None
    return ":".join([module, *sorted(f"{name}={params[name]}" for name in shared
                                     if name in params)])


@pytest.hookimpl(tryfirst=True)  # before xdist's hook, which reads the groups
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            group = _module_fixture_group(item)
            if group is not None:
                item.add_marker(pytest.mark.xdist_group(group))

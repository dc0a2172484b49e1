"""The package's layering: imports form a DAG that points one way (app -> agents -> envs -> control -> sim).

Every `import` and `from ... import` in `sea_jax/` is read with `ast`, function-level ones included,
so a circle hidden behind a lazy import fails here too.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent / "sea_jax"
LAYERS = {"sim": 0, "control": 1, "envs": 2, "agents": 3, "app": 4}
"""Rank of each subpackage: a module may import only from subpackages of lower or equal rank."""


def _module_name(path: pathlib.Path) -> str:
  parts = path.relative_to(ROOT.parent).with_suffix("").parts
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, pathlib.Path]:
  return {_module_name(p): p for p in ROOT.rglob("*.py")}


def _imports(path: pathlib.Path, modules: dict[str, pathlib.Path]) -> set[str]:
  """The sea_jax modules that `path` imports (a `from pkg import name` that names a module
  counts as that module)."""
  found = set()
  for node in ast.walk(ast.parse(path.read_text(), str(path))):
    if isinstance(node, ast.Import):
      names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
      names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
               for a in node.names]
    else:
      continue
    for name in names:
      if name == "sea_jax" or name.startswith("sea_jax."):
        while name not in modules and "." in name:
          name = name.rsplit(".", 1)[0]
        found.add(name)
  return found


def _graph() -> dict[str, set[str]]:
  modules = _modules()
  return {m: _imports(p, modules) - {m} for m, p in modules.items()}


def _layer(module: str):
  parts = module.split(".")
  return LAYERS.get(parts[1]) if len(parts) > 1 else None


def _find_cycle(graph: dict[str, set[str]]):
  """A list of modules forming a cycle, or None (depth-first search)."""
  state: dict[str, int] = {}
  stack: list[str] = []

  def visit(m):
    state[m] = 1
    stack.append(m)
    for n in sorted(graph.get(m, ())):
      if state.get(n) == 1:
        return stack[stack.index(n):] + [n]
      if n not in state:
        cycle = visit(n)
        if cycle:
          return cycle
    stack.pop()
    state[m] = 2
    return None

  for m in sorted(graph):
    if m not in state:
      cycle = visit(m)
      if cycle:
        return cycle
  return None


def test_every_module_is_in_a_layer():
  # Besides the top-level package (a lazy index of the subpackages) every module lives in a layer.
  strays = [m for m in _modules() if m != "sea_jax" and _layer(m) is None]
  assert not strays, f"modules outside the layers {sorted(LAYERS)}: {strays}"


def test_no_upward_imports():
  bad = [(m, n) for m, deps in _graph().items() for n in deps
         if _layer(m) is not None and (_layer(n) is None or _layer(n) > _layer(m))]
  assert not bad, "upward imports (importer -> imported): " + ", ".join(f"{a} -> {b}" for a, b in bad)


def test_no_import_cycles():
  cycle = _find_cycle(_graph())
  assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_checks_catch_what_they_name():
  # The checkers themselves, on made-up graphs: a cycle and an upward edge are found.
  assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
  assert _find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None
  assert _layer("sea_jax.sim.model") < _layer("sea_jax.envs.env") < _layer("sea_jax.app.cli")


def test_function_level_imports_are_seen(tmp_path):
  src = tmp_path / "m.py"
  src.write_text("def f():\n  from sea_jax.app import cli\n  import sea_jax.envs.env\n")
  modules = {"sea_jax.app.cli": None, "sea_jax.envs.env": None, "sea_jax.app": None}
  assert _imports(src, modules) == {"sea_jax.app.cli", "sea_jax.envs.env"}


@pytest.mark.parametrize("package", ["sim", "control", "envs", "agents", "app"])
def test_importing_a_layer_has_no_side_effects(package):
  # No GL backend, umask or XLA flag is set by importing a layer (they are set when needed).
  import os
  import subprocess
  import sys
  code = (f"import os; before = dict(os.environ); import sea_jax.{package}; "
          "changed = sorted(k for k in set(os.environ) | set(before) "
          "if os.environ.get(k) != before.get(k)); print(changed)")
  env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
  env.pop("DISPLAY", None)
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       check=True).stdout.strip().splitlines()[-1]
  assert out == "[]", f"importing sea_jax.{package} changed the environment: {out}"


def test_importing_the_cli_loads_nothing_heavy_and_sets_nothing():
  # `sea_jax.app.cli.main` sets TF_CPP_MIN_LOG_LEVEL before JAX loads; importing the module must
  # neither load JAX or MuJoCo nor set it (a fresh shell: the variable unset).
  import os
  import subprocess
  import sys
  code = ("import os, sys; before = dict(os.environ); import sea_jax.app.cli; "
          "changed = sorted(k for k in set(os.environ) | set(before) "
          "if os.environ.get(k) != before.get(k)); "
          "print(changed, [m for m in ('jax', 'mujoco') if m in sys.modules])")
  env = {k: v for k, v in os.environ.items() if k not in ("TF_CPP_MIN_LOG_LEVEL", "MUJOCO_GL")}
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       check=True).stdout.strip().splitlines()[-1]
  assert out == "[] []", f"importing sea_jax.app.cli: {out}"

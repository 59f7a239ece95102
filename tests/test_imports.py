"""No import cycle among the modules of adaptive_q/ and experiments/: the graph is read from the
source with ast (every import statement, those inside functions too), nothing is imported.

`python tests/test_imports.py` prints the graph, a line per module with the modules it imports,
and then each cycle (none: "no import cycle").
"""
import ast
import os
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("adaptive_q", "experiments")


def module_files(root: str = REPO) -> dict[str, str]:
  """{dotted module name: file} of every .py file under PACKAGES (a package is its __init__)."""
  out = {}
  for package in PACKAGES:
    for folder, _, files in os.walk(os.path.join(root, package)):
      for f in sorted(files):
        if f.endswith(".py"):
          parts = os.path.relpath(os.path.join(folder, f[:-3]), root).split(os.sep)
          out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = os.path.join(folder, f)
  return out


def imported(name: str, path: str, modules: dict) -> set[str]:
  """The modules of `modules` that module `name` (file `path`) imports: `import a.b` and
  `from a import b` name a.b when it is a module, else a (relative imports resolved)."""
  package = name if path.endswith("__init__.py") else name.rpartition(".")[0]
  out = set()
  with open(path) as f:
    tree = ast.parse(f.read(), path)
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      targets = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:
        base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1]
                        + ([base] if base else []))
      targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                 for a in node.names]
    else:
      continue
    out.update(t for t in targets if t in modules and t != name)
  return out


def import_graph(root: str = REPO) -> dict[str, set[str]]:
  """{module: the modules it imports} over PACKAGES."""
  modules = module_files(root)
  return {name: imported(name, path, modules) for name, path in sorted(modules.items())}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
  """The strongly connected components of more than one module (Tarjan), each sorted."""
  index, low, stack, on_stack, out = {}, {}, [], set(), []

  def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on_stack.add(v)
    for w in sorted(graph[v]):
      if w not in index:
        visit(w)
        low[v] = min(low[v], low[w])
      elif w in on_stack:
        low[v] = min(low[v], index[w])
    if low[v] == index[v]:
      component = []
      while not component or component[-1] != v:
        component.append(stack.pop())
        on_stack.discard(component[-1])
      if len(component) > 1:
        out.append(sorted(component))

  for v in sorted(graph):
    if v not in index:
      visit(v)
  return out


def test_cycles_finds_a_two_module_circle_and_a_three_module_one():
  graph = {"a": {"b"}, "b": {"a", "c"}, "c": set(), "d": {"e"}, "e": {"f"}, "f": {"d", "c"}}
  assert sorted(cycles(graph)) == [["a", "b"], ["d", "e", "f"]]
  assert cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_imported_resolves_modules_names_and_relative_imports(tmp_path):
  (tmp_path / "adaptive_q" / "envs").mkdir(parents=True)
  (tmp_path / "experiments").mkdir()
  files = {"adaptive_q/__init__.py": "from adaptive_q.config import X\n",
           "adaptive_q/config.py": "def f():\n  from adaptive_q import envs\n",
           "adaptive_q/envs/__init__.py": "from . import pool\nfrom .pool import P\n",
           "adaptive_q/envs/pool.py": "from ..config import f\nimport adaptive_q.envs\n",
           "experiments/run.py": "from adaptive_q import make_config\nimport numpy\n"}
  for rel, text in files.items():
    (tmp_path / rel).write_text(text)
  assert import_graph(str(tmp_path)) == {
      "adaptive_q": {"adaptive_q.config"}, "adaptive_q.config": {"adaptive_q.envs"},
      "adaptive_q.envs": {"adaptive_q.envs.pool"},
      "adaptive_q.envs.pool": {"adaptive_q.config", "adaptive_q.envs"},
      "experiments.run": {"adaptive_q"}}
  assert cycles(import_graph(str(tmp_path))) == [  # config -> envs -> pool -> config
      ["adaptive_q.config", "adaptive_q.envs", "adaptive_q.envs.pool"]]


def test_no_import_cycle_among_adaptive_q_and_experiments_modules():
  graph = import_graph()
  assert "adaptive_q.envs.pool" in graph and "experiments.campaign.cli" in graph
  assert cycles(graph) == []


if __name__ == "__main__":
  graph = import_graph(sys.argv[1] if len(sys.argv) > 1 else REPO)
  for module, targets in graph.items():
    print(f"{module}: {', '.join(sorted(targets))}")
  found = cycles(graph)
  print("\n".join("cycle: " + " <-> ".join(c) for c in found) or "no import cycle")

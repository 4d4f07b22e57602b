"""The project's import graph, read from the source (ast, every import statement, those inside
functions too): no cycle among its modules, and no import from a lower layer to a higher one."""
import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("envs", "metadt_jax", "experiments")
# Lowest first; a module may import its own layer and those below. A module's layer is that of
# the longest prefix naming it.
LAYERS = (
    ("envs",),
    ("metadt_jax.core",),
    ("metadt_jax.configs", "metadt_jax.cache"),
    ("metadt_jax.collect", "metadt_jax.models", "metadt_jax.data"),
    ("metadt_jax.algos.common",),
    ("metadt_jax.algos",),                   # the families, and the package importing them
    ("metadt_jax.pipeline", "metadt_jax"),   # one run; the package's public API
    ("experiments",),
)


def _modules() -> dict:
    """module name -> source path of every .py file of the project's packages."""
    found = {}
    for package in PACKAGES:
        for directory, _, files in os.walk(os.path.join(ROOT, package)):
            for name in files:
                if name.endswith(".py"):
                    path = os.path.join(directory, name)
                    parts = os.path.relpath(path, ROOT)[:-3].split(os.sep)
                    if parts[-1] == "__init__":
                        parts = parts[:-1]
                    found[".".join(parts)] = path
    return found


def _imports(module: str, path: str, modules: dict) -> set:
    """The project modules that `module` imports. `from package import submodule` is an
    edge to the submodule alone; any other name imported from a module is an edge to it."""
    package = module if path.endswith("__init__.py") else module.rpartition(".")[0]
    edges = set()
    for node in ast.walk(ast.parse(open(path).read(), path)):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names = []
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                names.append(sub if sub in modules else base)
        else:
            continue
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name and name != module:
                edges.add(name)
    return edges


def _layer(module: str) -> int:
    best = max((len(prefix), i) for i, layer in enumerate(LAYERS) for prefix in layer
               if module == prefix or module.startswith(prefix + "."))
    return best[1]


def test_no_import_goes_up_a_layer():
    modules = _modules()
    upward = [f"{a} (layer {_layer(a)}) imports {b} (layer {_layer(b)})"
              for a, path in sorted(modules.items())
              for b in sorted(_imports(a, path, modules)) if _layer(b) > _layer(a)]
    assert not upward, "\n".join(upward)


def test_the_import_graph_has_no_cycle():
    modules = _modules()
    graph = {a: _imports(a, path, modules) for a, path in modules.items()}
    state, stack = {}, []

    def visit(node):   # depth-first; a node met again while on the stack closes a cycle
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycle = stack[stack.index(nxt):] + [nxt]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node)


def test_the_graph_reader_sees_imports_inside_functions_and_package_imports(tmp_path):
    """The reader on hand-made sources: a function-level import and `from pkg import sub`."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("from pkg import sub\n")
    (tmp_path / "pkg" / "sub.py").write_text("def f():\n    from pkg.low import x\n")
    (tmp_path / "pkg" / "low.py").write_text("x = 1\n")
    modules = {"pkg": str(tmp_path / "pkg" / "__init__.py"),
               "pkg.sub": str(tmp_path / "pkg" / "sub.py"),
               "pkg.low": str(tmp_path / "pkg" / "low.py")}
    assert _imports("pkg", modules["pkg"], modules) == {"pkg.sub"}
    assert _imports("pkg.sub", modules["pkg.sub"], modules) == {"pkg.low"}

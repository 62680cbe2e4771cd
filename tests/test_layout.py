"""The package layout: no import cycle among the modules' top-level imports, no global JAX flip at import."""
import ast
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("bpmjax", "calibrate")


def modules():
    out = {}
    for pkg in PACKAGES:
        for folder, _, files in os.walk(os.path.join(ROOT, pkg)):
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(folder, f)
                    name = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                    out[name.removesuffix(".__init__")] = path
    return out


def top_level_imports(name, path, known):
    """Project modules imported at module level (not inside functions) by ``name``."""
    tree = ast.parse(open(path).read())
    is_pkg = path.endswith("__init__.py")
    found = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        found |= {t for t in targets if t in known and t != name}
    return found


def test_no_import_cycle():
    known = modules()
    graph = {n: top_level_imports(n, p, known) for n, p in known.items()}
    # a package's own __init__ importing its submodules is not a cycle of the layers; drop parent edges
    graph = {n: {d for d in deps if not n.startswith(d + ".")} for n, deps in graph.items()}
    state, stack = {}, []

    def visit(n):
        state[n] = "open"
        stack.append(n)
        for d in sorted(graph[n]):
            if state.get(d) == "open":
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[n] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert "bpmjax.core.engine" in graph and "calibrate.sweep" in graph  # the walk found the package


def test_import_changes_no_global_setting():
    """Importing the whole library (every module) leaves JAX's x64 flag and platform as they were."""
    code = (
        "import importlib, jax, pkgutil\n"
        "before = (jax.config.jax_enable_x64, jax.config.jax_platforms)\n"
        "import bpmjax, calibrate\n"
        "for pkg in (bpmjax, calibrate):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        if not m.name.endswith('__main__'):\n"
        "            importlib.import_module(m.name)\n"
        "assert (jax.config.jax_enable_x64, jax.config.jax_platforms) == before, before\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]


def test_writing_a_figure_leaves_the_callers_matplotlib_alone():
    """The commands' figures (fit.png, curve.png, ...) are drawn on standalone figures: a notebook that plots
    inline keeps its backend and its current figures after a fit or a UCS run wrote its own (a fresh process:
    the backend is chosen once per process)."""
    code = (
        "import matplotlib; matplotlib.use('svg'); import matplotlib.pyplot as plt, os, tempfile\n"
        "mine = plt.figure()\n"
        "from bpmjax.io.plots import save_figure, subplots\n"
        "fig, ax = subplots(1, 2, figsize=(4, 3)); ax[0].plot([0, 1], [0, 1])\n"
        "path = os.path.join(tempfile.mkdtemp(), 'f.png'); save_figure(fig, path)\n"
        "assert open(path, 'rb').read(8) == b'\\x89PNG\\r\\n\\x1a\\n'\n"
        "assert matplotlib.get_backend() == 'svg', matplotlib.get_backend()\n"
        "assert plt.get_fignums() == [mine.number] and plt.gcf() is mine\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr

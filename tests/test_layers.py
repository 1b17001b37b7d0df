"""The house's layers: every import of every module, lazy ones inside functions included, points
down the list below, no two modules import each other in a loop, and docs/architecture.md's layer
block is this list."""

import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "homog_cli"

#: The layers, top to bottom (a package counts as one layer): what each holds, and whom it may import:
#: only layers below it. docs/architecture.md's "Layers" block lists the same names in the same order.
LAYERS = [
    "cli", "report", "evaluation", "batch", "align", "mosaic", "georef", "pipeline", "compose", "quality", "bounds",
    "features", "refine", "robust", "solvers",
    "_kernels", "synthetic", "io", "_workers", "geometry", "config", "errors", "homog_cli",
]
#: Edges allowed to point up, each with its reason; none may be added without one.
EXEMPT: dict = {}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_module(name: str) -> bool:
    p = ROOT.joinpath(*name.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists() or p.with_suffix(".pyx").exists()


def imports_of(path: Path) -> set[str]:
    """Every homog_cli module ``path`` imports, at any depth of the code (functions included)."""
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "homog_cli"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "homog_cli":
                continue
            for alias in node.names:  # from . import X: X may be a module
                sub = f"{target}.{alias.name}"
                out.add(sub if _is_module(sub) else target)
    out.discard(mod)
    return out


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "homog_cli"


def _cython_imports(path: Path) -> set[str]:
    """The homog_cli modules a Cython source imports (``from .x import`` / ``cimport``), by its
    lines: ast cannot parse Cython."""
    out = set()
    for line in path.read_text().splitlines():
        m = re.match(r"\s*from\s+(\.+)([\w.]*)\s+c?import\s+(\w+)", line)
        if m:
            base = _module_name(path).split(".")[:-len(m.group(1))] or ["homog_cli"]
            target = ".".join(base + ([m.group(2)] if m.group(2) else []))
            sub = f"{target}.{m.group(3)}"
            out.add(sub if _is_module(sub) else target)
    return out


def _graph() -> dict[str, set[str]]:
    files = [p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts]
    graph = {}
    for p in files:
        graph[_module_name(p)] = {m if _is_module(m) else m.rsplit(".", 1)[0] for m in imports_of(p)}
    for p in PACKAGE.rglob("*.pyx"):
        graph[_module_name(p)] = _cython_imports(p)
    return graph


def test_every_import_points_down_the_layers():
    bad = []
    for mod, deps in _graph().items():
        src = _unit(mod)
        assert src in LAYERS, f"{mod}: its layer {src!r} is not in LAYERS"
        for dep in deps:
            dst = _unit(dep)
            assert dst in LAYERS, f"{dep}: its layer {dst!r} is not in LAYERS"
            if dst != src and LAYERS.index(dst) < LAYERS.index(src) and (src, dst) not in EXEMPT:
                bad.append(f"{mod} -> {dep}")
    assert not bad, "imports that point up: " + "; ".join(sorted(bad))


def test_no_two_modules_import_each_other_in_a_loop():
    graph = _graph()
    exempt = {(a, b) for a, b in EXEMPT}
    state, stack, loops = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if (_unit(m), _unit(d)) in exempt or (_unit(d), _unit(m)) in exempt:
                continue
            if state.get(d) == 1:
                loops.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not loops, loops


def test_the_layer_test_sees_lazy_imports_and_cython():
    # A function-level import is an import: the test must not be blind to it, nor to the kernels.
    deps = imports_of(PACKAGE / "cli" / "estimate.py")
    assert "homog_cli.pipeline" in deps and "homog_cli.compose" in deps
    assert _cython_imports(PACKAGE / "_kernels" / "_boundary.pyx") == {"homog_cli.errors", "homog_cli._kernels._core"}
    assert _cython_imports(PACKAGE / "_kernels" / "_core.pyx") == {"homog_cli._kernels.sources"}
    assert _cython_imports(PACKAGE / "features" / "_spacing.pyx") == {"homog_cli._kernels._boundary"}


def test_the_documented_layers_are_the_layer_list():
    text = (ROOT / "docs" / "architecture.md").read_text()
    block = re.search(r"## Layers\n.*?```\n(.*?)```", text, re.S)
    assert block, "docs/architecture.md: no Layers block"
    names = [line.split()[0].rstrip("/") for line in block.group(1).splitlines()
             if line.strip() and not line.startswith((" ", "│", "|"))]
    assert names == LAYERS, names


def test_core_imports_without_click():
    code = ("import sys; import homog_cli.geometry, homog_cli.solvers, homog_cli.errors, homog_cli.synthetic; "
            "assert 'click' not in sys.modules, 'click imported by the core'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_package_import_is_light():
    code = "import sys, homog_cli; assert 'numpy' not in sys.modules and 'cv2' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_cli_module_is_light():
    # `homog --help` must stay fast: the CLI imports numpy, OpenCV and numba only inside commands.
    code = ("import sys, homog_cli.cli; heavy = [m for m in ('numpy', 'cv2', 'numba') if m in sys.modules]; "
            "assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_lower_layers_do_not_import_upper_ones_at_run_time():
    # geometry/solvers/robust know nothing of images, files or click; features not of files.
    code = ("import sys; import homog_cli.robust, homog_cli.features, homog_cli.compose; "
            "bad = [m for m in ('homog_cli.io', 'homog_cli.pipeline', 'homog_cli.mosaic', 'homog_cli.cli', "
            "'homog_cli.batch', 'click') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_only_io_touches_files():
    # No module outside io/ opens, creates, renames or deletes a file.
    calls = re.compile(r"(\bopen\(|\.unlink\(|\.mkdir\(|\bos\.replace|\bos\.remove|\.write_text\(|\.write_bytes\(|"
                       r"\.read_text\(|\.read_bytes\(|\bshutil\.)")
    # The compiled kernels' sources digest reads them, in a checkout, to refuse a stale build; setup.py
    # runs it before the package (and io) can be imported.
    allowed = {"sources.py"}
    bad = []
    for p in PACKAGE.rglob("*.py"):
        if "io" in p.relative_to(PACKAGE).parts[:1] or "__pycache__" in p.parts or p.name in allowed:
            continue
        for k, line in enumerate(p.read_text().splitlines(), 1):
            code = line.split("#")[0]
            if calls.search(code) and not code.strip().startswith(('"', "'")):
                bad.append(f"{p.relative_to(ROOT)}:{k}: {line.strip()}")
    assert not bad, bad

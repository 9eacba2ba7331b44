"""The tree's structure, read with ``ast``: packages import downwards only, code outside a
module uses only its public names, and settings are passed, not patched into modules.

Each rule is a function from source text to violations, so a test can also show that it
catches what it is meant to catch.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torchpt"


def module_name(path: Path) -> str:
    """``torchpt/geometry/bvh.py`` -> ``torchpt.geometry.bvh``; scripts and tests by their path."""
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def tree_files(*tops: str) -> list[Path]:
    return sorted(p for top in tops for p in (ROOT / top).rglob("*.py") if "__pycache__" not in p.parts)


MODULES = {module_name(p): p for p in tree_files("torchpt")}


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes under ``if TYPE_CHECKING:`` (imports for annotations only)."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            out.update(id(n) for n in ast.walk(node))
    return out


def imported_modules(source: str, own: str) -> set[str]:
    """The torchpt modules ``source`` (module ``own``) imports anywhere, in functions too,
    except for annotations (``TYPE_CHECKING``); relative imports resolved."""
    tree = ast.parse(source)
    skip = _type_checking_nodes(tree)
    package = own if own in MODULES and MODULES[own].name == "__init__.py" else own.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)  # ``from pkg import module``
    return {m for m in out if m in MODULES}


def import_cycles(package: str) -> list[list[str]]:
    """Cycles among the modules directly inside ``package`` (``torchpt`` for the top level)."""
    depth = package.count(".") + 1
    members = {m for m in MODULES if m.startswith(package + ".") and m.count(".") == depth}
    graph = {m: sorted(imported_modules(MODULES[m].read_text(), m) & members - {m}) for m in members}
    cycles, state = [], {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = "open"
        for n in graph[m]:
            if state.get(n) == "open":
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n, stack + [n])
        state[m] = "done"

    for m in sorted(members):
        if m not in state:
            visit(m, [m])
    return cycles


@pytest.mark.parametrize("package", ["torchpt", "torchpt.geometry", "torchpt.io"])
def test_packages_import_downwards_only(package):
    assert import_cycles(package) == []


def _aliases(tree: ast.AST, own: str) -> dict[str, str]:
    """Local names bound to torchpt modules or to names inside them: ``{name: dotted path}``."""
    out: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "torchpt":
                    out[a.asname or a.name.split(".")[0]] = a.name if a.asname else "torchpt"
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "torchpt":
            for a in node.names:
                out[a.asname or a.name] = f"{node.module}.{a.name}"
    return out


def _resolve(expr: ast.AST, aliases: dict[str, str]) -> str | None:
    """The dotted torchpt path an expression like ``bvh_triton`` or ``torchpt.geometry.bvh``
    names, or None."""
    if isinstance(expr, ast.Name):
        return aliases.get(expr.id)
    if isinstance(expr, ast.Attribute):
        base = _resolve(expr.value, aliases)
        return None if base is None else f"{base}.{expr.attr}"
    return None


def _split(path: str) -> tuple[str, str] | None:
    """``torchpt.geometry.bvh.TriangleBVH._tri`` -> (the module, the rest), or None."""
    parts = path.split(".")
    for i in range(len(parts), 0, -1):
        mod = ".".join(parts[:i])
        if mod in MODULES:
            return mod, ".".join(parts[i:])
    return None


def _private(name: str) -> bool:
    return any(p.startswith("_") and not (p.startswith("__") and p.endswith("__")) for p in name.split("."))


def private_uses(source: str, own: str) -> list[str]:
    """``_private`` names of other torchpt modules that ``source`` (module ``own``) imports
    or reads, e.g. ``from torchpt.config import _coerce`` or ``bvh_triton._launch``."""
    tree = ast.parse(source)
    aliases = _aliases(tree, own)
    found = []
    for node in ast.walk(tree):
        path = None
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "torchpt":
            for a in node.names:
                split = _split(f"{node.module}.{a.name}")
                if split and split[0] != own and _private(split[1]):
                    found.append(f"line {node.lineno}: from {node.module} import {a.name}")
            continue
        if isinstance(node, ast.Attribute):
            path = _resolve(node, aliases)
        if path:
            split = _split(path)
            if split and split[0] != own and _private(split[1]):
                found.append(f"line {node.lineno}: {ast.unparse(node)}")
    return sorted(set(found))


def _settings_of(module: str) -> tuple[set[str], dict[str, set[str]]]:
    """A module's module-level variables, and per class its class-level variables."""
    tree = ast.parse(MODULES[module].read_text())
    defined = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))}

    def names(body) -> set[str]:
        out = set()
        for n in body:
            targets = n.targets if isinstance(n, ast.Assign) else [n.target] if isinstance(n, ast.AnnAssign) else []
            out.update(t.id for t in targets if isinstance(t, ast.Name))
        return out

    classes = {n.name: names(n.body) for n in tree.body if isinstance(n, ast.ClassDef)}
    return names(tree.body) - defined, classes


def patched_settings(source: str, own: str) -> list[str]:
    """Module- or class-level variables of other torchpt modules that ``source`` assigns:
    ``compiling.DYNAMIC = ...``, ``PathTracer.MASKED_SHADOWS = ...``,
    ``monkeypatch.setattr(bvh_triton, "LAUNCH", ...)``, ``setattr(module, "X", ...)``."""
    tree = ast.parse(source)
    aliases = _aliases(tree, own)
    found = []

    def check(target_path: str | None, attr: str, line: int, text: str) -> None:
        if target_path is None:
            return
        split = _split(target_path)
        if split is None or split[0] == own:
            return
        module_vars, class_vars = _settings_of(split[0])
        rest = split[1]
        if (rest == "" and attr in module_vars) or (rest in class_vars and attr in class_vars[rest]):
            found.append(f"line {line}: {text}")

    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, (ast.AugAssign, ast.AnnAssign)):
            targets = [node.target]
        for t in targets:
            for el in (t.elts if isinstance(t, ast.Tuple) else [t]):
                if isinstance(el, ast.Attribute):
                    check(_resolve(el.value, aliases), el.attr, node.lineno, ast.unparse(el))
        if isinstance(node, ast.Call) and (getattr(node.func, "attr", None) == "setattr"
                                           or getattr(node.func, "id", None) == "setattr") and len(node.args) >= 2:
            first, second = node.args[0], node.args[1]
            if isinstance(first, ast.Constant) and isinstance(first.value, str) and first.value.startswith("torchpt."):
                mod, _, attr = first.value.rpartition(".")
                check(mod, attr, node.lineno, ast.unparse(node))
            elif isinstance(second, ast.Constant) and isinstance(second.value, str):
                check(_resolve(first, aliases), second.value, node.lineno, ast.unparse(node))
    return sorted(set(found))


def _violations(rule, area: str) -> list[str]:
    out = []
    for path in tree_files("torchpt", "scripts", "tests"):
        own = module_name(path)
        for v in rule(path.read_text(), own):
            denoiser = "denoise" in own or "denoise" in v
            if denoiser == (area == "denoise"):
                out.append(f"{path.relative_to(ROOT)} {v}")
    return out


AREAS = ["tracer", "denoise"]


@pytest.mark.parametrize("area", AREAS)
def test_no_private_names_of_other_modules(area):
    assert _violations(private_uses, area) == []


@pytest.mark.parametrize("area", AREAS)
def test_no_module_settings_assigned_from_outside(area):
    assert _violations(patched_settings, area) == []


def test_the_rules_catch_what_they_are_for():
    """Each rule flags a deliberate violation (so the tests above can fail) and passes
    the same code inside the module that owns the name."""
    assert private_uses("from torchpt.config import _coerce\n", "scripts.x")
    assert private_uses("from torchpt.geometry import bvh_triton\nbvh_triton._launch\n", "tests.x")
    assert not private_uses("from torchpt.config import _coerce\n", "torchpt.config")
    assert patched_settings("import torchpt.compiling\ntorchpt.compiling.RAY_QUERIES = ()\n", "scripts.x")
    assert patched_settings("from torchpt import compiling\nmonkeypatch.setattr(compiling, 'RAY_QUERIES', ())\n",
                            "tests.x")
    assert patched_settings("monkeypatch.setattr('torchpt.compiling.RAY_QUERIES', ())\n", "tests.x")
    assert not patched_settings("from torchpt import compiling\ncompiling.RAY_QUERIES = ()\n", "torchpt.compiling")
    assert imported_modules("from torchpt.geometry import kernels\n", "torchpt.geometry.bvh") >= {
        "torchpt.geometry.kernels"}
    assert imported_modules("def f():\n    from . import kernels\n", "torchpt.geometry.bvh") >= {
        "torchpt.geometry.kernels"}

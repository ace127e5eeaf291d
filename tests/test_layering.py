"""The layers a newcomer sees in the tree, and the rule that imports only go down.

``core`` ← ``sim`` ← ``io`` ← ``tools`` ← ``console`` ← ``cli``. Every import statement in the package is
checked — module level, inside functions (lazy imports) and ``importlib.import_module("…")`` with a literal
name — so a hidden upward edge cannot hide in a function body.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "whap_console"
LAYERS = {"core": 0, "sim": 1, "io": 2, "tools": 3, "console": 4}
TOP = 5  #: cli.py, __init__.py, __main__.py: may import anything
#: third-party packages a layer may not import (the UI and input transport belong to the console)
FORBIDDEN = {"core": ("viser", "websockets", "yourdfpy", "trimesh", "matplotlib"),
             "sim": ("viser", "websockets", "yourdfpy", "trimesh", "matplotlib"),
             "io": ("viser", "websockets"), "tools": ("viser", "websockets")}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _layer(module: str) -> tuple[str, int]:
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in LAYERS:
        return parts[1], LAYERS[parts[1]]
    return "top", TOP


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module) of every import in the file, lazy ones and literal import_module calls included."""
    tree = ast.parse(path.read_text(), str(path))
    here = _module_name(path).split(".")
    pkg = here if path.name == "__init__.py" else here[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((node.lineno, mod))
            out += [(node.lineno, f"{mod}.{a.name}") for a in node.names if mod == "whap_console"]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.append((node.lineno, node.args[0].value))
    return out


SOURCES = sorted(PKG.rglob("*.py"))


def test_every_module_is_in_a_layer():
    flat = [p.name for p in PKG.glob("*.py") if p.name not in ("__init__.py", "__main__.py", "cli.py")]
    assert not flat, f"modules outside the layer folders: {flat}"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PKG)))
def test_imports_only_go_down(path: Path):
    name, level = _layer(_module_name(path))
    bad = []
    for line, mod in _imports(path):
        root = mod.split(".")[0]
        if root == "whap_console":
            target, tlevel = _layer(mod)
            if tlevel > level:
                bad.append(f"{path.name}:{line} ({name}) imports {mod} ({target})")
        elif root in FORBIDDEN.get(name, ()):
            bad.append(f"{path.name}:{line} ({name}) imports {root}")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_lazy_upward_imports(tmp_path):
    """The checker itself: a lazy upward import inside a function body is found."""
    f = PKG / "core" / "_layering_probe.py"
    f.write_text("def f():\n    from whap_console.sim.simulation import Simulation\n    return Simulation\n")
    try:
        with pytest.raises(AssertionError, match="imports whap_console.sim.simulation"):
            test_imports_only_go_down(f)
    finally:
        f.unlink()


def test_core_and_sim_do_not_load_viser_at_run_time():
    mods = [_module_name(p) for p in SOURCES if _layer(_module_name(p))[1] <= LAYERS["tools"]
            and p.name != "__main__.py"]
    code = ("import sys\n" + "".join(f"import {m}\n" for m in mods) +
            "bad = [m for m in sys.modules if m.split('.')[0] in ('viser', 'websockets')]\n"
            "assert not bad, bad\nprint('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"

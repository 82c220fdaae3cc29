"""The package's shape: modules readable in one sitting, functions on a screen.

A module over 600 lines or a function over 100 lines needs its reason written beside it: a
``# long: <reason>`` comment in the module's first 40 lines (module) or on the ``def`` line or
the line above it (function). The import direction and the synth ban are checked by
import-linter in ``.ci/run`` (contracts in ``pyproject.toml``).
"""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "mocap_gt"
MAX_MODULE, MAX_FUNCTION = 600, 100


def _has_reason(lines: list[str], lineno: int) -> bool:
    """A ``# long:`` comment on line ``lineno`` (1-based) or the line above."""
    return any("# long:" in lines[i] for i in (lineno - 1, lineno - 2) if 0 <= i < len(lines))


def test_modules_and_functions_are_short_or_say_why():
    too_long = []
    for path in sorted(PKG.rglob("*.py")):
        src = path.read_text()
        lines = src.splitlines()
        rel = path.relative_to(PKG.parent)
        if len(lines) > MAX_MODULE and not any("# long:" in line for line in lines[:40]):
            too_long.append(f"{rel}: {len(lines)} lines")
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION and not _has_reason(lines, node.lineno):
                    too_long.append(f"{rel}:{node.lineno} {node.name}(): {n} lines")
    assert not too_long, "too long without a '# long:' reason:\n" + "\n".join(too_long)


def test_no_product_module_imports_synth():
    # also function-local imports (import-linter sees them too; this test runs without it)
    allowed = {("cli",), ("synth",)}
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        parts = path.relative_to(PKG).parts
        if parts[:1] in allowed or parts[:2] in allowed:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            mods = []
            if isinstance(node, ast.ImportFrom):
                mods = [("." * node.level) + (node.module or "")]
            elif isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            if any("synth" in m.split(".") for m in mods):
                bad.append(f"{path.relative_to(PKG.parent)}:{node.lineno}")
    assert not bad, "product modules importing synth: " + ", ".join(bad)

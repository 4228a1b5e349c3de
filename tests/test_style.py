"""The kit's own rules that a reader cannot see fail: every module and public function says what it is."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fame", "deploy", "teleop", "distill", "calib", "benchmarks")


def _undocumented(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    out = [] if ast.get_docstring(tree) else [f"{path.relative_to(ROOT)}: module"]

    def walk(node: ast.AST, prefix: str) -> None:
        for n in ast.iter_child_nodes(node):
            if isinstance(n, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                if not n.name.startswith("_") and not ast.get_docstring(n):
                    out.append(f"{path.relative_to(ROOT)}:{n.lineno} {prefix}{n.name}")
                if isinstance(n, ast.ClassDef):
                    walk(n, f"{prefix}{n.name}.")

    walk(tree, "")
    return out


def test_every_module_class_and_public_function_has_a_docstring():
    missing = [m for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py")) for m in _undocumented(p)]
    assert not missing, "add a one-line docstring to:\n" + "\n".join(missing)

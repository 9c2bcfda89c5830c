"""The import rules of docs/design.md section 2, read from the source: `bus_schemas` and
`numerics` import nothing of ours; `plant`, `controllers` and `coordinator` do not import each
other, and only their node modules import `bus_schemas`."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = {"numerics", "bus_schemas", "plant", "controllers", "coordinator", "launcher",
        "benchmarks", "launch"}
NUMERICAL = ("plant", "controllers", "coordinator")


def imported(path: Path) -> set[str]:
    """The top-level packages of ours that ``path`` imports (at any depth of the file)."""
    tops = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            tops |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            tops.add(node.module.split(".")[0])
    return tops & OURS


def modules(package: str):
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", ["bus_schemas", "numerics"])
def test_the_bottom_layers_import_nothing_of_ours(package):
    for path in modules(package):
        assert imported(path) <= {package}, path


@pytest.mark.parametrize("package", NUMERICAL)
def test_the_numerical_layers_import_only_what_is_below_them(package):
    for path in modules(package):
        allowed = {package, "numerics"} | ({"bus_schemas"} if path.name == "node.py" else set())
        assert imported(path) <= allowed, (path, imported(path) - allowed)

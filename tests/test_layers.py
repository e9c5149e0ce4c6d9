"""The import layers of docs/architecture.md section 1, checked against every module.

The document's table says which package may import which; this walks the syntax tree of
every module of station/, app/ and fleet/ (imports inside functions and under
TYPE_CHECKING too, since they are dependencies all the same) and fails on an import the
table does not allow, on a package the table does not name, and on a row that names no
package. The table is the one statement of the rule: change the code or the document,
never a list kept here.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "architecture.md"
TOP = ("station", "app", "fleet")
#: app's sub-packages are layers of their own; its top-level modules (main, server,
#: settings, templating) are the layer `app`.
APP_PACKAGES = ("api", "pages", "middleware", "presenters")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(name: str) -> bool:
    base = ROOT.joinpath(*name.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def layer_of(module: str) -> str:
    """The layer a module belongs to: `station.srt` for station/srt/model.py,
    `station.verdict` for station/verdict.py, `app.api` for app/api/routes.py, `app` for
    app/main.py, `fleet` for everything in fleet/."""
    parts = module.split(".")
    if parts[0] == "station":
        return ".".join(parts[:2])
    if parts[0] == "app":
        return "app." + parts[1] if len(parts) > 1 and parts[1] in APP_PACKAGES else "app"
    return parts[0]


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import of the project's own modules in one file."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                # `from station.store import queries` imports the module station.store.queries
                sub = f"{source}.{alias.name}"
                found.append((node.lineno, sub if _is_module(sub) else source))
    return [(line, name) for line, name in found if name.split(".")[0] in TOP]


#: An allowed import in the table: `station.sim`, or `station.sim` (only `station/runner/sim.py`).
_ALLOWED = re.compile(r"`([\w.]+)`(?:\s*\(only `([\w/.]+)`\))?")


def documented_layers() -> dict[str, dict[str, str | None]]:
    """The table of docs/architecture.md: layer -> {layer it may import: None, or the one
    file that may}."""
    text = DOC.read_text(encoding="utf-8")
    start = text.index("| package | may import |")
    rows: dict[str, dict[str, str | None]] = {}
    for line in text[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        allowed = {name: only or None for name, only in _ALLOWED.findall(cells[1])}
        for name in re.findall(r"`([\w.]+)`", cells[0]):
            assert name not in rows, f"{DOC.name}: {name} has two rows in the layer table"
            rows[name] = allowed
    return rows


def code_files() -> list[Path]:
    return sorted(p for top in TOP for p in (ROOT / top).rglob("*.py"))


def forbidden_imports() -> list[str]:
    rules = documented_layers()
    wrong = []
    for path in code_files():
        own = layer_of(_module_name(path))
        allowed = rules.get(own, {})
        where = path.relative_to(ROOT).as_posix()
        for line, name in imports_of(path):
            target = layer_of(name)
            # A layer uses itself; the root package `station` holds only __version__.
            if target in (own, "station"):
                continue
            if target in allowed and allowed[target] in (None, where):
                continue
            may = ", ".join(n if o is None else f"{n} (only {o})" for n, o in
                            sorted(allowed.items())) or "nothing of the project"
            wrong.append(f"{where}:{line} imports {name}: {own} may import only {may}")
    return wrong


def test_every_import_is_one_the_document_allows() -> None:
    wrong = forbidden_imports()
    assert not wrong, (
        "imports against the layers of docs/architecture.md section 1 (remove the import, "
        "or change the table if the layering is meant to change):\n" + "\n".join(wrong))


def test_the_table_names_every_layer_and_only_those() -> None:
    rules = documented_layers()
    in_code = {layer_of(_module_name(p)) for p in code_files()} - {"station"}
    assert sorted(in_code - set(rules)) == [], "layers missing from the document's table"
    assert sorted(set(rules) - in_code) == [], "rows of the table that name no package"
    named = {name for allowed in rules.values() for name in allowed}
    assert sorted(named - in_code) == [], "the table allows unknown layers"
    only = {o for allowed in rules.values() for o in allowed.values() if o is not None}
    assert sorted(o for o in only if not (ROOT / o).is_file()) == [], "no such file"


def test_the_layers_form_no_circle() -> None:
    # A forbidden import is not to be made right by allowing the reverse direction too.
    rules = documented_layers()
    done: set[str] = set()

    def visit(layer: str, path: tuple[str, ...]) -> None:
        assert layer not in path, "circle in the layer table: " + " -> ".join((*path, layer))
        if layer in done:
            return
        for below in rules.get(layer, {}):
            visit(below, (*path, layer))
        done.add(layer)

    for layer in rules:
        visit(layer, ())


@pytest.mark.parametrize(("module", "layer"), [
    ("station.srt.model", "station.srt"), ("station.verdict", "station.verdict"),
    ("app.main", "app"), ("app.api.routes", "app.api"), ("fleet.server", "fleet"),
])
def test_layer_of(module: str, layer: str) -> None:
    assert layer_of(module) == layer


def test_imports_inside_functions_and_from_packages_are_seen() -> None:
    names = {name for _, name in imports_of(ROOT / "station" / "config.py")}
    assert "station.imu.settings" in names  # imported inside a function
    assert "station.srt.params" in names
    names = {name for _, name in imports_of(ROOT / "app" / "pages" / "runs.py")}
    assert "station.store.queries" in names  # from station.store import queries

"""The layered house: each layer imports only the layers below it."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "sdre_cli"
ORDER = ["errors", "core", "study", "storage", "pipeline", "report", "regression", "console", "cli"]


def _layer(path: Path) -> str:
    rel = path.relative_to(PKG).parts
    return rel[0].removesuffix(".py")


def test_imports_respect_layers():
    bad = []
    for path in PKG.rglob("*.py"):
        if path.name == "__init__.py" and path.parent == PKG:
            continue
        mine = ORDER.index(_layer(path))
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sdre_cli."):
                other = node.module.split(".")[1]
                if other in ORDER and ORDER.index(other) > mine:
                    bad.append(f"{path.relative_to(PKG)} imports {node.module}")
    assert not bad, bad


def test_core_does_no_io():
    for path in (PKG / "core").glob("*.py"):
        tree = ast.parse(path.read_text())
        names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
        mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert "open" not in names, path
        assert not mods & {"yaml", "pyarrow", "pandas", "typer", "matplotlib"}, path


# Within study/, the config's own modules are layered too (each imports only those before it), and
# none of them imports the rest of study/ (the simulation, the runner): reading a config needs neither.
CONFIG_ORDER = ["registry", "quoting", "keys", "yaml_reader", "fields", "model", "config_schema", "config"]


def test_config_modules_are_layered():
    bad = []
    for i, name in enumerate(CONFIG_ORDER):
        path = PKG / "study" / f"{name}.py"
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sdre_cli.study."):
                other = node.module.split(".")[2]
                if other not in CONFIG_ORDER[:i]:
                    bad.append(f"study/{name}.py imports {node.module}")
    assert not bad, bad

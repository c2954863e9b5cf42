"""The package as installed: every console script names a command that exists, and the
library never imports the tools (they sit above it)."""

import ast
import importlib
import tomllib
from pathlib import Path

MODELS = Path(__file__).resolve().parents[1]


def test_every_console_script_is_a_command_main():
    scripts = tomllib.loads((MODELS / "pyproject.toml").read_text())["project"]["scripts"]
    assert "effloc-train" in scripts and "effloc-fixtures" in scripts
    for name, target in scripts.items():
        module, function = target.split(":")
        main = getattr(importlib.import_module(module), function)
        assert callable(main), name
        # The same command as `python -m <module>`.
        assert "__main__" in (MODELS / (module.replace(".", "/") + ".py")).read_text(), name


def test_the_library_never_imports_the_tools():
    library = [p for p in (MODELS / "effloc").rglob("*.py") if "tools" not in p.relative_to(MODELS / "effloc").parts]
    assert len(library) > 20
    for path in library:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                target = ("." * node.level) + (node.module or "")
                assert "tools" not in target.split("."), f"{path.name} imports {target}"
            elif isinstance(node, ast.Import):
                assert not any("effloc.tools" in a.name for a in node.names), path.name

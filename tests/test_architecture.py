"""The layout is the architecture: imports point one way.

The data model and I/O (``propsense`` outside its glue modules) import none of the other
packages, nor the glue; ``frontend`` and ``factors`` import only that data model, never each other; ``eval``
reads their outputs, never their code; the glue (the pipeline, the jobs, the CLI) ties them
together. Every import statement is found by reading the source, function-level ones and
relative ones included; ``importlib.import_module`` and ``__import__`` calls are not (the
project's one, in ``propsense/io``, loads its own readers).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("propsense", "frontend", "factors", "eval")
#: the modules of propsense that tie the packages together (a package name: all of it)
GLUE = {"propsense.estimation", "propsense.jobs", "propsense.pipeline", "propsense.cli", "propsense.__main__"}


def _is_glue(module: str) -> bool:
    return any(module == g or module.startswith(g + ".") for g in GLUE)


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """The absolute names of every module ``path`` imports (relative imports resolved)."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            found.add(name)
            # ``from propsense import records`` imports the module propsense.records
            found.update(f"{name}.{alias.name}" for alias in node.names)
    return {n for n in found if n.split(".")[0] in PACKAGES}


def _sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _violations(package: str, allowed) -> list[str]:
    bad = []
    for path in _sources(package):
        for name in sorted(_imports(path)):
            if not allowed(_module_name(path), name):
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    return bad


def _data_model(name: str) -> bool:
    """A module of the data model and I/O (or a name imported from one)."""
    return name.split(".")[0] == "propsense" and not _is_glue(name)


def test_the_sources_are_found():
    for package in PACKAGES:
        assert len(_sources(package)) >= 3, package
    assert "propsense.records" in _imports(ROOT / "factors" / "params.py")


def test_the_data_model_and_io_import_no_other_package():
    """Nor the glue: it imports them."""
    def allowed(module, name):
        return _is_glue(module) or _data_model(name)

    assert _violations("propsense", allowed) == []


@pytest.mark.parametrize("package", ["frontend", "factors"])
def test_frontend_and_factors_import_only_the_data_model(package):
    def allowed(module, name):
        return name.split(".")[0] == package or _data_model(name)

    assert _violations(package, allowed) == []


def test_eval_reads_outputs_not_the_frontend_or_the_estimators():
    def allowed(module, name):
        return name.split(".")[0] == "eval" or _data_model(name)

    assert _violations("eval", allowed) == []

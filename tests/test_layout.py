"""The layout by role, checked on the source: stages never import other stages, file-format
libraries are imported only under ``pipeline/formats/``, domain modules import only numpy/scipy.

Each rule parses the modules with :mod:`ast` (nothing is imported). ``ALLOWED`` lists the
known exceptions in modules other engineers are restructuring; the lead empties it at merge
(``test_every_allowance_is_still_needed`` says when an entry can go).
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORMAT_LIBRARIES = frozenset({"soundfile", "trimesh", "pxr", "PIL", "OpenEXR", "ezc3d"})

# (module file, imported top-level name or stage module) still allowed, until its owner's
# branch is merged
ALLOWED: frozenset[tuple[str, str]] = frozenset({
})

# domain packages: numpy, scipy, the standard library and these parts of the pipeline only
DOMAIN_PACKAGES = {   # package -> the modules in it that do I/O (reading manifests, GL)
    "pipeline/characters": frozenset({"manifest.py"}),
    "pipeline/mocap": frozenset(),
    "pipeline/statistics": frozenset(),
    "pipeline/qa": frozenset(),
    "pipeline/rendering": frozenset({"gl.py"}),
}
DOMAIN_IMPORTS = ("pipeline.errors", "pipeline.params", "pipeline.artifacts", "pipeline.characters",
                  "pipeline.mocap", "pipeline.statistics", "pipeline.qa", "pipeline.rendering")


def _imports(path: Path) -> Iterator[tuple[int, str]]:
    """``(line, module)`` of every import in ``path``; ``from a import b`` gives ``a`` and ``a.b``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:   # relative: inside a package, resolve against the module's package
                base = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-node.level])
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            yield node.lineno, module
            for alias in node.names:
                yield node.lineno, f"{module}.{alias.name}"


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _stage_imports() -> list[tuple[str, int, str]]:
    found: set[tuple[str, int, str]] = set()
    for path in sorted((ROOT / "stages").glob("*.py")):
        for line, module in _imports(path):
            if module == "stages" or not module.startswith("stages."):
                continue
            found.add((_rel(path), line, ".".join(module.split(".")[:2])))
    return sorted(found)


def _format_imports() -> list[tuple[str, int, str]]:
    found: set[tuple[str, int, str]] = set()
    files = [*sorted((ROOT / "pipeline").rglob("*.py")), *sorted((ROOT / "stages").glob("*.py"))]
    for path in files:
        if (ROOT / "pipeline" / "formats") in path.parents:
            continue
        for line, module in _imports(path):
            top = module.split(".")[0]
            if top in FORMAT_LIBRARIES:
                found.add((_rel(path), line, top))
    return sorted(found)


def test_no_stage_imports_another_stage() -> None:
    found = {(f, line, m) for f, line, m in _stage_imports() if (f, m) not in ALLOWED}
    assert not found, "stages import other stages (move the shared code to a domain or format module): " + \
        ", ".join(f"{f}:{line} imports {m}" for f, line, m in sorted(found))


def test_format_libraries_only_under_pipeline_formats() -> None:
    found = {(f, line, m) for f, line, m in _format_imports() if (f, m) not in ALLOWED}
    assert not found, "file-format libraries imported outside pipeline/formats/: " + \
        ", ".join(f"{f}:{line} imports {m}" for f, line, m in sorted(found))


def test_every_allowance_is_still_needed() -> None:
    used = {(f, m) for f, _, m in _stage_imports()} | {(f, m) for f, _, m in _format_imports()}
    stale = sorted(ALLOWED - used)
    assert not stale, f"remove from ALLOWED in tests/test_layout.py (no longer imported): {stale}"


@pytest.mark.parametrize("package", sorted(DOMAIN_PACKAGES))
def test_domain_modules_import_only_numpy_scipy_and_domain_code(package: str) -> None:
    allowed_top = set(sys.stdlib_module_names) | {"numpy", "scipy", "__future__"}
    bad = []
    for path in sorted((ROOT / package).glob("*.py")):
        if path.name in DOMAIN_PACKAGES[package]:
            continue
        for line, module in _imports(path):
            top = module.split(".")[0]
            if top in allowed_top or (top == "pipeline" and module.startswith(DOMAIN_IMPORTS)):
                continue
            bad.append(f"{_rel(path)}:{line} imports {module}")
    assert not bad, "domain modules must stay numpy/scipy only: " + ", ".join(bad)


def test_the_rules_see_every_spelling(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the checks above can fail: on a small tree with one violation of each kind, they do
    (tmp_path / "stages").mkdir()
    (tmp_path / "pipeline" / "formats").mkdir(parents=True)
    (tmp_path / "pipeline" / "characters").mkdir()
    (tmp_path / "stages" / "a.py").write_text(
        "import stages.b\nfrom stages import c\nfrom stages.d import f\n\ndef g():\n    from pxr import Usd\n")
    (tmp_path / "pipeline" / "x.py").write_text("import trimesh.ray\nimport numpy\n")
    (tmp_path / "pipeline" / "formats" / "mesh.py").write_text("import trimesh\n")
    (tmp_path / "pipeline" / "characters" / "y.py").write_text("from . import z\nfrom ..formats import mesh\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert sorted(m for _, _, m in _stage_imports()) == ["stages.b", "stages.c", "stages.d"]
    assert sorted((f, m) for f, _, m in _format_imports()) == [("pipeline/x.py", "trimesh"), ("stages/a.py", "pxr")]
    with pytest.raises(AssertionError, match=r"y.py:2 imports pipeline.formats"):
        test_domain_modules_import_only_numpy_scipy_and_domain_code("pipeline/characters")

"""The layers import one way only: ``ultrasound`` <- ``acquisition`` <- ``robots`` <- ``fusion``.

Every import statement in the four packages is read from the source (module level and inside
functions alike), so a lazy upward import fails here too.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LAYERS = ("ultrasound", "acquisition", "robots", "fusion")


def _imports(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module.split(".")[0]


def upward_imports():
    bad = []
    for rank, pkg in enumerate(LAYERS):
        for f in sorted((ROOT / pkg).rglob("*.py")):
            for line, top in _imports(f):
                if top in LAYERS and LAYERS.index(top) > rank:
                    bad.append(f"{f.relative_to(ROOT)}:{line} imports {top} (a higher layer than {pkg})")
    return bad


def test_no_upward_import():
    bad = upward_imports()
    assert not bad, "\n".join(bad)


def test_the_scan_sees_imports(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import numpy\nfrom fusion.leak import x\n\ndef g():\n    import robots.base\n")
    assert [t for _, t in _imports(f)] == ["numpy", "fusion", "robots"]



def test_no_private_module_of_another_package_is_imported():
    """Across packages only public modules are imported (``ultrasound.validate``, not ``_validate``)."""
    bad = []
    for pkg in LAYERS:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            tree = ast.parse(f.read_text(), filename=str(f))
            for node in ast.walk(tree):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                         else [])
                for name in names:
                    parts = name.split(".")
                    if parts[0] in LAYERS and parts[0] != pkg and any(p.startswith("_") for p in parts[1:]):
                        bad.append(f"{f.relative_to(ROOT)}:{node.lineno} imports {name}")
    assert not bad, "\n".join(bad)

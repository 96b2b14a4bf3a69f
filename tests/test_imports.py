"""Every module of dbff imports alone in a fresh interpreter (no import cycles, no module that only
works after another was imported), and inference does not import Lightning."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

import dbff

MODULES = sorted(m.name for m in pkgutil.walk_packages(dbff.__path__, "dbff.") if m.name != "dbff.__main__")
INFERENCE = ("dbff.inference.checkpoints", "dbff.inference.predict", "dbff.evaluation.scoring", "dbff.evaluation.ablation",
             "dbff.downstream.costmap", "dbff.downstream.clustering")
"""Modules that load trained checkpoints to run them: none may pull in the trainer (Lightning)."""


def _import_alone(module: str) -> tuple[str, int, str]:
    check = f"import {module}, sys; sys.exit(3 if 'lightning' in sys.modules else 0)"
    r = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, timeout=300)
    return module, r.returncode, r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""


@pytest.mark.slow
def test_every_module_imports_alone_and_inference_without_lightning():
    assert len(MODULES) > 30 and "dbff.sources.rosbag" in MODULES and "dbff.models.bayes" in MODULES
    with ThreadPoolExecutor(2) as ex:
        results = list(ex.map(_import_alone, MODULES))
    failed = {m: err for m, rc, err in results if rc not in (0, 3)}
    assert not failed, failed
    with_lightning = {m for m, rc, _ in results if rc == 3}
    assert not with_lightning & set(INFERENCE), sorted(with_lightning & set(INFERENCE))
    assert "dbff.training.loop" in with_lightning and "dbff.training" not in with_lightning  # the check itself can see Lightning


def test_the_readme_layout_names_every_module():
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    layout = readme.split("## Layout", 1)[1].split("```")[1]
    root = Path(dbff.__file__).parent
    files = sorted(p.relative_to(root) for p in root.rglob("*.py"))
    missing = [str(f) for f in files if f.name != "__init__.py" and f.name not in layout]
    assert not missing, f"README layout leaves out {missing}"
    for folder in sorted({f.parent for f in files if f.parent != Path(".")}):
        assert f"{folder.name}/" in layout, folder


def test_the_package_cites_no_file_it_does_not_ship():
    from pathlib import Path

    root = Path(dbff.__file__).parent
    cites = [str(p.relative_to(root)) for p in sorted(root.rglob("*")) if p.suffix in (".py", ".yaml")
             if "REFERENCE.md" in p.read_text() or "shared/" in p.read_text()]
    assert not cites, cites


def _dbff_imports(path) -> set[str]:
    """Every dbff module a source file imports, at any level (TYPE_CHECKING and function bodies too)."""
    import ast

    tree = ast.parse(path.read_text())
    names = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    names |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    return {n for n in names if n.startswith("dbff")}


@pytest.mark.parametrize("module, forbidden", [
    ("dataset/store.py", ("dbff.fusion", "dbff.training", "dbff.models")),
    ("dataset/location.py", ("dbff.fusion", "dbff.dataset.store")),
    ("layers.py", ("dbff.",)),
    ("settings.py", ("dbff.fusion", "dbff.training", "dbff.models", "dbff.dataset.torch_dataset")),
    ("sections.py", ("dbff.fusion", "dbff.training", "dbff.models", "dbff.dataset")),
])
def test_lower_layers_do_not_import_the_stages_above_them(module, forbidden):
    from pathlib import Path

    imports = _dbff_imports(Path(dbff.__file__).parent / module)
    bad = sorted(n for n in imports if n.startswith(forbidden))
    assert not bad, f"{module} imports {bad}"
    if module == "dataset/store.py":
        assert "dbff.layers" in imports  # the check reads the imports it claims to (its schema comes from there)


def _resolves(ref: str) -> bool:
    """``dbff.a.b.Name`` names a module and, below it, attributes that exist."""
    import importlib

    parts = ref.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        try:
            for name in parts[k:]:
                obj = getattr(obj, name)
        except AttributeError:
            return False
        return True
    return False


@pytest.mark.slow
def test_every_dotted_name_in_the_readme_and_the_docstrings_exists():
    """After the move into subpackages, no text may point at a module or class that is not there."""
    import re
    from pathlib import Path

    root = Path(dbff.__file__).parent
    texts = {"README.md": (root.parents[1] / "README.md").read_text()}
    texts.update({str(p.relative_to(root)): p.read_text() for p in root.rglob("*.py")})
    refs = {(where, m.group(1).rstrip(".")) for where, text in texts.items()
            for m in re.finditer(r"(?<![\w/.])(dbff(?:\.[A-Za-z_]\w*)+)", text)}
    assert len(refs) > 100
    missing = sorted((where, ref) for where, ref in refs if not _resolves(ref))
    assert not missing, missing
    assert not _resolves("dbff.fusion.pairs.generate")  # the check can fail: that function moved


def test_no_module_over_500_lines_and_no_function_over_60_outside_the_cli():
    """The house rule: a module a newcomer can read in one sitting, a function on one screen."""
    import ast
    from pathlib import Path

    root = Path(dbff.__file__).parent
    long_modules, long_functions = [], []
    for p in sorted(root.rglob("*.py")):
        if p.name == "cli.py":  # one command per function, each a table of typer options
            continue
        text = p.read_text()
        if len(text.splitlines()) > 500:
            long_modules.append(str(p.relative_to(root)))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 60:
                long_functions.append(f"{p.relative_to(root)}:{node.name} ({node.end_lineno - node.lineno + 1})")
    assert not long_modules and not long_functions, (long_modules, long_functions)

"""The package's layout: data flows one way between the subpackages, every public name exists."""

import ast
import importlib
import pkgutil
from pathlib import Path

import deepleng_ctrl

PACKAGE = Path(deepleng_ctrl.__file__).parent

# the pipeline, in order: a subpackage may import from itself, the shared top-level modules
# and the ones before it, never from one after it (estimation feeds control, so it comes first)
ORDER = ("model", "planning", "estimation", "control", "sim", "studies", "viz", "cli")
SHARED = {"trajectory", "rotations", "io", "checks"}
# the lazy imports that studies make of viz (figures and playback pages of a study's runs)
ALLOWED_LATER = {("studies", "viz")}


def _imports(path: Path):
    """(line, imported top-level subpackage or module of deepleng_ctrl) of every import in ``path``."""
    rel = path.relative_to(PACKAGE)
    here = rel.parts[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(here[:len(here) - node.level + 1])
                parts = base + (node.module.split(".") if node.module else [])
                names = [a.name for a in node.names] if not parts else [None]
                for name in names:
                    target = parts[0] if parts else name
                    if target:
                        yield node.lineno, target
            elif node.module and node.module.startswith("deepleng_ctrl."):
                yield node.lineno, node.module.split(".")[1]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("deepleng_ctrl."):
                    yield node.lineno, a.name.split(".")[1]


def test_data_flows_one_way_between_subpackages():
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if len(rel.parts) < 2:
            continue
        src = rel.parts[0]
        for line, target in _imports(path):
            if target in SHARED or target == src or target not in ORDER or (src, target) in ALLOWED_LATER:
                continue
            if ORDER.index(target) > ORDER.index(src):
                bad.append(f"{rel}:{line} imports {target} (after {src} in the pipeline)")
    assert not bad, "imports against the data flow:\n" + "\n".join(bad)


def test_shared_modules_import_no_subpackage():
    for name in SHARED:
        targets = {t for _, t in _imports(PACKAGE / f"{name}.py")}
        assert targets <= SHARED, f"{name}.py imports {sorted(targets - SHARED)}"


def test_top_level_holds_at_most_six_modules():
    modules = sorted(p.name for p in PACKAGE.glob("*.py") if p.name != "__init__.py")
    assert len(modules) <= 6, modules


def test_every_public_name_exists():
    missing = []
    for info in pkgutil.walk_packages(deepleng_ctrl.__path__, "deepleng_ctrl."):
        module = importlib.import_module(info.name)
        missing += [f"{info.name}.{n}" for n in getattr(module, "__all__", []) if not hasattr(module, n)]
    assert not missing, f"names in __all__ that do not exist: {missing}"


def test_the_packaged_urdf_is_the_repositorys():
    """``load_vehicle()`` reads the copy inside the package (so that an installed wheel has
    it); it must stay byte for byte the repository's ``urdf/deepleng.urdf``."""
    repo = PACKAGE.parent / "urdf" / "deepleng.urdf"
    packaged = PACKAGE / "data" / "deepleng.urdf"
    assert packaged.read_bytes() == repo.read_bytes(), "copy urdf/deepleng.urdf to deepleng_ctrl/data/"

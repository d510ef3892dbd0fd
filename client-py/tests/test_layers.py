"""The package's layering (README, "Package map"): a module imports only modules of its own layer
or of layers below, and no two parts of the package import each other. Every import counts,
module-level, lazy (inside a function) or for type checking alike."""

import ast
from pathlib import Path

import policystop

PACKAGE = Path(policystop.__file__).resolve().parent
# bottom to top, as the README's table lists them
LAYERS = [
    {"horizon", "progress", "v1"},
    {"data"},
    {"envs"},
    {"experts"},
    {"policy"},
    {"collect", "sim_benchmark"},
    {"bundle"},
    {"detectors"},
    {"calibrate"},
    {"client"},
    {"serve"},
    {"metrics"},
    {"figures"},
    {"evaluate", "paper_reference"},
    {"guard"},
    {"benchmark"},
    {"commands"},
    {"cli"},
]
LAYER = {part: i for i, parts in enumerate(LAYERS) for part in parts}


def part_of(module: str) -> str:
    """policystop.detectors.base -> detectors; policystop -> ''."""
    return module.split(".")[1] if "." in module else ""


def imports() -> dict[str, set[str]]:
    """Each top-level part of the package -> the other parts it imports."""
    found: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        is_package = parts[-1] == "__init__"
        module = ".".join(("policystop", *(parts[:-1] if is_package else parts)))
        package = module if is_package else module.rsplit(".", 1)[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                targets.add(base)
                if base == "policystop":  # from policystop import client
                    targets |= {f"policystop.{alias.name}" for alias in node.names}
        part = part_of(module)
        found.setdefault(part, set()).update(
            part_of(t) for t in targets if t.startswith("policystop.") and part_of(t) != part)
    found.pop("", None)
    return found


def test_every_part_of_the_package_has_a_layer():
    assert set(imports()) - set(LAYER) == set()


def test_no_module_imports_a_layer_above_its_own():
    upward = sorted(f"{part} -> {other}" for part, others in imports().items()
                    for other in others if LAYER[other] > LAYER[part])
    assert upward == []


def test_no_two_parts_import_each_other():
    found = imports()
    mutual = sorted(f"{a} <-> {b}" for a, others in found.items() for b in others
                    if a < b and a in found.get(b, set()))
    assert mutual == []

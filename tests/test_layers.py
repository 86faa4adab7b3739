"""The layers of DESIGN.md, read off the source: imports only go down.

Every import statement of core/ (the package `skel`) is resolved to the part it reaches (its
first folder or module under core/); a part may import only the parts of lower layers. No part
of the library imports `skel.synth`, the study (`skel_study`), the add-on or bpy; the study and
the add-on never import the library under the folder's name (`core`).
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ROOT / "core"

# Lower numbers are lower layers. synth (the generators) is above the library, which never
# imports it; cli is the top but for batch, which runs cli's commands.
LAYER = {"errors": 0, "types": 1, "geometry": 1, "io": 2, "nrsfm": 3, "mri": 3, "track": 3,
         "mocap": 4, "cameras": 4, "pipeline": 5, "synth": 6, "cli": 7, "batch": 8,
         "__init__": 1}   # skel/__init__.py: the version and SkelError
FOREIGN = ("bpy", "skel_study", "skel_addon", "core", "sample_scenes")


def imports(path: Path, package: list[str], root: Path = CORE):
    """``(line, target)`` of each import in ``path``: ``target`` is a dotted module name,
    absolute (``numpy.linalg``) or, for Skel's own modules, ``skel.<part>...`` (``root`` is the
    folder of ``skel``; a name that is not a module there is taken from its package)."""
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                yield node.lineno, node.module
                continue
            if node.level - 1 > len(package):
                yield node.lineno, "<above the package root>"
                continue
            base = package[:len(package) - (node.level - 1)]
            if node.module:
                yield node.lineno, ".".join(["skel", *base, *node.module.split(".")])
                continue
            for alias in node.names:
                module = root.joinpath(*base, alias.name)
                is_module = module.with_suffix(".py").is_file() or module.is_dir()
                yield node.lineno, ".".join(["skel", *base, *([alias.name] * is_module)])


def core_modules():
    for path in sorted(CORE.rglob("*.py")):
        parts = list(path.relative_to(CORE).with_suffix("").parts)
        package = parts[:-1]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield path, (parts[0] if parts else "__init__"), package


def violations(path: Path, part: str, package: list[str]) -> list[str]:
    """The imports of one module of part ``part`` that break the layers, one line each."""
    bad = []
    shown = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    for line, target in imports(path, package):
        where = f"{shown}:{line} imports {target}"
        top = target.split(".")[0]
        if top in FOREIGN:
            bad.append(where)
        elif top == "skel":
            reached = target.split(".")[1] if "." in target else "__init__"
            if reached == part:
                continue
            if reached not in LAYER:
                bad.append(f"{where} (no such part)")
            elif reached == "synth" and part != "synth":
                bad.append(f"{where} (the library never imports the generators)")
            elif LAYER[reached] >= LAYER[part]:
                bad.append(f"{where} (layer {LAYER[part]} -> {LAYER[reached]})")
        elif target.startswith("<"):
            bad.append(where)
    return bad


def test_the_library_imports_only_lower_layers_and_never_synth_the_study_or_blender():
    bad = []
    for path, part, package in core_modules():
        assert part in LAYER, f"{path}: part {part!r} has no layer in this test"
        bad += violations(path, part, package)
    assert not bad, "imports that break the layers:\n" + "\n".join(bad)


def test_the_checker_sees_an_upward_import(tmp_path):
    # The rule above must be able to fail: an io module importing pipeline, the generators, a
    # part that does not exist, bpy or the study is caught; its own part and lower ones are not.
    module = tmp_path / "bad.py"
    module.write_text("from ..pipeline.chains import read_study\nfrom .npz import x\n"
                      "from ..geometry import y\nfrom ..synth import z\nfrom ..nowhere import w\n"
                      "import bpy\nimport skel_study\nimport numpy\n")
    targets = [t for _, t in imports(module, ["io"])]
    assert targets == ["skel.pipeline.chains", "skel.io.npz", "skel.geometry", "skel.synth",
                       "skel.nowhere", "bpy", "skel_study", "numpy"]
    found = violations(module, "io", ["io"])
    assert [entry.split(":")[1].split()[0] for entry in found] == ["1", "4", "5", "6", "7"]
    assert found[0].endswith("(layer 2 -> 5)")
    assert found[1].endswith("(the library never imports the generators)")
    assert found[2].endswith("(no such part)")


@pytest.mark.parametrize("folder", ["sample_scenes", "tests", "bench", "skel_addon"])
def test_no_code_imports_the_library_by_its_folder_name(folder):
    # `core` is the folder; the package is `skel` (two names would load every module twice).
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for line, target in imports(path, []):
            if target and target.split(".")[0] == "core":
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    assert not bad, "\n".join(bad)


def test_the_add_on_reaches_the_library_only_relatively_and_never_the_study():
    # Inside Blender the library is the extension's own copy, `<extension>.core`.
    bad = []
    for path in sorted((ROOT / "skel_addon").rglob("*.py")):
        for line, target in imports(path, ["skel_addon"]):
            if target.split(".")[0] in ("skel", "skel_study") and \
                    not target.startswith(("skel.skel_addon", "skel.core")):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    assert not bad, "\n".join(bad)


def test_the_package_list_of_pyproject_is_every_folder_of_core_and_sample_scenes():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]
    mapping = config["setuptools"]["package-dir"]
    assert mapping == {"skel": "core", "skel_study": "sample_scenes"}
    found = set()
    for name, folder in mapping.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join([name, *parts]))
    assert set(config["setuptools"]["packages"]) == found

"""Security by inspection of the source: no pickle, no shell, no eval, nothing executed from a
path, and an extension manifest that asks only for file access."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted(p for folder in ("core", "skel_addon", "sample_scenes", "bench", "tests")
                 for p in (ROOT / folder).rglob("*.py")) + [ROOT / "build.py", ROOT / "__init__.py"]
UNSAFE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "joblib", "shelve", "marshal"}


def _calls(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            owner = func.value.id if isinstance(func, ast.Attribute) and \
                isinstance(func.value, ast.Name) else ""
            yield node, owner, name


def _keyword(node, name):
    return next((k.value for k in node.keywords if k.arg == name), None)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_source_has_no_pickle_shell_or_eval(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            assert not {a.name.split(".")[0] for a in node.names} & UNSAFE_MODULES, path
        if isinstance(node, ast.ImportFrom):
            assert (node.module or "").split(".")[0] not in UNSAFE_MODULES, path
    for node, owner, name in _calls(tree):
        where = f"{path.relative_to(ROOT)}:{node.lineno}"
        assert name not in ("eval", "exec") or owner, f"{where}: {name}()"
        assert (owner, name) not in (("os", "system"), ("os", "popen")), f"{where}: os.{name}"
        shell = _keyword(node, "shell")
        assert not (isinstance(shell, ast.Constant) and shell.value), f"{where}: shell=True"
        if owner in ("np", "numpy") and name == "load":
            flag = _keyword(node, "allow_pickle")
            assert isinstance(flag, ast.Constant) and flag.value is False, \
                f"{where}: np.load without allow_pickle=False"


def test_the_extension_asks_only_for_file_access():
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert set(manifest.get("permissions", {})) == {"files"}


def test_subprocesses_run_argument_lists_not_strings():
    """Every subprocess call passes a list (no shell parsing of paths that came from files)."""
    for path in SOURCES:
        tree = ast.parse(path.read_text())
        for node, owner, name in _calls(tree):
            if owner == "subprocess" and name in ("run", "Popen", "call", "check_call",
                                                  "check_output") and node.args:
                assert not isinstance(node.args[0], (ast.Constant, ast.JoinedStr)), \
                    f"{path.relative_to(ROOT)}:{node.lineno}: a command string"

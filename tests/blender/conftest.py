"""Fixtures for the Blender suite: the extension built, installed and enabled under the bpy wheel.

Blender reads BLENDER_USER_RESOURCES once, at the first `import bpy`, so nothing in this suite
imports bpy at module level: the session fixture `bpy` sets the variable to a temporary folder
first (the user's own Blender set-up is never touched), then imports it. A missing bpy is an
ImportError, a failure: this suite never skips for want of Blender.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ADDON = "bl_ext.user_default.skel"
HERE = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    """Every test of this folder is marked `blender` (`make test-fast` leaves them out: the
    suite builds and installs the extension, about 5 minutes on 2 cores)."""
    for item in items:
        if HERE in Path(item.path).resolve().parents:
            item.add_marker(pytest.mark.blender)


@pytest.fixture(scope="session")
def blender_ext() -> tuple[Path, Path]:
    """Blender's extension tool and its list of valid tags, as shipped inside the bpy wheel
    (found without importing bpy)."""
    spec = importlib.util.find_spec("bpy")
    assert spec is not None, f"the bpy module is not installed for {sys.executable}"
    scripts = sorted(Path(next(iter(spec.submodule_search_locations))).glob("*/scripts"))
    assert scripts, "Blender's scripts folder not found inside the bpy module"
    tool = scripts[-1] / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    tags = scripts[-1] / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    assert tool.is_file() and tags.is_file(), f"blender_ext.py or tags.py missing in {scripts}"
    return tool, tags


@pytest.fixture(scope="session")
def blender_user(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("blender_user")


@pytest.fixture(scope="session")
def bpy(blender_user):
    """The bpy module, started with a temporary user folder."""
    if "bpy" in sys.modules:
        pytest.fail("bpy was imported before the Blender fixtures could set "
                    "BLENDER_USER_RESOURCES; import it only through the `bpy` fixture")
    os.environ["BLENDER_USER_RESOURCES"] = str(blender_user)
    import bpy as module

    return module


@pytest.fixture(scope="session")
def fcurves(bpy):
    """``fcurves(id_block)``: the F-curves animating an ID, wherever this Blender keeps them:
    the channelbag of its Action slot (slotted Actions, 4.4+; the only place in 5.x), or the
    legacy ``Action.fcurves`` (4.2-4.3, which have no slots)."""
    layered = hasattr(bpy.types, "ActionSlot")

    def of(id_block):
        anim = id_block.animation_data
        assert anim is not None and anim.action is not None, f"{id_block.name} has no Action"
        if not layered:
            return anim.action.fcurves
        from bpy_extras.anim_utils import action_get_channelbag_for_slot

        assert anim.action_slot is not None, f"{id_block.name} has an Action but no slot"
        return action_get_channelbag_for_slot(anim.action, anim.action_slot).fcurves

    return of


@pytest.fixture(scope="session")
def extension_zip(tmp_path_factory) -> Path:
    """The linux-x64 zip, built by build.py as a user would (reusing build/wheels)."""
    out = tmp_path_factory.mktemp("dist")
    run = subprocess.run([sys.executable, str(ROOT / "build.py"), "--out", str(out),
                          "--platforms", "linux-x64"], capture_output=True, text=True)
    assert run.returncode == 0, f"build.py failed:\n{run.stdout}\n{run.stderr}"
    zips = sorted(out.glob("skel-*-linux_x64.zip"))
    assert len(zips) == 1, f"expected one linux-x64 zip in {out}, found {zips}"
    return zips[0]


@pytest.fixture(scope="session")
def addon(bpy, extension_zip):
    """The extension installed with Blender's own installer and enabled: its root module."""
    result = bpy.ops.extensions.package_install_files(
        filepath=str(extension_zip), repo="user_default", enable_on_install=True)
    assert result == {'FINISHED'}
    assert ADDON in bpy.context.preferences.addons, "the extension is installed but not enabled"
    assert hasattr(bpy.types.Scene, "skel"), "enabled, but Scene.skel is not registered"
    return sys.modules[ADDON]


@pytest.fixture(autouse=True)
def fresh_scene(bpy, addon):
    """Every test starts from, and leaves, Blender's factory start-up file."""
    _reset(bpy)
    yield
    _reset(bpy)


def _reset(bpy):
    bpy.ops.wm.read_homefile(app_template="")
    # Loading the home file keeps add-ons enabled (checked with bpy 5.0.1); a test that
    # disabled the extension gets it back here rather than breaking the tests after it.
    if not hasattr(bpy.types.Scene, "skel"):
        bpy.ops.preferences.addon_enable(module=ADDON)

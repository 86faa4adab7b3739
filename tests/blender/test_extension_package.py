"""The extension as a user gets it: the zip, Blender's installer, registration."""

from __future__ import annotations

import subprocess
import sys
import zipfile

from pathlib import Path

ADDON = "bl_ext.user_default.skel"
ROOT = Path(__file__).resolve().parents[2]


def test_zip_passes_blenders_validator(extension_zip, blender_ext):
    tool, tags = blender_ext
    run = subprocess.run([sys.executable, str(tool), "validate", "--valid-tags", str(tags),
                          str(extension_zip)],
                         capture_output=True, text=True)
    assert run.returncode == 0 and "error" not in run.stdout.lower(), run.stdout + run.stderr


def test_zip_bundles_each_pinned_wheel_once_and_not_numpy(extension_zip):
    import importlib.util

    spec = importlib.util.spec_from_file_location("skel_build", ROOT / "build.py")
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    names = zipfile.ZipFile(extension_zip).namelist()
    wheels = sorted(n for n in names if n.startswith("wheels/"))
    stems = sorted(n.split("/")[1].split("-")[0].lower() for n in wheels)
    expected = sorted(d.replace("-", "_").lower() for d in build.ADDON_WHEELS)
    assert stems == expected, wheels                            # one of each, no duplicates
    for wheel in wheels:
        name, version = wheel.split("/")[1].split("-")[:2]
        assert build.pinned_versions()[next(
            d for d in build.ADDON_WHEELS if d.replace("-", "_").lower() == name.lower())] \
            == version, wheel
        assert wheel.endswith(("-none-any.whl", "x86_64.whl")), wheel   # linux-x64 or pure
    assert not [n for n in names if "numpy" in n.lower()]


def test_zip_holds_only_the_addon(extension_zip):
    names = zipfile.ZipFile(extension_zip).namelist()
    top = {n.split("/", 1)[0] for n in names}
    assert top == {"__init__.py", "blender_manifest.toml", "core", "skel_addon", "wheels"}, top
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]


def test_installed_extension_is_enabled_with_its_settings(bpy, addon):
    assert ADDON in bpy.context.preferences.addons
    assert isinstance(bpy.context.scene.skel, bpy.types.PropertyGroup)
    assert bpy.context.scene.skel.up_axis == 'Z'
    assert bpy.ops.skel.import_markers.idname() == "SKEL_OT_import_markers"
    assert bpy.types.SKEL_PT_main.bl_category == "Skel"


def test_blender_installs_the_bundled_wheel(bpy, addon, blender_user):
    site = blender_user / "extensions" / ".local" / "lib" / "python3.11" / "site-packages"
    assert (site / "ezc3d" / "__init__.py").is_file(), f"ezc3d not installed into {site}"


def test_registering_twice_is_refused_and_unregister_mirrors(bpy, addon, capfd):
    settings_type = type(bpy.context.scene.skel)
    addon.register()  # already registered by the installer: must change nothing
    assert "already registered" in capfd.readouterr().err
    assert type(bpy.context.scene.skel) is settings_type
    assert bpy.ops.skel.import_markers.poll()

    addon.unregister()
    try:
        assert not hasattr(bpy.types.Scene, "skel")
        assert not hasattr(bpy.types, "SKEL_PT_main")
        assert not hasattr(bpy.types, "SKEL_OT_import_markers")
        addon.unregister()  # a second unregister is a no-op too
    finally:
        addon.register()
    assert hasattr(bpy.types.Scene, "skel") and hasattr(bpy.types, "SKEL_PT_main")


class _Layout:
    """Stands in for bpy.types.UILayout (there is no UI headless); records what is drawn and
    checks that every property and operator drawn exists."""

    def __init__(self, bpy, log):
        self.bpy, self.log, self.operator_context = bpy, log, 'INVOKE_DEFAULT'

    def panel(self, idname, default_closed=False):
        self.log.append(("section", idname))
        return _Layout(self.bpy, self.log), _Layout(self.bpy, self.log)

    def label(self, text="", icon='NONE'):
        self.log.append(("label", text))

    def prop(self, data, name, **_):
        assert name in data.bl_rna.properties, name
        self.log.append(("prop", name))

    def operator(self, idname, **_):
        category, name = idname.split(".")
        getattr(getattr(self.bpy.ops, category), name).get_rna_type()  # raises if unknown
        self.log.append(("operator", idname, self.operator_context))
        return type("Props", (), {})()

    def operator_menu_enum(self, idname, prop, **_):
        self.operator(idname)
        category, name = idname.split(".")
        assert prop in getattr(getattr(self.bpy.ops, category), name).get_rna_type().properties

    def row(self, **_):
        return self

    def separator(self, **_):
        pass


def test_panel_draws_every_section_with_its_operators(bpy, addon):
    from types import SimpleNamespace

    for marker_path, extra in (("", []), ("/data/trial.c3d", ["EXEC_DEFAULT"])):
        bpy.context.scene.skel.marker_path = marker_path
        bpy.context.scene.skel.status = "done" if marker_path else ""
        log = []
        bpy.types.SKEL_PT_main.draw(SimpleNamespace(layout=_Layout(bpy, log)), bpy.context)
        assert [e[1] for e in log if e[0] == "section"] == [
            "skel_mri", "skel_markers", "skel_chains", "skel_markerless", "skel_render"]
        operators = [e for e in log if e[0] == "operator"]
        assert {e[1] for e in operators} == {
            "skel.import_meshes", "skel.import_markers", "skel.import_chains",
            "skel.knee_flexion_sample", "skel.import_shapes", "skel.render_video",
            "skel.run_mri", "skel.write_sample_data", "skel.shapes_sample", "skel.build_chains"}
        markers = [e[2] for e in operators if e[1] == "skel.import_markers"]
        assert markers == ["INVOKE_DEFAULT"] + extra
        assert {"up_axis", "marker_size", "method", "engine", "views", "video_overwrite",
                "mri_subject",
                "mri_template_scan", "mri_template_labels", "mri_out", "mri_mirror",
                "chain_trial", "chain_mri", "chain_thigh", "chain_shank", "chain_out"} <= {
            e[1] for e in log if e[0] == "prop"}


def test_every_operator_has_a_tooltip(bpy, addon):
    import importlib

    operators = importlib.import_module(f"{ADDON}.skel_addon.operators")
    for cls in operators.CLASSES:
        assert cls.__doc__ and cls.__doc__.strip(), cls.__name__


def test_disable_and_enable_again_without_errors(bpy, addon):
    bpy.ops.preferences.addon_disable(module=ADDON)
    assert not hasattr(bpy.types.Scene, "skel")
    bpy.ops.preferences.addon_enable(module=ADDON)
    assert hasattr(bpy.types.Scene, "skel") and bpy.ops.skel.import_chains.poll()


# What a Blender has of its own: the bpy wheel's modules and its dependencies (numpy,
# requests, Cython, zstandard and theirs), by import name.
BLENDER_SHIPS = {"bpy", "bpy_extras", "mathutils", "bmesh", "gpu", "numpy", "requests",
                 "certifi", "charset_normalizer", "idna", "urllib3", "zstandard", "Cython"}


def test_every_module_in_the_zip_imports_only_what_blender_or_a_bundled_wheel_has(
        extension_zip):
    """Read statically, every import in the zip's Python (at the top or inside a function) is
    the standard library, Blender's own, the add-on itself, or a package of a wheel in the
    zip: nothing that works only where the project's venv is."""
    import ast
    import io

    archive = zipfile.ZipFile(extension_zip)
    bundled = set()
    for name in (n for n in archive.namelist() if n.startswith("wheels/")):
        with zipfile.ZipFile(io.BytesIO(archive.read(name))) as wheel:
            bundled |= {p.split("/")[0].removesuffix(".py") for p in wheel.namelist()
                        if not p.split("/")[0].endswith((".dist-info", ".data", ".libs"))}
    allowed = set(sys.stdlib_module_names) | BLENDER_SHIPS | bundled
    foreign = []
    for name in (n for n in archive.namelist() if n.endswith(".py")):
        for node in ast.walk(ast.parse(archive.read(name))):
            if isinstance(node, ast.Import):
                tops = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                tops = [node.module.split(".")[0]]
            else:
                continue
            foreign += [f"{name}:{node.lineno} {top}" for top in tops
                        if top not in allowed and top != "__future__"]
    assert {"scipy", "skimage", "trimesh", "nibabel", "pydicom", "ezc3d"} <= bundled, bundled
    assert not foreign, foreign


def test_the_zip_imports_only_blender_its_wheels_and_the_standard_library(extension_zip):
    """Every module in the zip (its own code; the wheels excluded) imports only what a Blender
    ships (bpy and friends, numpy), what build.py bundles, the standard library, or itself:
    no cv2 or tomli_w, whose stages stay out of the zip (blender_manifest.toml)."""
    import ast
    import importlib.util
    import zipfile

    spec = importlib.util.spec_from_file_location("build", ROOT / "build.py")
    build = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build)
    # distribution names -> the names they import
    bundled = {{"scikit-image": "skimage", "lazy-loader": "lazy_loader",
                "typing-extensions": "typing_extensions", "simpleitk": "SimpleITK"}.get(d, d)
               for d in build.ADDON_WHEELS}
    blender = {"bpy", "bpy_extras", "mathutils", "bmesh", "gpu", "addon_utils", "bl_ui",
               "numpy"}
    allowed = bundled | blender | set(sys.stdlib_module_names)
    found = {}
    with zipfile.ZipFile(extension_zip) as z:
        for name in z.namelist():
            if not name.endswith(".py") or name.startswith("wheels/"):
                continue
            for node in ast.walk(ast.parse(z.read(name))):
                if isinstance(node, ast.Import):
                    mods = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0:
                    mods = [node.module]
                else:
                    continue
                for mod in mods:
                    top = mod.split(".")[0]
                    if top not in allowed:
                        found.setdefault(top, []).append(name)
    assert not found, found

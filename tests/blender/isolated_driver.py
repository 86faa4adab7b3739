"""Every Skel operator, run the way a user meets it: the extension zip installed into a fresh
Blender user folder, in a Python that has only what Blender ships.

Run by tests/blender/test_isolated_operators.py with the interpreter it builds (a venv whose
only third-party packages are the bpy wheel and its own dependencies), not by pytest itself:

    python isolated_driver.py USER_FOLDER ZIP INPUTS.json RESULTS.json {use,missing}

``use`` runs every operator on the user's files of INPUTS.json and on bad files; ``missing``
first hides the modules the zip bundles (as a zip for another platform would), so each
operator must end in one report line that names the module and leave the scene as it was.
RESULTS.json maps each case to "ok" or to what went wrong.
"""

from __future__ import annotations

import importlib.abc
import json
import os
import sys
import time
import traceback
from pathlib import Path
from types import SimpleNamespace

ADDON = "bl_ext.user_default.skel"
BUNDLED = ("ezc3d", "scipy", "skimage", "lazy_loader", "trimesh", "nibabel", "packaging",
           "typing_extensions", "pydicom")
KINDS = ("objects", "meshes", "collections", "actions", "materials", "node_groups", "cameras",
         "lights", "worlds", "images", "scenes")


class Hidden(importlib.abc.MetaPathFinder):
    """Refuses the bundled modules, as in a Blender whose zip lacks them."""

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BUNDLED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


user, zip_path, inputs_path, results_path, mode = sys.argv[1:6]
if mode == "missing":
    sys.meta_path.insert(0, Hidden())
os.environ["BLENDER_USER_RESOURCES"] = user
import bpy  # noqa: E402

files = json.loads(Path(inputs_path).read_text())
work = Path(files["work"]) / mode
work.mkdir(parents=True, exist_ok=True)
ops = bpy.ops.skel
CASES = {}


def case(fn):
    CASES[fn.__name__] = fn
    return fn


def counts() -> dict[str, list[int]]:
    """Which data-blocks there are, by kind (session_uid: the same block, not only as many)."""
    return {kind: sorted(b.session_uid for b in getattr(bpy.data, kind)) for kind in KINDS}


def run(op, **props):
    """``(result, error text or None)`` of one operator call, as a script sees it: an operator
    that reports an error and cancels raises RuntimeError in bpy.ops."""
    try:
        return op(**props), None
    except RuntimeError as exc:
        return {'CANCELLED'}, str(exc)


def finished(op, **props):
    result, error = run(op, **props)
    assert result == {'FINISHED'} and error is None, f"{op.idname()}: {result} {error}"


def clean_error(op, *needles, **props):
    """The operator fails with one report line that holds every needle, and adds nothing."""
    before = counts()
    result, error = run(op, **props)
    assert error is not None, f"{op.idname()} did not fail: {result}"
    text = error.strip()
    assert "Traceback" not in text and "\n" not in text, f"not one line: {error!r}"
    assert text.startswith("Error: "), error
    for needle in needles:
        assert needle in text, f"{needle!r} not in {text!r}"
    assert counts() == before, f"the scene changed: {before} -> {counts()}"
    return text


def collection_of(prefix: str):
    found = [c for c in bpy.data.collections if c.name.startswith(prefix)]
    assert len(found) == 1, f"expected one collection named {prefix}*, got {found}"
    return found[0]


def settings():
    return bpy.context.scene.skel


def preferences():
    return bpy.context.preferences.addons[ADDON].preferences


class Layout:
    """Stands in for a UILayout (there is none headless): records the operators drawn."""

    def __init__(self, log):
        self.log, self.operator_context = log, 'INVOKE_DEFAULT'

    def panel(self, idname, default_closed=False):
        return Layout(self.log), Layout(self.log)

    def operator(self, idname, **_):
        self.log.append(idname)
        return SimpleNamespace()

    def operator_menu_enum(self, idname, prop, **_):
        self.log.append(idname)

    def row(self, **_):
        return self

    def label(self, **_):
        pass

    def prop(self, *_, **__):
        pass

    def separator(self, **_):
        pass


def drawn(draw) -> list[str]:
    log = []
    draw(SimpleNamespace(layout=Layout(log)), bpy.context)
    return log


def check_markers(path, expected):
    finished(ops.import_markers, filepath=path)
    collection = collection_of(Path(path).stem)
    empties = [o for o in collection.all_objects if o.type == 'EMPTY' and o.parent]
    assert len(empties) == expected["n_markers"], (len(empties), expected)
    assert all(o.animation_data and o.animation_data.action for o in empties)
    scene = bpy.context.scene
    assert scene.frame_end - scene.frame_start + 1 == expected["n_frames"], \
        (scene.frame_start, scene.frame_end, expected)


def chain_roots():
    return [o for o in bpy.context.scene.objects if o.get("skel_kind") == "chain_study"]


def check_chains(methods):
    roots = chain_roots()
    assert len(roots) == 1, roots
    root = roots[0]
    assert list(root["skel_methods"]) == list(methods), list(root["skel_methods"])
    meshes = [o for o in root.children_recursive if o.type == 'MESH']
    assert meshes and all(len(o.data.vertices) > 100 for o in meshes), meshes
    keyed = [o for o in root.children_recursive if o.animation_data and o.animation_data.action]
    assert len(keyed) >= 2 * 5, f"expected the 5 keyed links of 2 segments, got {len(keyed)}"
    return root


def check_mri(subject, out):
    collection = collection_of(f"MRI {Path(subject).stem}")
    names = {o.name for o in collection.objects}
    assert {"femur", "tibia", "patella", "femoral_cartilage", "tibial_cartilage"} <= names, names
    femur = bpy.data.objects["femur"]
    assert 0.03 < max(femur.dimensions) < 0.2, femur.dimensions   # metres in Blender
    for name in ("labels.nii.gz", "thickness.csv", "femur.ply"):
        assert (Path(out) / name).is_file(), f"{name} not in {out}"


def set_mri(subject, out, *, template=True):
    s = settings()
    s.mri_subject = str(subject)
    s.mri_template_scan = files["template"] if template else ""
    s.mri_template_labels = files["labels"] if template else ""
    s.mri_out = str(out)


# -- every operator on the user's files -------------------------------------------------------

@case
def isolation():
    """Nothing of the project's venv is importable; the bundled modules come from the
    extension's own site-packages in the Blender user folder."""
    for name in ("pytest", "cv2", "matplotlib", "core", "skel", "skel_study", "skel_addon",
                 "hypothesis", "PIL"):
        try:
            __import__(name)
        except ImportError:
            continue
        raise AssertionError(f"{name} is importable: the environment is not Blender's alone")
    if mode == "use":
        import scipy
        import skimage
        import trimesh

        for module in (scipy, skimage, trimesh):
            assert module.__file__.startswith(user), f"{module.__name__} from {module.__file__}"


@case
def panel_and_menus_draw_operators_that_run():
    panel = drawn(bpy.types.SKEL_PT_main.draw)
    menu = drawn(sys.modules[f"{ADDON}.skel_addon.operators"].menu_import)
    prefs = drawn(type(preferences()).draw)
    assert len(menu) == 4 and set(menu) <= set(panel), (menu, panel)
    for idname in sorted(set(panel) | set(menu) | set(prefs)):
        category, name = idname.split(".")
        op = getattr(getattr(bpy.ops, category), name)
        assert op.poll(), f"{idname} is greyed out in the installed extension"


@case
def import_markers_c3d():
    check_markers(files["c3d"], files["c3d_expected"])


@case
def import_markers_trc():
    check_markers(files["trc"], files["trc_expected"])


@case
def import_meshes_ply_stl_obj():
    folder = Path(files["meshes"]["folder"])
    names = list(files["meshes"]["vertices"])
    finished(ops.import_meshes, directory=str(folder), files=[{"name": n} for n in names])
    collection = collection_of("Meshes")
    got = {o.name: len(o.data.vertices) for o in collection.objects}
    assert got == {Path(n).stem: v for n, v in files["meshes"]["vertices"].items()}, got


@case
def import_chains_and_set_method():
    finished(ops.import_chains, filepath=files["chains"])
    root = check_chains(files["chains_methods"])
    bone = next(o for o in root.children_recursive if o.type == 'MESH')
    scene = bpy.context.scene
    scene.frame_set(scene.frame_start + 10)
    first = bone.matrix_world.copy()
    method = files["chains_methods"][1]
    finished(ops.set_method, method=method)
    assert settings().method == method
    links = [o for o in root.children_recursive if o.get("skel_link") is not None]
    if hasattr(bpy.types, "ActionSlot"):         # one Action per method (Blender 4.4+)
        assert {o.animation_data.action.name for o in links} == {root["skel_actions"][method]}
    scene.frame_set(scene.frame_start + 11)
    scene.frame_set(scene.frame_start + 10)
    moved = max(abs(a - b) for ra, rb in zip(first, bone.matrix_world) for a, b in zip(ra, rb))
    assert moved > 1e-5, f"{bone.name} did not move when the method changed ({moved} m)"


@case
def import_shapes_with_truth():
    finished(ops.import_shapes, filepath=files["shapes"], truth=files["shapes_truth"])
    objects = [o for o in bpy.context.scene.objects
               if o.get("skel_kind") in ("shapes_estimate", "shapes_truth")]
    assert sorted(o["skel_kind"] for o in objects) == ["shapes_estimate", "shapes_truth"]
    for obj in objects:
        keys = obj.data.shape_keys
        assert len(keys.key_blocks) == files["shapes_k"] + 1, len(keys.key_blocks)
        assert keys.animation_data and keys.animation_data.action
        assert len(obj.data.vertices) == files["shapes_points"]


def segment(subject_key: str) -> None:
    out = work / f"mri_{subject_key}"
    set_mri(files[subject_key], out)
    finished(ops.run_mri)
    check_mri(files[subject_key], out)


@case
def segment_knee_mri_nifti():
    segment("subject_nifti")


@case
def segment_knee_mri_dicom():
    segment("subject_dicom")


@case
def segment_knee_mri_metaimage():
    segment("subject_mha")


@case
def write_sample_data_then_segment_with_preferences():
    prefs = preferences()
    prefs.sample_folder = str(work / "samples")
    prefs.output_folder = str(work / "output")
    prefs.template_scan = prefs.template_labels = ""
    finished(ops.write_sample_data)
    subject = Path(settings().mri_subject)
    assert subject.is_file() and subject.parent.parent == work / "samples", subject
    assert Path(prefs.template_scan).is_file() and Path(prefs.template_labels).is_file()
    assert Path(settings().chains_path).is_file() and Path(settings().marker_path).is_file()
    trial = settings().chain_trial
    thigh, shank = settings().chain_thigh, settings().chain_shank
    assert trial == settings().marker_path and thigh and shank, (trial, thigh, shank)
    # A new scene names only the scan: the template and the output come from the preferences.
    bpy.ops.wm.read_homefile(app_template="")
    settings().mri_subject = str(subject)
    finished(ops.run_mri)
    check_mri(subject, work / "output" / "subject")
    # then Build Chains on the sample's trial and what Segment Knee MRI just wrote
    assert Path(settings().chain_mri) == work / "output" / "subject", settings().chain_mri
    out = work / "output" / "sample_CHAINS.npz"
    out.unlink(missing_ok=True)
    s = settings()
    s.chain_trial, s.chain_thigh, s.chain_shank = trial, thigh, shank
    s.chain_methods, s.chain_out = "rigid", str(out)
    finished(ops.build_chains)
    check_chains(["rigid"])
    finished(ops.import_markers, filepath=str(subject.parent.parent / "knee_flexion" /
                                              "markers.c3d"))


@case
def knee_flexion_sample_then_render_mp4():
    preferences().sample_folder = str(work / "samples")
    finished(ops.knee_flexion_sample)
    check_chains(["rigid", "pct", "interval", "factor"])
    assert (work / "samples" / "knee_flexion_CHAINS.npz").is_file()
    scene = bpy.context.scene
    scene.frame_end = scene.frame_start + 9          # ten frames, as a user trims the timeline
    video = work / "knee.mp4"
    settings().video_path = str(video)
    finished(ops.render_video)
    head = video.read_bytes()[:12]
    assert head[4:8] == b"ftyp" and video.stat().st_size > 10_000, (head, video.stat())


@case
def shapes_sample_then_render_mp4():
    preferences().sample_folder = str(work / "samples")
    finished(ops.shapes_sample, sample="face")
    assert (work / "samples" / "face_SHAPES.npz").is_file()
    objects = [o for o in bpy.context.scene.objects if o.get("skel_kind") == "shapes_estimate"]
    assert len(objects) == 1 and objects[0].data.shape_keys is not None
    scene = bpy.context.scene
    scene.frame_end = scene.frame_start + 9
    video = work / "face.mp4"
    finished(ops.render_video, filepath=str(video))
    assert video.read_bytes()[4:8] == b"ftyp"


# -- bad files: one report line naming the file, nothing added --------------------------------

@case
def bad_marker_files():
    for path in files["bad"]["markers"]:
        clean_error(ops.import_markers, Path(path).name, filepath=path)


@case
def bad_mesh_files():
    for path in files["bad"]["meshes"]:
        clean_error(ops.import_meshes, Path(path).name, filepath=path)


@case
def bad_chains_files():
    for path in files["bad"]["npz"]:
        clean_error(ops.import_chains, Path(path).name, filepath=path)


@case
def bad_shapes_files():
    for path in files["bad"]["npz"]:
        clean_error(ops.import_shapes, Path(path).name, filepath=path)
    clean_error(ops.import_shapes, Path(files["bad"]["npz"][0]).name, filepath=files["shapes"],
                truth=files["bad"]["npz"][0])


@case
def bad_mri_scans():
    for path in files["bad"]["scans"]:
        out = work / f"bad_{Path(path).name}"
        set_mri(path, out)
        clean_error(ops.run_mri, Path(path).name)
        assert not out.exists(), f"{out} was written"
    set_mri(files["subject_nifti"], work / "mri_subject_nifti")   # made by the good case, or not
    if (work / "mri_subject_nifti").exists():
        clean_error(ops.run_mri, "exists already")


@case
def bad_render_targets():
    clean_error(ops.render_video, "nothing to render")
    finished(ops.import_shapes, filepath=files["shapes"])
    clean_error(ops.render_video, ".mp4", filepath=str(work / "video.avi"))
    blocked = work / "a_file"
    blocked.write_text("not a folder")
    clean_error(ops.render_video, "a_file", filepath=str(blocked / "video.mp4"))
    old = work / "old.mp4"
    old.write_bytes(b"a video the user keeps")
    clean_error(ops.render_video, "exists already", filepath=str(old))
    assert old.read_bytes() == b"a video the user keeps"


@case
def set_method_without_chains():
    clean_error(ops.set_method, "No chain", method='pct')


@case
def sample_folder_that_is_a_file():
    blocked = work / "samples_file"
    blocked.write_text("not a folder")
    preferences().sample_folder = str(blocked)
    clean_error(ops.write_sample_data, "samples_file")
    clean_error(ops.shapes_sample, "samples_file", sample="face")


def set_chain(out, **changes):
    knee = files["knee"]
    s = settings()
    s.chain_trial, s.chain_mri = knee["trial"], knee["mri"]
    s.chain_thigh, s.chain_shank = knee["thigh"], knee["shank"]
    s.chain_methods, s.chain_out = "rigid,pct", str(out)
    for key, value in changes.items():
        setattr(s, key, value)


@case
def build_chains_from_a_trial_and_an_mri_folder():
    out = work / "knee_CHAINS.npz"
    out.unlink(missing_ok=True)               # this case's own output of an earlier run
    set_chain(out)
    finished(ops.build_chains)
    assert out.read_bytes()[:2] == b"PK", "no CHAINS.npz written"
    root = check_chains(["rigid", "pct"])
    meshes = [o for o in root.children_recursive if o.type == 'MESH']
    names = " ".join(o.name for o in meshes)
    assert "femur" in names and "tibia" in names, names
    assert "registration RMS" in settings().status, settings().status


@case
def bad_build_chains_requests():
    out = work / "bad_CHAINS.npz"
    out.unlink(missing_ok=True)
    set_chain(out, chain_thigh=files["knee"]["thigh"].replace("RTHI2", "RTHI99"))
    clean_error(ops.build_chains, "RTHI99")
    set_chain(out, chain_mri=str(work))
    clean_error(ops.build_chains, "markers.csv")
    assert not out.exists()


# -- missing modules: every operator on good files, the bundled wheels hidden -----------------

def needs_module(op, **props):
    clean_error(op, "could not import", "Install from Disk", **props)


def others_run_without_the_wheels():
    """What reaches no bundled module works without them: a TRC trial, a SHAPES.npz and its
    video; set method still says there is no chain."""
    finished(ops.import_markers, filepath=files["trc"])
    finished(ops.import_shapes, filepath=files["shapes"])
    clean_error(ops.set_method, "No chain", method='pct')
    scene = bpy.context.scene
    scene.frame_end = scene.frame_start + 4
    video = work / "shapes.mp4"
    video.unlink(missing_ok=True)             # this case's own video of an earlier run
    finished(ops.render_video, filepath=str(video))
    assert video.read_bytes()[4:8] == b"ftyp"


MISSING = {
    "missing_others_run_without_the_wheels": others_run_without_the_wheels,
    "missing_import_markers_c3d": lambda: needs_module(ops.import_markers,
                                                       filepath=files["c3d"]),
    "missing_import_meshes": lambda: needs_module(ops.import_meshes,
                                                  filepath=files["meshes"]["ply"]),
    "missing_import_chains": lambda: needs_module(ops.import_chains, filepath=files["chains"]),
    "missing_segment_knee_mri": lambda: (set_mri(files["subject_nifti"], work / "m"),
                                         needs_module(ops.run_mri)),
    "missing_knee_flexion_sample": lambda: needs_module(ops.knee_flexion_sample),
    "missing_shapes_sample": lambda: needs_module(ops.shapes_sample, sample="face"),
    "missing_write_sample_data": lambda: needs_module(ops.write_sample_data),
    "missing_build_chains": lambda: (set_chain(work / "m_CHAINS.npz"),
                                     needs_module(ops.build_chains)),
}


def main():
    results = {}
    result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                      enable_on_install=True)
    assert result == {'FINISHED'} and ADDON in bpy.context.preferences.addons, result
    cases = {"isolation": CASES["isolation"], **MISSING} if mode == "missing" else CASES
    for name, fn in cases.items():
        bpy.ops.wm.read_homefile(app_template="")
        start = time.monotonic()
        try:
            fn()
            results[name] = "ok"
        except Exception:
            results[name] = traceback.format_exc(limit=6)
        print(f"isolated {mode}: {name}: {'ok' if results[name] == 'ok' else 'FAILED'} "
              f"({time.monotonic() - start:.1f} s)", flush=True)
    Path(results_path).write_text(json.dumps(results, indent=1))


main()

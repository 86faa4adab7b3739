"""Every operator of the panel, of File > Import and of the preferences, run from the installed
zip in a Python that has only what Blender ships (isolated_driver.py), on a user's own files:
markers (C3D, TRC), meshes (PLY, STL, OBJ), chains, shapes, Segment Knee MRI on a NIfTI and a
DICOM folder, the samples, set method, render to MP4; then bad files, then the zip's wheels
hidden. Each case checks the scene it leaves (objects, keys, files), not only a return value.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import numpy as np
import pytest

DRIVER = Path(__file__).with_name("isolated_driver.py")

USE_CASES = [
    "isolation", "panel_and_menus_draw_operators_that_run", "import_markers_c3d",
    "import_markers_trc", "import_meshes_ply_stl_obj", "import_chains_and_set_method",
    "import_shapes_with_truth", "segment_knee_mri_nifti", "segment_knee_mri_dicom",
    "segment_knee_mri_metaimage",
    "write_sample_data_then_segment_with_preferences", "knee_flexion_sample_then_render_mp4",
    "shapes_sample_then_render_mp4", "bad_marker_files", "bad_mesh_files", "bad_chains_files",
    "bad_shapes_files", "bad_mri_scans", "bad_render_targets", "set_method_without_chains",
    "sample_folder_that_is_a_file", "build_chains_from_a_trial_and_an_mri_folder",
    "bad_build_chains_requests"]
MISSING_CASES = [
    "isolation", "missing_import_markers_c3d", "missing_import_meshes", "missing_import_chains",
    "missing_segment_knee_mri", "missing_knee_flexion_sample", "missing_shapes_sample",
    "missing_write_sample_data", "missing_build_chains", "missing_others_run_without_the_wheels"]


def _requirements(dist: str) -> list[str]:
    names = []
    for spec in importlib.metadata.requires(dist) or []:
        if "extra ==" in spec:
            continue
        names.append(re.match(r"[A-Za-z0-9_.\-]+", spec)[0])
    return names


def _closure(root: str) -> list[importlib.metadata.Distribution]:
    todo, seen, dists = [root], set(), []
    while todo:
        name = re.sub(r"[-_.]+", "-", todo.pop()).lower()
        if name in seen:
            continue
        seen.add(name)
        dist = importlib.metadata.distribution(name)
        dists.append(dist)
        todo.extend(_requirements(name))
    return dists


@pytest.fixture(scope="session")
def blender_python(tmp_path_factory) -> Path:
    """A venv whose only third-party packages are the bpy wheel and its own dependencies
    (what Blender ships): linked one by one from this venv into a folder on its path, so it
    cannot import anything else of the project's venv."""
    root = tmp_path_factory.mktemp("blender_python")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    shipped = root / "shipped"
    shipped.mkdir()
    site = Path(sysconfig.get_paths()["purelib"])
    for dist in _closure("bpy"):
        for file in dist.files or []:
            top = file.parts[0]
            if top == ".." or top.endswith(".pth") or (shipped / top).exists():
                continue
            if (site / top).exists():
                (shipped / top).symlink_to(site / top)
    python = venv / "bin" / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; "
                              "print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    Path(purelib, "blender_ships.pth").write_text(f"{shipped}\n")
    return python


@pytest.fixture(scope="session")
def user_files(tmp_path_factory, data_dir) -> Path:
    """A user's own files on disk, written with the project's writers, and what each holds."""
    from skel.io import read_markers, read_mesh, read_volume, write_markers, write_mesh
    from skel.io import write_volume
    from skel.mri.surface import mesh_from_mask
    from skel.pipeline.chains import write_study
    from skel.synth.samples import knee_flexion_study
    from skel.pipeline.shapes import write_shapes_npz
    from skel.synth.samples import sample_reconstruction
    from skel.synth.markers import knee_flexion_trial
    from skel.synth.mri import knee_phantom
    from dicom_series import write_volume_series

    folder = tmp_path_factory.mktemp("user_files")
    files = {"work": str(folder / "work")}
    files["c3d"] = str(data_dir / "c3d" / "pyomeca_markers_analogs.c3d")
    from skel.synth.samples import KNEE_SAMPLE_SEGMENTS, write_knee_sample

    knee = write_knee_sample(folder / "knee", duration_s=2.0, mri_folder=True)
    files["knee"] = {"trial": str(knee["trial"]), "mri": str(knee["mri"]),
                     "thigh": ",".join(KNEE_SAMPLE_SEGMENTS["thigh"]),
                     "shank": ",".join(KNEE_SAMPLE_SEGMENTS["shank"]),
                     "frames": len(read_markers(knee["trial"]).time)}
    trc = folder / "knee_flexion.trc"
    write_markers(trc, knee_flexion_trial(seed=3, duration_s=1.0, rate_hz=50.0))
    files["trc"] = str(trc)
    for key in ("c3d", "trc"):
        markers = read_markers(files[key])
        files[f"{key}_expected"] = {"n_markers": len(markers.names),
                                    "n_frames": len(markers.time)}

    subject = knee_phantom(seed=0, variant="subject", scale=0.5)
    template = knee_phantom(seed=1, variant="template", scale=0.5)
    for key, volume in (("subject_nifti", subject.volume), ("template", template.volume),
                        ("labels", template.labels)):
        files[key] = str(folder / f"{key}.nii.gz")
        write_volume(files[key], volume)
    dicom = folder / "subject_dicom"
    dicom.mkdir()
    write_volume_series(dicom, subject.volume)
    # The reader orders slices along row x column, which runs against the phantom's k axis:
    # the same voxels in the world, k reversed.
    back, n = read_volume(dicom), subject.volume.data.shape[2]
    flip_k = np.diag([1.0, 1.0, -1.0, 1.0])
    flip_k[2, 3] = n - 1
    assert np.allclose(back.affine, subject.volume.affine @ flip_k, atol=1e-3), back.affine
    assert np.abs(back.data[:, :, ::-1] - subject.volume.data).max() \
        < subject.volume.data.max() / 2e4
    files["subject_dicom"] = str(dicom)
    files["subject_mha"] = str(folder / "subject.mha")      # MetaImage, read by SimpleITK
    write_volume(files["subject_mha"], subject.volume)

    meshes = folder / "meshes"
    meshes.mkdir()
    files["meshes"] = {"folder": str(meshes), "vertices": {}}
    for code, name in ((1, "femur.ply"), (3, "tibia.stl"), (5, "patella.obj")):
        mesh = mesh_from_mask(subject.labels.data == code, subject.labels.affine,
                              name=name.split(".")[0])
        write_mesh(meshes / name, mesh)
        files["meshes"]["vertices"][name] = len(read_mesh(meshes / name).vertices)
    files["meshes"]["ply"] = str(meshes / "femur.ply")

    chains = folder / "tiny_CHAINS.npz"
    files["chains_methods"] = ["rigid", "pct"]
    write_study(chains, knee_flexion_study(duration_s=1.0, rate_hz=20.0, mri_scale=0.3,
                                           methods=tuple(files["chains_methods"])))
    files["chains"] = str(chains)

    estimate, truth, _ = sample_reconstruction("shoe", frames=30, method="bregler")
    files["shapes"], files["shapes_truth"] = str(folder / "shoe_SHAPES.npz"), \
        str(folder / "shoe_TRUTH.npz")
    write_shapes_npz(files["shapes"], estimate, method="bregler")
    write_shapes_npz(files["shapes_truth"], truth, method="truth")
    files["shapes_k"], files["shapes_points"] = int(estimate.k), int(estimate.points.shape[1])

    bad = folder / "bad"
    bad.mkdir()
    noise = np.random.default_rng(0).bytes(4096)
    for name in ("noise.c3d", "noise.trc", "noise.ply", "noise.stl", "noise.obj", "noise.npz",
                 "noise.nii.gz"):
        (bad / name).write_bytes(noise)
    (bad / "cut.trc").write_text(trc.read_text()[:600])
    cut = bad / "cut.ply"
    cut.write_bytes((meshes / "femur.ply").read_bytes()[:2000])
    np.savez(bad / "pickled.npz", points=np.array([{"x": 1}], dtype=object))
    (bad / "dicom_noise").mkdir()
    for k in range(3):
        (bad / "dicom_noise" / f"IM{k}.dcm").write_bytes(noise)
    files["bad"] = {
        "markers": [str(bad / n) for n in ("noise.c3d", "noise.trc", "cut.trc", "missing.c3d")],
        "meshes": [str(bad / n) for n in ("noise.ply", "noise.stl", "noise.obj", "cut.ply")],
        "npz": [str(bad / n) for n in ("noise.npz", "pickled.npz")],
        "scans": [str(bad / "noise.nii.gz"), str(bad / "dicom_noise")],
    }
    path = folder / "inputs.json"
    path.write_text(json.dumps(files, indent=1))
    return path


def _run_driver(python, extension_zip, user_files, tmp_path_factory, mode):
    user = tmp_path_factory.mktemp(f"blender_user_{mode}")
    results = user.parent / f"results_{mode}.json"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    start = time.monotonic()
    run = subprocess.run([str(python), str(DRIVER), str(user), str(extension_zip),
                          str(user_files), str(results), mode],
                         capture_output=True, text=True, env=env, cwd=user, timeout=1800)
    seconds = time.monotonic() - start
    print(f"isolated {mode} run: {seconds:.0f} s")
    print("\n".join(line for line in run.stdout.splitlines() if line.startswith("isolated ")))
    assert run.returncode == 0 and results.is_file(), run.stdout[-3000:] + run.stderr[-3000:]
    return {"results": json.loads(results.read_text()), "stdout": run.stdout,
            "stderr": run.stderr, "seconds": seconds}


@pytest.fixture(scope="session")
def isolated_use(blender_python, extension_zip, user_files, tmp_path_factory):
    return _run_driver(blender_python, extension_zip, user_files, tmp_path_factory, "use")


@pytest.fixture(scope="session")
def isolated_missing(blender_python, extension_zip, user_files, tmp_path_factory):
    return _run_driver(blender_python, extension_zip, user_files, tmp_path_factory, "missing")


@pytest.fixture(autouse=True)
def fresh_scene():
    """These tests drive a Blender of their own, in a subprocess: no scene here to reset (and
    no bpy in this process, so they can run beside the in-process Blender suite)."""


@pytest.mark.parametrize("name", USE_CASES)
def test_operator_on_user_files_in_blender_alone(isolated_use, name):
    assert isolated_use["results"].get(name) == "ok", isolated_use["results"].get(name)


@pytest.mark.parametrize("name", MISSING_CASES)
def test_operator_without_its_wheels_reports_one_line(isolated_missing, name):
    assert isolated_missing["results"].get(name) == "ok", isolated_missing["results"].get(name)


def test_every_case_ran_and_none_printed_a_traceback(isolated_use, isolated_missing):
    assert sorted(isolated_use["results"]) == sorted(USE_CASES)
    assert sorted(isolated_missing["results"]) == sorted(MISSING_CASES)
    for run in (isolated_use, isolated_missing):
        output = run["stdout"] + run["stderr"]
        assert "Traceback" not in output, output[output.find("Traceback") - 500:][:3000]

"""The MRI stage end to end on the synthetic protocol phantom, and `skel mri`."""

import json

import numpy as np
import pytest

from skel.cli import main
from skel.errors import SkelError
from skel.io import write_volume
from skel.pipeline.mri import check_inputs, segment_knee, write_outputs
from skel.synth.mri import knee_phantom
from skel.types import Volume


@pytest.fixture(scope="module")
def scans():
    """A subject and a template of another shape, at half the protocol's resolution."""
    return knee_phantom(seed=0, variant="subject", scale=0.5), \
        knee_phantom(seed=1, variant="template", scale=0.5)


@pytest.fixture(scope="module")
def result(scans):
    subject, template = scans
    return segment_knee(subject.volume, template.volume, template.labels,
                        markers=len(subject.markers_mm))


def dice(a, b):
    return 2 * np.count_nonzero(a & b) / (np.count_nonzero(a) + np.count_nonzero(b))


def test_bones_cartilage_and_markers_of_the_phantom(scans, result):
    """Bones are grown in the subject's own image, so their Dice is limited by a voxel of
    1.25 x 1.5 x 2.6 mm at their border: >= 0.9 for femur and tibia (30-80 mm across), >= 0.7
    for the patella (15 mm thick, six slices). Cartilage (1.5-3 mm shells, one or two voxels
    here) is only required to overlap (>= 0.3); the bench scores it at full resolution."""
    subject, _ = scans
    labels, truth = np.asarray(result.labels.data), np.asarray(subject.labels.data)
    for code, least in ((1, 0.9), (3, 0.9), (5, 0.7), (2, 0.3), (4, 0.3), (6, 0.3)):
        assert dice(labels == code, truth == code) >= least, code
    distance = np.linalg.norm(result.markers_mm[:, None] - subject.markers_mm[None], axis=-1)
    assert distance.min(axis=0).max() < 0.5 * np.max(np.linalg.norm(
        subject.volume.affine[:3, :3], axis=0))
    for name in ("femur", "tibia", "patella"):
        mesh = result.meshes[name]
        assert len(mesh.vertices) > 100 and mesh.normals is not None


def test_outputs_are_complete_and_never_half_written(tmp_path, result):
    out = tmp_path / "knee"
    files = {p.name for p in write_outputs(out, result)}
    assert {"labels.nii.gz", "femur.ply", "femur.stl", "thickness.csv", "markers.csv",
            "registration.json", "thickness_maps.npz", "registration_check.png"} <= files
    with np.load(out / "thickness_maps.npz", allow_pickle=False) as maps:
        for name, (points, mm) in result.thickness_maps.items():
            np.testing.assert_array_equal(maps[f"{name}_points"], points)
            np.testing.assert_array_equal(maps[f"{name}_mm"], mm)
    registration = json.loads((out / "registration.json").read_text())
    assert "rigid" in registration and registration["template_mirrored"] is False
    assert registration["method"] == "intensity" and registration["check"]["passed"]
    assert set(registration["check"]["dice"]) == {"femur", "tibia", "patella"}
    with pytest.raises(SkelError, match="exists already"):
        write_outputs(out, result)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_bad_templates_and_volumes_are_refused(scans):
    subject, template = scans
    missing = np.asarray(template.labels.data).copy()
    missing[missing == 6] = 0
    with pytest.raises(SkelError, match="patellar_cartilage"):
        check_inputs(subject.volume, template.volume, Volume(missing, template.labels.affine))
    flat = Volume(np.zeros(subject.volume.shape), subject.volume.affine)
    with pytest.raises(SkelError, match="constant"):
        check_inputs(flat, template.volume, template.labels)
    shifted = template.labels.affine.copy()
    shifted[0, 3] += 5.0
    with pytest.raises(SkelError, match="grid"):
        check_inputs(subject.volume, template.volume, Volume(template.labels.data, shifted))


def test_cli_writes_the_folder_and_refuses_bad_input(tmp_path, scans, capsys):
    subject, template = scans
    paths = {}
    for name, volume in (("subject", subject.volume), ("template", template.volume),
                         ("labels", template.labels)):
        paths[name] = tmp_path / f"{name}.nii.gz"
        write_volume(paths[name], volume)
    out = tmp_path / "out"
    args = ["mri", str(paths["subject"]), "--template-scan", str(paths["template"]),
            "--template-labels", str(paths["labels"]), "--out", str(out)]
    assert main(args) == 0
    assert (out / "labels.nii.gz").exists() and "wrote" in capsys.readouterr().out
    assert main(args) == 2                                  # exists, not overwritten
    assert "exists already" in capsys.readouterr().err
    bad = ["mri", str(tmp_path / "nothing.nii.gz")] + args[2:-1] + [str(tmp_path / "o2")]
    assert main(bad) == 2
    assert not (tmp_path / "o2").exists()


def test_the_report_section_scores_the_written_outputs(tmp_path, scans, result):
    """The demo's MRI section reads back what write_outputs wrote: its Dice equals the one of
    the in-memory labels, its thickness the pipeline's summary, and its figures are PNGs."""
    from skel_study.study import mri as study_mri

    subject, _ = scans
    folder = tmp_path / "knee_mri"
    folder.mkdir()
    write_volume(folder / "subject.nii.gz", subject.volume)
    write_volume(folder / "truth_labels.nii.gz", subject.labels)
    write_outputs(folder / "segmentation", result)
    s = study_mri.phantom(tmp_path, folder=folder)
    json.dumps(s, allow_nan=False)
    rows = {row[0]: row for row in s["tables"][0]["rows"]}
    labels, truth = np.asarray(result.labels.data), np.asarray(subject.labels.data)
    assert rows["femur"][1] == pytest.approx(dice(labels == 1, truth == 1), abs=1e-12)
    assert rows["femoral cartilage"][3] == pytest.approx(
        result.thickness["femoral_cartilage"]["mean_mm"], abs=1e-4)   # csv keeps 4 decimals
    for figure in s["figures"]:
        assert (tmp_path / figure["path"]).read_bytes().startswith(b"\x89PNG")


def test_the_real_knee_section_says_when_its_data_is_absent(tmp_path):
    from skel_study.study import mri as study_mri

    s = study_mri.real_dess(tmp_path, data_root=tmp_path / "nowhere")
    assert s["text"].startswith("Not run:") and "dicom_echo1" in s["text"]
    assert s["tables"] == [] and s["figures"] == []

"""Registration through SimpleITK (`skel.mri.register`), the registration check, and the ITK
file formats (`skel.io.itk`).

The deformable step is scored on the analytic case of tests/test_mri_elastic.py (a texture and
a known smooth field, sampled exactly on an anisotropic rotated grid); the whole registration on
the synthetic protocol phantom, as the pipeline's own test does for the default registration.
"""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from skel.errors import SkelError
from skel.io import read_volume, write_volume
from skel.mri.register import register_deformable
from skel.pipeline.mri import CHECK_MIN_DICE, check_registration, segment_knee, write_outputs
from skel.synth.mri import knee_phantom
from skel.types import Volume
from test_mri_elastic import INTERIOR, _grid_affine, _texture, known_field_case



def test_demons_recovers_a_known_smooth_field():
    _, _, d_true, moving, fixed = known_field_case()
    d = register_deformable(moving, fixed, levels_mm=(1.6, 0.8), iterations=(40, 100))
    err = np.linalg.norm(d.displacement_mm - d_true, axis=-1)[INTERIOR]
    grad = np.linalg.norm(np.stack(np.gradient(fixed.data)), axis=0)[INTERIOR]
    # As for Skel's own demons: demons sees d only along the image gradient, so the bound is
    # half a voxel of the finest level (0.8 mm) in RMS where the image has gradient.
    assert np.sqrt(np.mean(err[grad > np.median(grad)] ** 2)) < 0.4
    assert d.folded_fraction == 0 and d.min_jacobian > 0
    assert d.residual_after < d.residual_before / 2
    assert d.level_spacing_mm[-1] == pytest.approx(tuple(fixed.spacing))


def test_identical_images_give_the_identity():
    affine = _grid_affine()
    shape = (20, 24, 24)
    x = Volume(np.zeros(shape), affine).world(np.moveaxis(np.indices(shape), 0, -1))
    image = Volume(_texture(1)(x), affine)
    d = register_deformable(image, image, levels_mm=(1.6, 0.8), iterations=(5, 5))
    assert np.abs(d.displacement_mm).max() < 1e-6


def test_the_mutual_information_steps_run_on_one_thread_and_repeat_exactly(monkeypatch):
    # ITK sums a metric over threads in no fixed order; register_knee runs its metric steps
    # under METRIC_THREADS (one) and gives SimpleITK its thread setting back afterwards
    from skel.io.itk import to_image
    from skel.mri import register

    assert register.METRIC_THREADS == 1
    # two blobs in noise, the moving one shifted by 4 mm: overlap survives the +-30 degree starts
    shape, affine = (48, 48, 48), np.diag([2.0, 2.0, 2.0, 1.0])
    x = Volume(np.zeros(shape), affine).world(np.moveaxis(np.indices(shape), 0, -1))
    rng = np.random.default_rng(3)

    def blobs(shift):
        p = x - np.array([shift, 0.0, 0.0])
        return (np.exp(-np.sum(((p - 48) / [14, 9, 20]) ** 2, -1))
                + 0.6 * np.exp(-np.sum(((p - [60, 40, 40]) / 6) ** 2, -1))
                + 0.02 * rng.standard_normal(shape))

    fixed, moving = Volume(blobs(4.0), affine), Volume(blobs(0.0), affine)
    f = register._working(to_image(fixed, np.float32), 2.0)
    m = register._working(to_image(moving, np.float32), 2.0)
    before = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
    runs = []
    for _ in range(2):
        with register._threads(register.METRIC_THREADS):
            assert sitk.ProcessObject.GetGlobalDefaultNumberOfThreads() == 1
            tx, metric = register._whole_knee(f, m)
        runs.append((tx.GetParameters(), metric["affine"]))
    assert runs[0] == runs[1]
    assert sitk.ProcessObject.GetGlobalDefaultNumberOfThreads() == before

    seen = []

    def spy(*args):
        seen.append(sitk.ProcessObject.GetGlobalDefaultNumberOfThreads())
        raise RuntimeError("enough")

    monkeypatch.setattr(register, "_whole_knee", spy)
    labels = Volume((np.asarray(moving.data) > np.median(moving.data)).astype(np.uint8),
                    moving.affine)
    with pytest.raises(RuntimeError, match="enough"):
        register.register_knee(moving, labels, fixed)
    assert seen == [1]


def test_the_deformable_step_refuses_what_it_cannot_use():
    a = Volume(np.zeros((10, 10, 10)), _grid_affine())
    with pytest.raises(SkelError, match="moving_on_fixed"):
        register_deformable(Volume(np.zeros((10, 10, 11)), _grid_affine()), a)
    with pytest.raises(SkelError, match="iterations"):
        register_deformable(a, a, levels_mm=(2.0, 1.0), iterations=(3,))
    with pytest.raises(SkelError, match="sigma_mm"):
        register_deformable(a, a, sigma_mm=0.0)


def test_library_registration_segments_the_phantom(tmp_path):
    """The SimpleITK path meets the bounds the default path meets on the same phantom
    (tests/test_mri_pipeline.py) for the bones, passes its own check and writes its PNG."""
    subject = knee_phantom(seed=0, variant="subject", scale=0.5)
    template = knee_phantom(seed=1, variant="template", scale=0.5)
    result = segment_knee(subject.volume, template.volume, template.labels,
                          registration="library")
    labels, truth = np.asarray(result.labels.data), np.asarray(subject.labels.data)
    for code, least in ((1, 0.9), (3, 0.9), (5, 0.7)):
        grown, true = labels == code, truth == code
        assert 2 * np.count_nonzero(grown & true) / (grown.sum() + true.sum()) >= least, code
    check = result.registration["check"]
    assert check["passed"], check["message"]
    assert result.registration["method"] == "library"
    files = {p.name for p in write_outputs(tmp_path / "knee", result)}
    assert "registration_check.png" in files
    assert (tmp_path / "knee" / "registration_check.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    record = json.loads((tmp_path / "knee" / "registration.json").read_text())
    assert set(record["bones"]) == {"femur", "tibia", "patella"}
    assert all(isinstance(bone["refinement_kept"], bool) for bone in record["bones"].values())


def test_the_check_names_the_bone_that_failed():
    placed = np.zeros((20, 20, 20), np.uint8)
    placed[2:8, 2:8, 2:8] = 1          # femur where the bone grew
    placed[12:18, 12:18, 12:18] = 5    # patella placed where none grew
    grown = {1: placed == 1, 3: np.zeros_like(placed, bool), 5: np.zeros_like(placed, bool)}
    grown[5][2:6, 12:16, 2:6] = True
    check = check_registration(placed, grown)
    assert check["dice"]["femur"] == 1.0 and check["dice"]["patella"] == 0.0
    assert not check["passed"]
    assert "patella 0.00" in check["message"] and "femur" not in check["message"]
    assert "tibia 0.00" in check["message"]
    assert f">= {CHECK_MIN_DICE}" in check["message"]
    assert "--mirror-template" in check["message"] and "--registration library" in check["message"]


# --- MetaImage and NRRD -------------------------------------------------------------------------

@pytest.fixture
def volume():
    rng = np.random.default_rng(0)
    affine = _grid_affine(spacing=(0.7, 0.36, 0.36))
    return Volume(rng.integers(0, 7, (12, 10, 8)).astype(np.uint8), affine)


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
def test_itk_files_round_trip_and_open_where_nifti_does(tmp_path, volume, suffix):
    path = tmp_path / f"labels{suffix}"
    write_volume(path, volume)
    back = read_volume(path)
    np.testing.assert_array_equal(back.data, volume.data)
    np.testing.assert_allclose(back.affine, volume.affine, atol=1e-5)
    # the same image through NIfTI and SimpleITK's own NIfTI reader: ITK's LPS geometry agrees
    write_volume(tmp_path / "labels.nii.gz", volume)
    a, b = sitk.ReadImage(str(tmp_path / "labels.nii.gz")), sitk.ReadImage(str(path))
    np.testing.assert_allclose(a.GetOrigin(), b.GetOrigin(), atol=1e-4)
    np.testing.assert_allclose(a.GetDirection(), b.GetDirection(), atol=1e-5)
    np.testing.assert_allclose(a.GetSpacing(), b.GetSpacing(), atol=1e-6)
    with pytest.raises(SkelError, match="exists already"):
        write_volume(path, volume)


def test_a_metaimage_header_with_its_raw_file_is_read(tmp_path, volume):
    image = sitk.GetImageFromArray(np.asarray(volume.data).transpose(2, 1, 0))
    sitk.WriteImage(image, str(tmp_path / "scan.mhd"))          # scan.mhd + scan.raw
    back = read_volume(tmp_path / "scan.mhd")
    np.testing.assert_array_equal(back.data, volume.data)


def test_a_broken_itk_file_names_itself(tmp_path):
    bad = tmp_path / "broken.nrrd"
    bad.write_bytes(b"NRRD0004\ntype: float\ndimension: 3\nsizes: 4 4 4\nencoding: raw\n\nxx")
    with pytest.raises(SkelError, match="broken.nrrd"):
        read_volume(bad)


def test_skel_info_reads_a_metaimage_and_an_nrrd(tmp_path, volume, capsys):
    from skel.cli import main

    for suffix in (".mha", ".nrrd"):
        write_volume(tmp_path / f"scan{suffix}", volume)
        assert main(["info", str(tmp_path / f"scan{suffix}")]) == 0
        out = capsys.readouterr().out
        assert "shape: [12, 10, 8]" in out and "dtype: uint8" in out, out
        assert "spacing_mm: [0.7, 0.36, 0.36]" in out, out

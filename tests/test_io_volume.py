"""Volumes: NIfTI through nibabel, DICOM series through pydicom (real and synthetic)."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from skel.errors import SkelError
from skel.io import read, read_volume, write_volume
from skel.types import Volume
from dicom_series import write_series

nib = pytest.importorskip("nibabel")
pydicom = pytest.importorskip("pydicom")

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def rotation(axis, angle) -> np.ndarray:
    """Rodrigues' formula: rotation by ``angle`` (radians) about ``axis``."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def oblique_affine() -> np.ndarray:
    affine = np.eye(4)
    affine[:3, :3] = rotation([1, 2, 3], 0.4) @ np.diag([0.3125, 0.45, 1.5])
    affine[:3, 3] = [-80.25, 112.5, 37.125]
    return affine


def float32_affine_tolerance(affine) -> float:
    """NIfTI-1 stores the sform rows as float32: half an ulp of the largest entry."""
    return float(np.abs(affine).max()) * 2.0**-24 * 1.01


# -- NIfTI ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["scan.nii", "scan.nii.gz", "SCAN.NII.GZ"])
@pytest.mark.parametrize("dtype", [np.int16, np.float32, np.uint8])
def test_nifti_round_trip_keeps_data_dtype_and_affine(tmp_path, name, dtype):
    rng = np.random.default_rng(0)
    data = (rng.random((7, 5, 4)) * 200).astype(dtype)
    volume = Volume(data, oblique_affine())
    write_volume(tmp_path / name, volume)
    back = read_volume(tmp_path / name)
    assert back.data.dtype == dtype
    np.testing.assert_array_equal(back.data, data)
    np.testing.assert_allclose(back.affine, volume.affine, rtol=0,
                               atol=float32_affine_tolerance(volume.affine))
    header = nib.load(tmp_path / name).header
    assert header.get_xyzt_units() == ("mm", "sec")
    assert int(header["sform_code"]) == 1 and int(header["qform_code"]) == 1
    np.testing.assert_allclose(header.get_qform(), volume.affine, atol=1e-4)
    if name.lower().endswith(".gz"):
        assert (tmp_path / name).read_bytes()[:2] == b"\x1f\x8b"


def test_nifti_stores_bool_and_int64_in_types_nifti_tools_read(tmp_path):
    mask = np.zeros((3, 3, 3), bool)
    mask[1, 1, 1] = True
    write_volume(tmp_path / "mask.nii", Volume(mask, np.eye(4)))
    assert read_volume(tmp_path / "mask.nii").data.dtype == np.uint8
    labels = np.arange(27, dtype=np.int64).reshape(3, 3, 3)
    write_volume(tmp_path / "labels.nii", Volume(labels, np.eye(4)))
    back = read_volume(tmp_path / "labels.nii").data
    assert back.dtype == np.int32 and np.array_equal(back, labels)


def test_nifti_in_metres_reads_back_in_mm(tmp_path):
    affine_m = oblique_affine()
    affine_m[:3] /= 1000
    image = nib.Nifti1Image(np.zeros((2, 3, 4), np.int16), affine_m)
    image.header.set_xyzt_units("meter", "sec")
    image.to_filename(tmp_path / "metres.nii")
    expected = affine_m.copy()
    expected[:3] *= 1000
    np.testing.assert_allclose(read_volume(tmp_path / "metres.nii").affine, expected,
                               atol=float32_affine_tolerance(expected) * 1000)


def test_nifti_scaling_gives_float_data(tmp_path):
    stored = np.arange(24, dtype=np.int16).reshape(2, 3, 4)
    blob = bytearray(nib.Nifti1Image(stored, np.eye(4)).to_bytes())
    blob[112:120] = np.array([0.5, 10.0], "<f4").tobytes()    # scl_slope, scl_inter
    (tmp_path / "scaled.nii").write_bytes(bytes(blob))
    back = read_volume(tmp_path / "scaled.nii")
    assert back.data.dtype == np.float32
    np.testing.assert_array_equal(back.data, stored * 0.5 + 10)


def test_nifti_with_one_volume_in_4d_is_squeezed(tmp_path):
    nib.Nifti1Image(np.ones((2, 3, 4, 1), np.int16), np.eye(4)).to_filename(tmp_path / "4d.nii")
    assert read_volume(tmp_path / "4d.nii").shape == (2, 3, 4)


@pytest.mark.parametrize("name", ["cut.nii", "cut.nii.gz"])
def test_truncated_nifti_is_an_error_naming_the_file(tmp_path, name):
    write_volume(tmp_path / "whole.nii", Volume(np.ones((20, 20, 20), np.int16), np.eye(4)))
    raw = (tmp_path / "whole.nii").read_bytes()
    if name.endswith(".gz"):
        raw = gzip.compress(raw)
    (tmp_path / name).write_bytes(raw[: len(raw) // 2])
    with pytest.raises(SkelError) as info:
        read_volume(tmp_path / name)
    assert name in str(info.value)


@pytest.mark.parametrize("content", ["missing", "empty", "random"])
def test_bad_nifti_is_an_error_naming_the_file(tmp_path, content):
    path = tmp_path / f"bad_{content}.nii.gz"
    if content == "empty":
        path.write_bytes(b"")
    elif content == "random":
        path.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, np.uint8).tobytes())
    with pytest.raises(SkelError) as info:
        read(path)
    assert path.name in str(info.value)


# -- synthetic DICOM -----------------------------------------------------------------------------

@pytest.fixture
def oblique_series(tmp_path):
    """5 slices of 4 rows x 3 columns, oblique, pixel spacing 0.7 (rows) x 0.4 (columns) mm,
    slices 2 mm apart, written in a shuffled order."""
    frame = rotation([0.3, -1, 0.5], 0.7)
    row, col, normal = frame.T
    origin = np.array([-20.5, 33.25, 101.0])
    positions = origin + 2.0 * np.arange(5)[:, None] * normal
    pixels = np.arange(5 * 4 * 3, dtype=np.int16).reshape(5, 4, 3) * 7 - 100
    lps = np.eye(4)
    lps[:3, 0], lps[:3, 1], lps[:3, 2], lps[:3, 3] = row * 0.4, col * 0.7, normal * 2.0, origin
    rng = np.random.default_rng(5)
    return dict(pixels=pixels, row=row, col=col, spacing=(0.7, 0.4), positions=positions,
                order=rng.permutation(5), expected=LPS_TO_RAS @ lps)


def test_synthetic_oblique_series_has_the_known_affine_and_voxel_layout(tmp_path, oblique_series):
    s = oblique_series
    write_series(tmp_path, s["pixels"], s["row"], s["col"], s["spacing"], s["positions"],
                 slope=2.0, intercept=-10.0, order=s["order"])
    volume = read_volume(tmp_path)
    assert volume.shape == (3, 4, 5)                       # (columns, rows, slices)
    np.testing.assert_allclose(volume.affine, s["expected"], atol=1e-5)  # DS has 6 decimals
    expected = s["pixels"].transpose(2, 1, 0) * 2.0 - 10.0  # data[i, j, k] = pixel[k][j, i]
    assert volume.data.dtype == np.float32
    np.testing.assert_array_equal(volume.data, expected)
    np.testing.assert_allclose(volume.spacing, [0.4, 0.7, 2.0], atol=1e-5)


def test_one_dcm_file_means_its_series(tmp_path, oblique_series):
    s = oblique_series
    uid = write_series(tmp_path, s["pixels"], s["row"], s["col"], s["spacing"], s["positions"])
    write_series(tmp_path, s["pixels"][:3], s["row"], s["col"], s["spacing"], s["positions"][:3])
    mine = next(p for p in tmp_path.iterdir()
                if pydicom.dcmread(p, stop_before_pixels=True).SeriesInstanceUID == uid)
    assert read_volume(mine).shape == (3, 4, 5)
    assert read(mine).shape == (3, 4, 5)


def test_several_series_need_a_series_uid(tmp_path, oblique_series):
    s = oblique_series
    first = write_series(tmp_path, s["pixels"], s["row"], s["col"], s["spacing"], s["positions"])
    second = write_series(tmp_path, s["pixels"][:2], s["row"], s["col"], s["spacing"],
                          s["positions"][:2])
    with pytest.raises(SkelError) as info:
        read_volume(tmp_path)
    assert first in str(info.value) and second in str(info.value)
    assert read_volume(tmp_path, series_uid=second).shape == (3, 4, 2)
    with pytest.raises(SkelError, match="no series"):
        read_volume(tmp_path, series_uid="1.2.3")


def test_non_uniform_slice_spacing_is_an_error(tmp_path, oblique_series):
    s = oblique_series
    positions = s["positions"].copy()
    positions[4] += 0.5 * (positions[4] - positions[3])    # last gap 3 mm instead of 2
    write_series(tmp_path, s["pixels"], s["row"], s["col"], s["spacing"], positions)
    with pytest.raises(SkelError, match="non-uniform slice spacing"):
        read_volume(tmp_path)


def test_slices_at_the_same_position_are_an_error(tmp_path, oblique_series):
    s = oblique_series
    positions = s["positions"].copy()
    positions[2] = positions[1]
    write_series(tmp_path, s["pixels"], s["row"], s["col"], s["spacing"], positions)
    with pytest.raises(SkelError, match="same position"):
        read_volume(tmp_path)


def test_missing_dicom_tag_is_an_error_naming_file_and_tag(tmp_path, oblique_series):
    s = oblique_series
    write_series(tmp_path, s["pixels"], s["row"], s["col"], s["spacing"], s["positions"],
                 drop=(3, "ImagePositionPatient"))
    with pytest.raises(SkelError, match="ImagePositionPatient") as info:
        read_volume(tmp_path)
    assert info.value.field == "ImagePositionPatient"
    assert info.value.source.endswith(".dcm")


def test_folder_without_dicom_files_is_an_error(tmp_path):
    (tmp_path / "notes.txt").write_text("not an image")
    with pytest.raises(SkelError, match="no DICOM files"):
        read_volume(tmp_path)
    (tmp_path / "fake.dcm").write_bytes(b"\0" * 300)
    with pytest.raises(SkelError, match="fake.dcm"):
        read_volume(tmp_path / "fake.dcm")


# -- the real knee MRI ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def knee(data_dir):
    folder = data_dir / "knee_mri_dess" / "dicom_echo1"
    headers = [pydicom.dcmread(p) for p in sorted(folder.glob("*.dcm"))]
    iop = np.array(headers[0].ImageOrientationPatient, float)
    normal = np.cross(iop[:3], iop[3:])
    headers.sort(key=lambda d: np.dot(np.array(d.ImagePositionPatient, float), normal))
    return read_volume(folder), headers


@pytest.mark.data
def test_real_knee_dicom_has_its_shape_and_spacing(knee):
    volume, headers = knee
    assert volume.shape == (512, 512, 80)
    assert volume.data.dtype == np.int16
    np.testing.assert_allclose(volume.spacing, [0.3125, 0.3125, 1.5], atol=1e-4)


@pytest.mark.data
def test_real_knee_corner_voxels_sit_at_the_first_and_last_slice_positions(knee):
    volume, headers = knee
    first = np.array(headers[0].ImagePositionPatient, float) * [-1, -1, 1]   # LPS -> RAS
    last = np.array(headers[-1].ImagePositionPatient, float) * [-1, -1, 1]
    np.testing.assert_allclose(volume.world([0, 0, 0]), first, atol=1e-9)
    np.testing.assert_allclose(volume.world([0, 0, 79]), last, atol=1e-6)
    middle = np.array(headers[40].ImagePositionPatient, float) * [-1, -1, 1]
    np.testing.assert_allclose(volume.world([0, 0, 40]), middle, atol=1e-3)


@pytest.mark.data
def test_real_knee_voxels_are_transposed_pixels(knee):
    volume, headers = knee
    for k in (0, 79):
        np.testing.assert_array_equal(volume.data[:, :, k], headers[k].pixel_array.T)

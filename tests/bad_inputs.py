"""A corpus of bad inputs, made on the fly: what lab data looks like when it goes wrong.

Each case writes its files into a folder and returns the ``skel`` command line that must refuse
them, and a fragment that the one-line error must contain (besides the file or argument it
names). Nothing here is committed as a binary: a truncated C3D is a good C3D cut short, random
bytes come from a seeded generator.

    for name, make in CASES.items():
        case = make(folder)        # -> BadInput(argv, names, expect)

Used by the tests (the CLI and the Blender extension must both refuse each case cleanly) and by
anyone who wants to see the messages (``python -m bad_inputs``).
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from skel.io import write_markers, write_mesh, write_npz, write_volume
from skel.types import Markers, Mesh, Volume


@dataclass(frozen=True)
class BadInput:
    """One case: the command that must fail, what the error must name and say."""

    argv: list[str]
    names: str            # the file or argument the message must name
    expect: str           # a fragment of the message (case-insensitive)
    marker_file: Path | None = None   # for the Blender marker import, when it is one


def _random_bytes(path: Path, n: int = 4096, seed: int = 0) -> Path:
    path.write_bytes(np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes())
    return path


def _cut(path: Path, fraction: float) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * fraction)])
    return path


def _trial(n: int = 50, seed: int = 0, names=("A", "B", "C", "D")) -> Markers:
    """A small rigid cluster moving smoothly, in mm."""
    rng = np.random.default_rng(seed)
    local = rng.normal(0.0, 40.0, (len(names), 3))
    t = np.arange(n) / 100.0
    xyz = local[None] + np.stack([100 * t, 20 * np.sin(t), 800 + 0 * t], axis=1)[:, None]
    return Markers(list(names), t, xyz)


def _write_trial(path: Path, markers: Markers | None = None) -> Path:
    write_markers(path, markers if markers is not None else _trial())
    return path


def _correct(path: Path, folder: Path, segment: str = "thigh=A,B,C,D", *extra) -> list[str]:
    return ["correct", str(path), "--segment", segment, "--out", str(folder / "poses.npz"),
            *extra]


def _volume(shape=(24, 24, 24), seed: int = 0) -> Volume:
    rng = np.random.default_rng(seed)
    data = rng.normal(100.0, 10.0, shape).astype(np.float32)
    data[6:18, 6:18, 6:18] += 300.0
    return Volume(data, np.diag([1.0, 1.0, 1.0, 1.0]))


def _labels(shape=(24, 24, 24), codes=(1, 2, 3, 4, 5, 6)) -> Volume:
    data = np.zeros(shape, np.uint8)
    for i, code in enumerate(codes):
        data[2 + 3 * i:4 + 3 * i, 4:20, 4:20] = code
    return Volume(data, np.eye(4))


def _mri(folder: Path, subject: Path, template: Path | None = None,
         labels: Path | None = None) -> list[str]:
    if template is None:
        template = folder / "template.nii.gz"
        write_volume(template, _volume(seed=1))
    if labels is None:
        labels = folder / "template_labels.nii.gz"
        write_volume(labels, _labels())
    return ["mri", str(subject), "--template-scan", str(template), "--template-labels",
            str(labels), "--out", str(folder / "mri_out")]


def _nrsfm(path: Path, folder: Path) -> list[str]:
    return ["nrsfm", str(path), "--out", str(folder / "shapes.npz")]


def _tracks(path: Path, uv, visible=None) -> Path:
    uv = np.asarray(uv, float)
    arrays = {"uv": uv}
    if visible is not None:
        arrays["visible"] = np.asarray(visible, bool)
    np.savez(path, **arrays)
    return path


def _good_uv(frames: int = 30, points: int = 20, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = rng.normal(0.0, 50.0, (points, 3))
    uv = np.empty((1, frames, points, 2))
    for f in range(frames):
        a = 0.1 * f
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0]])
        uv[0, f] = shape @ R.T + 320.0
    return uv


# -- the cases ------------------------------------------------------------------------------------

def c3d_random_bytes(folder):
    path = _random_bytes(folder / "noise.c3d")
    return BadInput(["info", str(path)], path.name, "c3d", path)


def c3d_empty(folder):
    path = folder / "empty.c3d"
    path.write_bytes(b"")
    return BadInput(["info", str(path)], path.name, "empty", path)


def c3d_header_only(folder):
    path = _write_trial(folder / "header_only.c3d")
    path.write_bytes(path.read_bytes()[:512])
    return BadInput(["info", str(path)], path.name, "truncated", path)


def c3d_truncated_data(folder):
    path = _cut(_write_trial(folder / "truncated.c3d", _trial(400)), 0.6)
    return BadInput(["info", str(path)], path.name, "truncated", path)


def c3d_corrupt_parameters(folder):
    path = _write_trial(folder / "bad_parameters.c3d")
    data = bytearray(path.read_bytes())
    data[512 + 4:1024] = np.random.default_rng(3).integers(0, 256, 508, np.uint8).tobytes()
    path.write_bytes(bytes(data))
    return BadInput(["info", str(path)], path.name, "parameter", path)


def trc_random_text(folder):
    path = folder / "notes.trc"
    path.write_text("this is not a marker file\njust some notes\n")
    return BadInput(["info", str(path)], path.name, "trc", path)


def trc_truncated(folder):
    path = _cut(_write_trial(folder / "truncated.trc", _trial(200)), 0.5)
    return BadInput(["info", str(path)], path.name, "truncated", path)


def trc_text_in_data(folder):
    path = _write_trial(folder / "text_cell.trc")
    lines = path.read_text().splitlines()
    cells = lines[8].split("\t")
    cells[3] = "n/a?"
    lines[8] = "\t".join(cells)
    path.write_text("\n".join(lines) + "\n")
    return BadInput(["info", str(path)], path.name, "not numeric", path)


def trc_marker_count_mismatch(folder):
    path = _write_trial(folder / "count.trc")
    lines = path.read_text().splitlines()
    values = lines[2].split("\t")
    values[3] = "7"                          # NumMarkers says 7, the names say 4
    lines[2] = "\t".join(values)
    path.write_text("\n".join(lines) + "\n")
    return BadInput(["info", str(path)], path.name, "NumMarkers", path)


def markers_missing_file(folder):
    path = folder / "no_such_trial.c3d"
    return BadInput(["info", str(path)], path.name, "no such file", path)


def markers_unknown_suffix(folder):
    path = folder / "trial.xlsx"
    path.write_bytes(b"PK\x03\x04")
    return BadInput(["info", str(path)], path.name, "unsupported suffix", path)


def segment_two_markers(folder):
    path = _write_trial(folder / "trial.trc")
    return BadInput(_correct(path, folder, "thigh=A,B"), "--segment", "at least 3")


def segment_unknown_marker(folder):
    path = _write_trial(folder / "trial.trc")
    return BadInput(_correct(path, folder, "thigh=A,B,Z"), "trial.trc", "Z")


def segment_duplicate_marker(folder):
    path = _write_trial(folder / "trial.trc")
    return BadInput(_correct(path, folder, "thigh=A,B,B,C"), "--segment", "B")


def segment_given_twice(folder):
    path = _write_trial(folder / "trial.trc")
    return BadInput(_correct(path, folder, "thigh=A,B,C", "--segment", "thigh=B,C,D"),
                    "--segment", "twice")


def markers_duplicate_names(folder):
    path = _write_trial(folder / "duplicates.trc")
    lines = path.read_text().splitlines()
    lines[3] = lines[3].replace("\tB\t", "\tA\t", 1)
    path.write_text("\n".join(lines) + "\n")
    return BadInput(["info", str(path)], path.name, "A", path)


def markers_fewer_than_three_seen(folder):
    trial = _trial()
    xyz = np.array(trial.xyz)
    xyz[:, 1:] = np.nan                      # only A is ever seen
    path = _write_trial(folder / "one_seen.trc", Markers(trial.names, trial.time, xyz))
    return BadInput(_correct(path, folder), "thigh", "at least 3")


def markers_collinear(folder):
    trial = _trial()
    t = np.arange(4, dtype=float)[None, :, None]
    xyz = np.array(trial.xyz)[:, :1] + t * np.array([30.0, 0.0, 0.0])   # all on one line
    path = _write_trial(folder / "collinear.trc", Markers(trial.names, trial.time, xyz))
    return BadInput(_correct(path, folder), "thigh", "collinear")


def markers_in_metres(folder):
    trial = _trial()
    path = folder / "metres_as_mm.trc"
    write_markers(path, Markers(trial.names, trial.time, np.array(trial.xyz) / 1000.0))
    return BadInput(_correct(path, folder), "thigh", "metres")


def markers_reference_out_of_range(folder):
    path = _write_trial(folder / "trial.trc")
    return BadInput(_correct(path, folder, "thigh=A,B,C,D", "--reference", "999"),
                    "--reference", "999")


def output_exists(folder):
    path = _write_trial(folder / "trial.trc")
    out = folder / "poses.npz"
    out.write_bytes(b"earlier results")
    return BadInput(_correct(path, folder), out.name, "--overwrite")


def nifti_random_bytes(folder):
    path = _random_bytes(folder / "noise.nii")
    return BadInput(["info", str(path)], path.name, "not a NIfTI")


def nifti_truncated(folder):
    path = folder / "truncated.nii"
    write_volume(path, _volume())
    _cut(path, 0.5)
    return BadInput(["info", str(path)], path.name, "truncated")


def nifti_gzip_truncated(folder):
    path = folder / "truncated.nii.gz"
    write_volume(path, _volume())
    _cut(path, 0.5)
    return BadInput(["info", str(path)], path.name, "truncated")


def nifti_huge_header(folder):
    """A header that claims 32,767^3 voxels (70 TB) over a file of a few bytes: refused before
    anything is allocated."""
    import nibabel as nib

    path = folder / "huge.nii"
    header = nib.Nifti1Image(np.zeros((2, 2, 2), np.int16), np.eye(4)).header
    header.set_data_shape((32767, 32767, 32767))          # int16: 70 TB
    path.write_bytes(header.binaryblock + b"\0" * 4 + b"\0" * 16)
    return BadInput(["info", str(path)], path.name, "70.4 TB")


def volume_constant(folder):
    path = folder / "constant.nii.gz"
    write_volume(path, Volume(np.full((24, 24, 24), 7.0, np.float32), np.eye(4)))
    return BadInput(_mri(folder, path), "SUBJECT", "constant")


def volume_nan(folder):
    path = folder / "nan.nii.gz"
    data = _volume().data.copy()
    data[:] = np.nan
    import nibabel as nib
    nib.save(nib.Nifti1Image(data, np.eye(4)), path)
    return BadInput(_mri(folder, path), path.name, "finite")


def volume_empty(folder):
    path = folder / "empty_volume.npz"
    np.savez(path, skel_kind=np.array("Volume"), skel_version=np.array(1),
             data=np.zeros((0, 24, 24), np.float32), affine=np.eye(4))
    return BadInput(["info", str(path)], path.name, "non-empty")


def volume_not_3d(folder):
    path = folder / "slice.nii.gz"
    import nibabel as nib
    nib.save(nib.Nifti1Image(np.ones((24, 24), np.float32), np.eye(4)), path)
    return BadInput(["info", str(path)], path.name, "3")


def template_missing_label(folder):
    subject = folder / "subject.nii.gz"
    write_volume(subject, _volume())
    labels = folder / "no_patella.nii.gz"
    write_volume(labels, _labels(codes=(1, 2, 3, 4)))
    return BadInput(_mri(folder, subject, labels=labels), "--template-labels", "patella")


def template_labels_other_grid(folder):
    subject = folder / "subject.nii.gz"
    write_volume(subject, _volume())
    labels = folder / "other_grid.nii.gz"
    write_volume(labels, _labels(shape=(20, 24, 24)))
    return BadInput(_mri(folder, subject, labels=labels), "--template-labels", "grid")


def template_labels_flipped(folder):
    """The labels' affine mirrors the scan's: a mismatched orientation."""
    subject = folder / "subject.nii.gz"
    write_volume(subject, _volume())
    lab = _labels()
    labels = folder / "flipped_labels.nii.gz"
    write_volume(labels, Volume(lab.data, np.diag([-1.0, 1.0, 1.0, 1.0])))
    return BadInput(_mri(folder, subject, labels=labels), "--template-labels", "grid")


def dicom_empty_folder(folder):
    path = folder / "dicom_empty"
    path.mkdir()
    return BadInput(["info", str(path)], path.name, "dicom")


def dicom_random_files(folder):
    path = folder / "dicom_noise"
    path.mkdir()
    for i in range(3):
        _random_bytes(path / f"IM{i:04d}.dcm", 2048, seed=i)
    return BadInput(["info", str(path)], path.name, "dicom")


def dicom_truncated_pixels(folder):
    """A real-looking series whose one slice lost the end of its pixel data."""
    path = folder / "dicom_cut"
    _dicom_series(path)
    _cut(sorted(path.glob("*.dcm"))[1], 0.7)
    return BadInput(["info", str(path)], path.name, "pixel data")


def _dicom_series(folder: Path, n: int = 4) -> None:
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, MRImageStorage, generate_uid

    folder.mkdir()
    series, study = generate_uid(), generate_uid()
    for k in range(n):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = MRImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(str(folder / f"IM{k:04d}.dcm"), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID, ds.SOPInstanceUID = MRImageStorage, meta.MediaStorageSOPInstanceUID
        ds.SeriesInstanceUID, ds.StudyInstanceUID, ds.Modality = series, study, "MR"
        ds.Rows, ds.Columns = 16, 16
        ds.PixelSpacing = ["1", "1"]
        ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
        ds.ImagePositionPatient = ["0", "0", str(2.0 * k)]
        ds.SliceThickness = "2"
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
        ds.PixelData = (np.arange(256, dtype=np.uint16) + k).tobytes()
        ds.save_as(folder / f"IM{k:04d}.dcm", enforce_file_format=True)


def npz_random_bytes(folder):
    path = _random_bytes(folder / "noise.npz")
    return BadInput(_nrsfm(path, folder), path.name, "not an NPZ")


def npz_truncated(folder):
    path = _cut(_tracks(folder / "tracks_cut.npz", _good_uv(200, 50)), 0.5)
    return BadInput(_nrsfm(path, folder), path.name, "not a readable NPZ")


def npz_pickled_object(folder):
    path = folder / "pickled.npz"
    np.savez(path, uv=np.array([{"x": 1}], dtype=object))
    return BadInput(["nrsfm", str(path), "--out", str(folder / "shapes.npz")], path.name,
                    "pickle")


def npz_gzip_not_zip(folder):
    path = folder / "tracks.npz"
    path.write_bytes(gzip.compress(b"uv,visible\n1,2\n"))
    return BadInput(_nrsfm(path, folder), path.name, "not an NPZ")


def tracks_missing_uv(folder):
    path = folder / "no_uv.npz"
    np.savez(path, xy=np.zeros((10, 5, 2)))
    return BadInput(_nrsfm(path, folder), path.name, "uv")


def tracks_all_occluded(folder):
    uv = _good_uv()
    path = _tracks(folder / "occluded.npz", uv, np.zeros(uv.shape[:3], bool))
    return BadInput(["nrsfm", str(path), "--basis", "2", "--out", str(folder / "shapes.npz")],
                    path.name, "visible")


def tracks_nan_where_visible(folder):
    uv = _good_uv()
    uv[0, 3, 4] = np.nan
    path = _tracks(folder / "nan_visible.npz", uv, np.ones(uv.shape[:3], bool))
    return BadInput(["nrsfm", str(path), "--out", str(folder / "shapes.npz")], path.name,
                    "finite")


def tracks_k_too_large(folder):
    path = _tracks(folder / "few_points.npz", _good_uv(frames=30, points=8))
    return BadInput(["nrsfm", str(path), "--basis", "6", "--out", str(folder / "shapes.npz")],
                    "--basis", "3K")


def tracks_bad_basis(folder):
    path = _tracks(folder / "tracks.npz", _good_uv())
    return BadInput(["nrsfm", str(path), "--basis", "three", "--out",
                     str(folder / "shapes.npz")], "--basis", "auto")


def mesh_random_bytes(folder):
    path = _random_bytes(folder / "noise.stl", 300)
    return BadInput(["info", str(path)], path.name, "triangles")


def mesh_truncated_ply(folder):
    path = folder / "cut.ply"
    v = np.random.default_rng(0).normal(size=(200, 3))
    f = np.random.default_rng(1).integers(0, 200, (300, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    write_mesh(path, Mesh(v, f))
    _cut(path, 0.5)
    return BadInput(["info", str(path)], path.name, "not a readable PLY")


def mesh_no_faces(folder):
    path = folder / "points.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                    "property float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    return BadInput(["info", str(path)], path.name, "triangles")


def npz_unknown_kind(folder):
    path = folder / "mystery.npz"
    write_npz(path, _volume())
    arrays = dict(np.load(path, allow_pickle=False))
    arrays["skel_kind"] = np.array("Spaceship")
    np.savez(path, **arrays)
    return BadInput(["info", str(path)], path.name, "Spaceship")


def _video(path: Path, frames: int = 12) -> Path:
    from skel.synth.video import plane, write_video

    write_video(path, plane(frames=frames).frames)
    return path


def _track(video: Path, folder: Path, *extra) -> list[str]:
    return ["track", str(video), "--rank", "3", "--out", str(folder / "tracks.npz"), *extra]


def video_random_bytes(folder):
    path = _random_bytes(folder / "noise.avi", 20_000)
    return BadInput(_track(path, folder, "--features", "auto"), path.name, "video")


def video_truncated(folder):
    path = _cut(_video(folder / "cut.avi", frames=30), 0.05)
    return BadInput(_track(path, folder, "--features", "auto"), path.name, "video")


def video_missing(folder):
    path = folder / "no_such_video.mp4"
    return BadInput(_track(path, folder, "--features", "auto"), path.name, "no such file")


def features_outside_image(folder):
    video = _video(folder / "plane.avi")
    features = folder / "features.csv"
    features.write_text("x,y\n10,10\n500,20\n")          # the frames are 200 x 200
    return BadInput(_track(video, folder, "--features", str(features)), "outside", "200")


def features_csv_without_header(folder):
    video = _video(folder / "plane.avi")
    features = folder / "points.csv"
    features.write_text("10,10\n20,20\n")
    return BadInput(_track(video, folder, "--features", str(features)), features.name, "x,y")


CASES: dict[str, Callable[[Path], BadInput]] = {
    fn.__name__: fn for fn in (
        c3d_random_bytes, c3d_empty, c3d_header_only, c3d_truncated_data, c3d_corrupt_parameters,
        trc_random_text, trc_truncated, trc_text_in_data, trc_marker_count_mismatch,
        markers_missing_file, markers_unknown_suffix, markers_duplicate_names,
        segment_two_markers, segment_unknown_marker, segment_duplicate_marker,
        segment_given_twice, markers_fewer_than_three_seen, markers_collinear,
        markers_in_metres, markers_reference_out_of_range, output_exists,
        nifti_random_bytes, nifti_truncated, nifti_gzip_truncated, nifti_huge_header,
        volume_constant, volume_nan, volume_empty, volume_not_3d,
        template_missing_label, template_labels_other_grid, template_labels_flipped,
        dicom_empty_folder, dicom_random_files, dicom_truncated_pixels,
        npz_random_bytes, npz_truncated, npz_pickled_object, npz_gzip_not_zip,
        tracks_missing_uv, tracks_all_occluded, tracks_nan_where_visible, tracks_k_too_large,
        tracks_bad_basis, mesh_random_bytes, mesh_truncated_ply, mesh_no_faces,
        npz_unknown_kind, video_random_bytes, video_truncated, video_missing,
        features_outside_image, features_csv_without_header)
}


def main() -> None:
    """Print each case and the message `skel` gives for it."""
    import contextlib
    import io
    import tempfile

    from skel.cli import main as skel

    for name, make in CASES.items():
        with tempfile.TemporaryDirectory() as tmp:
            case = make(Path(tmp))
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                try:
                    code = skel(case.argv)
                except SystemExit as exc:      # argparse usage errors
                    code = exc.code
            message = err.getvalue().strip().replace(tmp + "/", "")
            print(f"{name}\t{code}\t{message}")


if __name__ == "__main__":
    main()

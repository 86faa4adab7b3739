"""Skel's own formats in skel.io: POSES, SHAPES (as each command writes it), TRACKS, named points,
POINTS and the rig TOML, each read back as written."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import make_transform
from skel.io import (read_mri_markers_csv, read_points, read_poses, read_rig, read_shapes,
                     read_tracks, write_npz, write_points, write_points_csv, write_poses,
                     write_rig, write_shapes, write_tracks)
from skel.types import Correction, Poses, Shapes, Tracks


def correction(n=12, seed=0) -> Correction:
    rng = np.random.default_rng(seed)
    time = np.arange(n) / 100.0
    poses = {}
    for name in ("thigh", "shank"):
        T = make_transform(Rotation.random(n, random_state=rng).as_matrix(),
                           rng.uniform(-500, 500, (n, 3)))
        T[3] = np.nan                                        # a frame without a pose
        poses[name] = Poses(time, T, parent="world", child=name)
    knee = {"flexion": rng.normal(size=n), "adduction": rng.normal(size=n)}
    return Correction(time, poses, "interval", knee, {"thigh_deg": rng.normal(size=n)})


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_poses_round_trip(tmp_path, suffix):
    result = correction()
    path = tmp_path / f"POSES{suffix}"
    write_poses(path, result)
    back = read_poses(path)
    exact = suffix == ".npz"
    np.testing.assert_allclose(back.time, result.time, rtol=0 if exact else 1e-8)
    assert list(back.poses) == ["thigh", "shank"]
    for name, poses in result.poses.items():
        # the CSV keeps 9 significant digits of positions (hundreds of mm) and quaternions
        np.testing.assert_allclose(back.poses[name].matrix, poses.matrix,
                                   rtol=0, atol=0 if exact else 1e-6)
        assert back.poses[name].parent == "world" and back.poses[name].child == name
    assert set(back.knee) == {"flexion", "adduction"} and set(back.forced) == {"thigh_deg"}
    np.testing.assert_allclose(back.knee["flexion"], result.knee["flexion"], rtol=1e-8)
    assert back.method == ("interval" if exact else "")
    with pytest.raises(SkelError, match="exists already"):
        write_poses(path, result)
    with pytest.raises(SkelError, match="expected .npz or .csv"):
        write_poses(tmp_path / "poses.txt", result)


def test_a_csv_that_is_not_poses_is_refused(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("a,b\n1,2\n")
    with pytest.raises(SkelError, match="time_s") as info:
        read_poses(path)
    assert "x.csv" in str(info.value)


def shapes(frames=5, points=7, k=2, seed=1) -> Shapes:
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(k, points, 3))
    coeffs = rng.normal(size=(frames, k))
    return Shapes(np.einsum("fk,kpc->fpc", coeffs, basis), basis, coeffs)


def test_one_shapes_reader_reads_what_every_writer_wrote(tmp_path):
    s = shapes()
    F = len(s.coeffs)
    # skel nrsfm, skel triangulate --shapes, the samples (and their truth), a Shapes container
    write_shapes(tmp_path / "nrsfm.npz", s, method="bmm",
                 extra={"rotations": np.zeros((1, F, 2, 3)), "translations": np.zeros((1, F, 2)),
                        "residual_px": np.array(0.5), "history_px": np.ones(3)})
    write_shapes(tmp_path / "lab.npz", s, method="homogeneous",
                 extra={"T_world_object": np.tile(np.eye(4), (F, 1, 1)), "xyz": s.points})
    write_shapes(tmp_path / "truth.npz", s, method="truth")
    write_npz(tmp_path / "container.npz", s)
    # a file of the old writers: the same keys, written by numpy alone
    np.savez(tmp_path / "old.npz", points=s.points, basis=s.basis, coeffs=s.coeffs,
             method=np.array("bregler"), k=np.array(2))
    for name, method in [("nrsfm", "bmm"), ("lab", "homogeneous"), ("truth", "truth"),
                         ("container", ""), ("old", "bregler")]:
        back, found = read_shapes(tmp_path / f"{name}.npz")
        assert found == method, name
        np.testing.assert_array_equal(back.points, s.points)
        np.testing.assert_array_equal(back.coeffs, s.coeffs)
    with np.load(tmp_path / "nrsfm.npz", allow_pickle=False) as data:
        assert int(data["k"]) == 2 and data["rotations"].shape == (1, F, 2, 3)
    with pytest.raises(SkelError, match="unknown SHAPES.npz arrays"):
        write_shapes(tmp_path / "bad.npz", s, method="x", extra={"colour": np.zeros(3)})


def test_tracks_keep_the_model_positions_and_read_back_unseen_as_nan(tmp_path):
    rng = np.random.default_rng(2)
    uv = rng.uniform(0, 640, (2, 6, 5, 2))
    visible = rng.random((2, 6, 5)) > 0.3
    visible[:, :, 0] = True
    path = tmp_path / "TRACKS.npz"
    write_tracks(path, uv, visible, extra={"kind": np.array(["reliable"] * 5),
                                           "rank": np.array(3), "time": np.arange(6) / 30.0})
    with np.load(path, allow_pickle=False) as data:
        np.testing.assert_array_equal(data["uv"], uv)       # finite everywhere, as written
    tracks = read_tracks(path)
    assert isinstance(tracks, Tracks) and tracks.uv.shape == (2, 6, 5, 2)
    np.testing.assert_array_equal(tracks.uv[visible], uv[visible])
    assert np.isnan(tracks.uv[~visible]).all()
    np.testing.assert_allclose(tracks.time, np.arange(6) / 30.0)
    # one camera without a mask
    np.savez(tmp_path / "one.npz", uv=uv[0])
    assert read_tracks(tmp_path / "one.npz").visible.all()
    np.savez(tmp_path / "nan.npz", uv=np.where(visible[0, ..., None], uv[0], np.nan))
    with pytest.raises(SkelError, match="no 'visible' mask"):
        read_tracks(tmp_path / "nan.npz")
    with pytest.raises(SkelError, match="unknown TRACKS.npz arrays"):
        write_tracks(tmp_path / "bad.npz", uv, visible, extra={"colour": 1})


def test_named_points_csv_round_trips_in_either_header(tmp_path):
    points = {"MRI1": np.array([1.25, -2.5, 30.0]), "MRI2": np.array([4.0, 5.0, 6.125])}
    path = tmp_path / "markers.csv"
    write_points_csv(path, points)
    assert path.read_text().splitlines()[0] == "name,x_mm,y_mm,z_mm"   # what skel mri writes
    back = read_mri_markers_csv(path)
    assert list(back) == ["MRI1", "MRI2"]
    np.testing.assert_allclose(back["MRI2"], points["MRI2"], atol=5e-4)


def test_points_npz_round_trips(tmp_path):
    xyz = np.full((3, 4, 3), np.nan)
    xyz[:, :2] = 1.0
    err = np.where(np.isfinite(xyz[..., 0]), 0.2, np.nan)
    write_points(tmp_path / "POINTS.npz", xyz, err, np.full((3, 4), 2))
    back = read_points(tmp_path / "POINTS.npz")
    np.testing.assert_array_equal(back["xyz"], xyz)
    np.savez(tmp_path / "other.npz", xyz=xyz)
    with pytest.raises(SkelError, match="missing"):
        read_points(tmp_path / "other.npz")


def test_rig_toml_is_plain_toml_in_metres(tmp_path):
    camera = {"name": "cam_a", "size": (640, 480), "matrix": np.diag([800.0, 800.0, 1.0]),
              "distortions": np.zeros(5), "rotation": np.array([0.1, -0.2, 0.3]),
              "translation": np.array([100.0, -250.0, 3000.0]), "fisheye": False}
    path = tmp_path / "rig.toml"
    write_rig(path, [camera], metadata={"error": np.float64(0.25), "board": "x",
                                        "lab_frame": np.int64(0)})
    data = tomllib.loads(path.read_text())
    assert data["cam_1"]["translation"] == [0.1, -0.25, 3.0]
    assert data["metadata"] == {"adjusted": False, "error": 0.25, "board": "x", "lab_frame": 0,
                                "translation_unit": "m"}
    (key, fields), = read_rig(path)
    assert key == "cam_1" and fields["name"] == "cam_a"
    np.testing.assert_allclose(fields["translation"], camera["translation"], rtol=1e-15)
    with pytest.raises(SkelError, match="cannot write nan"):
        write_rig(tmp_path / "nan.toml", [camera], metadata={"error": float("nan")})


def test_what_skel_mri_writes_reads_back(tmp_path):
    from skel.io.mri import (read_registration, read_thickness_csv, read_thickness_maps,
                             write_registration, write_thickness_csv, write_thickness_maps)

    summary = {"mean_mm": 2.25, "sd_mm": 0.5, "p5_mm": 1.0, "p25_mm": 2.0, "p50_mm": 2.25,
               "p75_mm": 2.5, "p95_mm": 3.0, "volume_mm3": 1234.5, "edges_found": 0.875}
    write_thickness_csv(tmp_path / "thickness.csv", {"femoral cartilage": summary})
    assert read_thickness_csv(tmp_path / "thickness.csv") == {"femoral cartilage": summary}
    points, mm = np.arange(12.0).reshape(4, 3), np.array([1.0, 2.0, 3.0, 4.0])
    write_thickness_maps(tmp_path / "maps.npz", {"tibial cartilage": (points, mm)})
    back_points, back_mm = read_thickness_maps(tmp_path / "maps.npz")["tibial cartilage"]
    np.testing.assert_array_equal(back_points, points)
    np.testing.assert_array_equal(back_mm, mm)
    record = {"T_subject_template": np.eye(4).tolist(), "rigid": {"femur": {"rms_mm": 0.5}}}
    write_registration(tmp_path / "registration.json", record)
    assert read_registration(tmp_path / "registration.json") == record
    (tmp_path / "bad.csv").write_text("structure,mean\n")
    with pytest.raises(SkelError, match="header"):
        read_thickness_csv(tmp_path / "bad.csv")


def test_a_chains_file_is_told_from_other_archives(tmp_path):
    from skel.io.chains import is_study

    np.savez(tmp_path / "a.npz", skel_chains=np.array(1))
    np.savez(tmp_path / "b.npz", uv=np.zeros(3))
    (tmp_path / "c.npz").write_bytes(b"not a zip")
    assert is_study(tmp_path / "a.npz")
    assert not is_study(tmp_path / "b.npz") and not is_study(tmp_path / "c.npz")

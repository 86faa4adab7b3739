"""Meshes (PLY, STL, OBJ), NPZ archives of every container, dispatch and safe writing."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import numpy as np
import pytest

import skel.io
from skel.errors import SkelError
from skel.io import (SUPPORTED_SUFFIXES, read, read_markers, read_mesh, read_npz, write,
                     write_markers, write_mesh, write_npz, write_volume)
from skel.types import Markers, Mesh, Poses, Shapes, Tracks, Volume

trimesh = pytest.importorskip("trimesh")


def ball(radius=40.0, centre=(120.0, -35.0, 880.0)) -> Mesh:
    sphere = trimesh.creation.icosphere(subdivisions=2)
    return Mesh(sphere.vertices * radius + centre, sphere.faces, sphere.vertex_normals, "femur")


def poses(n=6) -> Poses:
    angles = np.linspace(0, 1, n)
    matrix = np.tile(np.eye(4), (n, 1, 1))
    matrix[:, 0, 0] = matrix[:, 1, 1] = np.cos(angles)
    matrix[:, 0, 1], matrix[:, 1, 0] = -np.sin(angles), np.sin(angles)
    matrix[:, :3, 3] = np.arange(3 * n).reshape(n, 3)
    matrix[2] = np.nan                                   # pose unknown in frame 2
    return Poses(np.arange(n) / 50, matrix, "world", "tibia")


# -- meshes --------------------------------------------------------------------------------------

@pytest.mark.parametrize("suffix, atol", [(".ply", 2.0**-24), (".obj", 5e-9)])
def test_ply_and_obj_round_trip_keep_vertex_order_faces_and_normals(tmp_path, suffix, atol):
    # PLY through trimesh is float32 (half an ulp: |x| * 2**-24); OBJ keeps 8 decimals.
    mesh = ball()
    write_mesh(tmp_path / f"knee{suffix}", mesh)
    back = read_mesh(tmp_path / f"knee{suffix}")
    scale = np.abs(mesh.vertices).max() if suffix == ".ply" else 1.0
    np.testing.assert_allclose(back.vertices, mesh.vertices, rtol=0, atol=scale * atol * 1.01)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_allclose(back.normals, mesh.normals, atol=1e-6)
    assert back.name == "knee"


def test_stl_round_trip_merges_the_per_face_vertices(tmp_path):
    mesh = ball()
    write_mesh(tmp_path / "knee.stl", mesh)
    back = read_mesh(tmp_path / "knee.stl")
    assert len(back.vertices) == len(mesh.vertices)       # not 3 per face
    assert back.normals is None                           # STL holds face normals only
    # Same triangles in the same order, corners in the same order (float32 positions).
    np.testing.assert_allclose(back.vertices[back.faces], mesh.vertices[mesh.faces], rtol=0,
                               atol=np.abs(mesh.vertices).max() * 2.0**-24 * 1.01)


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_mesh_without_normals_reads_back_without(tmp_path, suffix):
    mesh = Mesh(ball().vertices, ball().faces)
    write_mesh(tmp_path / f"plain{suffix}", mesh)
    assert read_mesh(tmp_path / f"plain{suffix}").normals is None


@pytest.mark.parametrize("suffix", [".ply", ".stl", ".obj"])
@pytest.mark.parametrize("content", ["missing", "empty", "random"])
def test_bad_mesh_files_are_errors_naming_the_file(tmp_path, suffix, content):
    path = tmp_path / f"bad_{content}{suffix}"
    if content == "empty":
        path.write_bytes(b"")
    elif content == "random":
        path.write_bytes(np.random.default_rng(2).integers(0, 256, 3000, np.uint8).tobytes())
    with pytest.raises(SkelError) as info:
        read(path)
    assert path.name in str(info.value)


# -- NPZ -----------------------------------------------------------------------------------------

def containers():
    rng = np.random.default_rng(4)
    xyz = rng.normal(0, 300, (8, 3, 3))
    xyz[2:4, 1] = np.nan
    visible = rng.random((2, 5, 4)) > 0.3
    uv = np.where(visible[..., None], rng.uniform(0, 640, (2, 5, 4, 2)), np.nan)
    basis = rng.normal(size=(2, 4, 3))
    coeffs = rng.normal(size=(6, 2))
    points = np.einsum("fk,kpd->fpd", coeffs, basis)
    return {
        "volume": Volume(rng.integers(-5, 900, (4, 3, 2)).astype(np.int16),
                         np.diag([0.5, 0.5, 2.0, 1.0])),
        "mesh": ball(),
        "mesh_without_normals": Mesh(ball().vertices, ball().faces, name=""),
        "markers": Markers(("KNEE_L", "ANKLE_L", "Hüfte"), np.arange(8) / 100, xyz),
        "poses": poses(),
        "tracks": Tracks(uv, visible),
        "tracks_with_time": Tracks(uv, visible, time=np.arange(5) / 30),
        "shapes": Shapes(points, basis, coeffs),
        "shapes_with_poses": Shapes(points, basis, coeffs, poses()),
    }


def assert_same(a, b):
    assert type(a) is type(b)
    for field in a.__dataclass_fields__:
        x, y = getattr(a, field), getattr(b, field)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, field
            np.testing.assert_array_equal(x, y, err_msg=field)  # NaN equal to NaN
        elif isinstance(x, Poses):
            assert_same(x, y)
        else:
            assert x == y, field


@pytest.mark.parametrize("name", list(containers()))
def test_npz_round_trip_is_exact_for_every_container(tmp_path, name):
    obj = containers()[name]
    write_npz(tmp_path / f"{name}.npz", obj)
    back = read(tmp_path / f"{name}.npz")
    assert_same(obj, back)
    with np.load(tmp_path / f"{name}.npz", allow_pickle=False) as archive:
        assert str(archive["skel_kind"]) == type(obj).__name__
        assert int(archive["skel_version"]) == 1


def test_npz_of_100k_frames_by_40_markers_is_fast(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(100_000, 40, 3))
    markers = Markers(tuple(f"m{k}" for k in range(40)), np.arange(100_000) / 100, xyz)
    write_npz(tmp_path / "big.npz", markers)
    np.testing.assert_array_equal(read_npz(tmp_path / "big.npz").xyz, xyz)


def test_npz_missing_an_array_is_an_error_naming_file_and_key(tmp_path):
    np.savez(tmp_path / "partial.npz", skel_kind=np.array("Markers"), skel_version=np.array(1),
             names=np.array(["a"]), time=np.zeros(1))
    with pytest.raises(SkelError, match="'xyz'") as info:
        read_npz(tmp_path / "partial.npz")
    assert "partial.npz" in str(info.value) and info.value.field == "xyz"


def test_npz_without_skel_kind_is_an_error(tmp_path):
    np.savez(tmp_path / "plain.npz", xyz=np.zeros((2, 1, 3)))
    with pytest.raises(SkelError, match="skel_kind") as info:
        read(tmp_path / "plain.npz")
    assert "plain.npz" in str(info.value)


class Canary:
    """Unpickling this touches a file: proof that a reader unpickled."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.path),))


def test_npz_holding_an_object_array_is_refused_without_unpickling(tmp_path):
    canary = tmp_path / "unpickled"
    payload = np.array([Canary(canary)], dtype=object)
    np.savez(tmp_path / "evil.npz", skel_kind=np.array("Markers"), skel_version=np.array(1),
             names=payload, time=np.zeros(1), xyz=np.zeros((1, 1, 3)))
    with pytest.raises(SkelError, match="pickle") as info:
        read(tmp_path / "evil.npz")
    assert "evil.npz" in str(info.value)
    assert not canary.exists()


@pytest.mark.parametrize("content", ["missing", "empty", "random"])
def test_bad_npz_is_an_error_naming_the_file(tmp_path, content):
    path = tmp_path / f"bad_{content}.npz"
    if content == "empty":
        path.write_bytes(b"")
    elif content == "random":
        path.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)
    with pytest.raises(SkelError) as info:
        read_npz(path)
    assert path.name in str(info.value)


def test_npz_refuses_tracks_with_camera_models(tmp_path):
    tracks = Tracks(np.zeros((1, 2, 3, 2)), np.ones((1, 2, 3), bool), cameras=("pinhole",))
    with pytest.raises(SkelError, match="camera"):
        write_npz(tmp_path / "t.npz", tracks)


# -- dispatch ------------------------------------------------------------------------------------

def test_unknown_suffix_is_an_error_listing_the_supported_ones(tmp_path):
    path = tmp_path / "trial.xlsx"
    path.write_bytes(b"whatever")
    with pytest.raises(SkelError) as info:
        read(path)
    message = str(info.value)
    assert "trial.xlsx" in message
    assert all(suffix in message for suffix in SUPPORTED_SUFFIXES)


def test_read_dispatches_on_suffix_case_insensitively(tmp_path):
    markers = containers()["markers"]
    write_markers(tmp_path / "TRIAL.TRC", markers)
    assert isinstance(read(tmp_path / "TRIAL.TRC"), Markers)
    write(tmp_path / "bone.PLY", ball())
    assert isinstance(read(tmp_path / "bone.PLY"), Mesh)
    write(tmp_path / "scan.nii.gz", containers()["volume"])
    assert isinstance(read(tmp_path / "scan.nii.gz"), Volume)
    write(tmp_path / "pose.npz", poses())
    assert isinstance(read(tmp_path / "pose.npz"), Poses)
    with pytest.raises(SkelError, match="unsupported suffix"):
        write(tmp_path / "pose.trc", poses())


def test_importing_core_io_loads_no_heavy_library():
    code = ("import sys, skel.io\n"
            "heavy = [m for m in ('ezc3d', 'nibabel', 'pydicom', 'trimesh') if m in sys.modules]\n"
            "assert not heavy, heavy")
    root = pathlib.Path(skel.io.__file__).parents[2]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=root)


# -- writing safely ------------------------------------------------------------------------------

WRITERS = {
    "trial.c3d": lambda p, **kw: write_markers(p, containers()["markers"], **kw),
    "trial.trc": lambda p, **kw: write_markers(p, containers()["markers"], **kw),
    "scan.nii": lambda p, **kw: write_volume(p, containers()["volume"], **kw),
    "scan.nii.gz": lambda p, **kw: write_volume(p, containers()["volume"], **kw),
    "bone.ply": lambda p, **kw: write_mesh(p, ball(), **kw),
    "bone.stl": lambda p, **kw: write_mesh(p, ball(), **kw),
    "bone.obj": lambda p, **kw: write_mesh(p, ball(), **kw),
    "poses.npz": lambda p, **kw: write_npz(p, poses(), **kw),
}


@pytest.mark.parametrize("name", list(WRITERS))
def test_writers_refuse_to_overwrite_unless_asked(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"precious")
    with pytest.raises(SkelError, match="exists already") as info:
        WRITERS[name](path)
    assert name in str(info.value)
    assert path.read_bytes() == b"precious"
    WRITERS[name](path, overwrite=True)
    assert path.read_bytes() != b"precious"
    read(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]   # no temporary left over


def test_a_write_failing_midway_leaves_the_old_file_intact(tmp_path, monkeypatch):
    path = tmp_path / "poses.npz"
    write_npz(path, poses())
    before = path.read_bytes()

    def broken_savez(file, **arrays):
        file.write(b"PK\x03\x04 half an archive")
        raise KeyboardInterrupt   # the user pressed Ctrl-C mid-write

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(KeyboardInterrupt):
        write_npz(path, poses(), overwrite=True)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["poses.npz"]


def test_a_c3d_write_failing_inside_ezc3d_leaves_the_old_file_intact(tmp_path, monkeypatch):
    ezc3d = pytest.importorskip("ezc3d")
    path = tmp_path / "trial.c3d"
    write_markers(path, containers()["markers"])
    before = path.read_bytes()

    def broken_write(self, target, **kwargs):
        pathlib.Path(target).write_bytes(b"\x02\x50 partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(ezc3d.c3d, "write", broken_write)
    with pytest.raises(SkelError, match="disk full"):
        write_markers(path, containers()["markers"], overwrite=True)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["trial.c3d"]
    assert read_markers(path).names == containers()["markers"].names

"""Property-based tests (hypothesis): invariances of the fits, exact recovery, unit round trips,
and readers that fail only with Skel's own error, whatever bytes they are given."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import fit_rigid, invert_transform, make_transform, transform_points

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def _pose(rng, reach_mm=1000.0) -> np.ndarray:
    return make_transform(Rotation.random(random_state=rng).as_matrix(),
                          rng.uniform(-reach_mm, reach_mm, 3))


def _cluster(rng, m) -> np.ndarray:
    """m markers spread over tens of mm (well conditioned: no near-collinear sets; 3 markers
    span a plane, more span a volume)."""
    while True:
        local = rng.normal(0.0, 50.0, (m, 3))
        s = np.linalg.svd(local - local.mean(axis=0), compute_uv=False)
        if s[min(m - 2, 2)] > 0.2 * s[0]:
            return local


# -- rigid fit ------------------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(seed=seeds, m=st.integers(3, 16))
def test_fit_rigid_recovers_any_rigid_motion_exactly(seed, m):
    rng = np.random.default_rng(seed)
    local, T = _cluster(rng, m), _pose(rng)
    T_fit, rms = fit_rigid(local, transform_points(T, local)[None])      # one frame
    T_fit, rms = T_fit[0], float(np.squeeze(rms))
    # float64 arithmetic on coordinates of ~1000 mm: errors of ~1e-12 relative
    np.testing.assert_allclose(T_fit, T, atol=1e-9)
    assert rms < 1e-9


@settings(max_examples=60, deadline=None)
@given(seed=seeds, m=st.integers(3, 16))
def test_fit_rigid_is_invariant_to_rigid_motion_of_the_model(seed, m):
    """Moving the model points by G changes the fitted transform by G^-1 and nothing else."""
    rng = np.random.default_rng(seed)
    local = _cluster(rng, m)
    observed = transform_points(_pose(rng), local) + rng.normal(0.0, 1.0, local.shape)
    G = _pose(rng)
    T, rms = fit_rigid(local, observed[None])
    T_moved, rms_moved = fit_rigid(transform_points(G, local), observed[None])
    np.testing.assert_allclose(T_moved[0], T[0] @ invert_transform(G), atol=1e-7)
    np.testing.assert_allclose(rms_moved, rms, rtol=1e-9, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(seed=seeds, method=st.sampled_from(["rigid", "pct"]))
def test_bone_poses_move_with_the_lab(seed, method):
    """The whole trial moved by a rigid G (another lab origin): every bone pose is G T."""
    from skel.mocap.correct import bone_poses

    rng = np.random.default_rng(seed)
    while True:          # principal moments at least 10% apart: the cluster frame is defined
        local = rng.normal(0.0, [80.0, 40.0, 15.0], (6, 3))
        moments = np.linalg.eigvalsh(np.cov((local - local.mean(0)).T))
        if np.all(np.diff(moments) > 0.1 * moments[-1]):
            break
    T_true = np.stack([_pose(rng, 300.0) for _ in range(12)])
    xyz = transform_points(T_true, local) + rng.normal(0.0, 0.5, (12, 6, 3))
    G = _pose(rng)
    T = bone_poses(xyz, reference=0, method=method)
    T_moved = bone_poses(transform_points(G, xyz), reference=0, method=method)
    np.testing.assert_allclose(T_moved, G @ T, atol=1e-6)


# -- factorisation --------------------------------------------------------------------------------

@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=seeds, k=st.integers(1, 2))
def test_homogeneous_factorisation_recovers_noise_free_shapes_and_moves_with_the_lab(seed, k):
    from skel.nrsfm.homogeneous import homogeneous_factorization

    rng = np.random.default_rng(seed)
    n, p = 40, 10
    # the module's gauge: modes centred and free of an infinitesimal rotation of the mean shape
    # (a mode with one is only approximately a deformation), coefficients of zero mean
    mean = _cluster(rng, p)
    centred = mean - mean.mean(axis=0)
    inertia = np.sum(centred ** 2) * np.eye(3) - centred.T @ centred
    modes = rng.normal(0.0, 5.0, (k - 1, p, 3))
    for mode in modes:
        mode -= mode.mean(axis=0)
        mode -= np.cross(np.linalg.solve(inertia, np.cross(centred, mode).sum(axis=0)), centred)
    basis = np.concatenate([mean[None], modes])
    coeffs = np.c_[np.ones(n), rng.normal(size=(n, k - 1))]
    coeffs[:, 1:] -= coeffs[:, 1:].mean(axis=0)
    T = np.stack([_pose(rng, 300.0) for _ in range(n)])
    xyz = transform_points(T, np.einsum("nk,kpj->npj", coeffs, basis))
    fit = homogeneous_factorization(xyz, k=k)
    # rank 3K+1 data is reproduced to round-off (1e-6 of the ~300 mm scale, loose for the
    # iterative refinement's stopping rule)
    assert fit.rms_mm < 1e-4
    np.testing.assert_allclose(fit.points, xyz, atol=1e-3)
    G = _pose(rng)
    moved = homogeneous_factorization(transform_points(G, xyz), k=k)
    np.testing.assert_allclose(moved.points, transform_points(G, xyz), atol=1e-3)


# -- units ----------------------------------------------------------------------------------------

MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "dm": 100.0, "m": 1000.0, "in": 25.4}


@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=seeds, unit=st.sampled_from(["mm", "cm", "dm", "m", "in"]))
def test_unit_conversion_is_idempotent(tmp_path, seed, unit):
    """A TRC in any unit reads in mm; writing that (mm) and reading again changes nothing."""
    from skel.io import read_markers, write_markers
    from skel.types import Markers

    rng = np.random.default_rng(seed)
    values = rng.uniform(-2.0, 2.0, (5, 3, 3))
    first = tmp_path / f"in_{unit}_{seed}.trc"
    write_markers(first, Markers(["a", "b", "c"], np.arange(5) / 100.0, values),
                  overwrite=True)
    text = first.read_text().replace("\tmm\t", f"\t{unit}\t", 1)   # same numbers, other unit
    first.write_text(text)
    in_mm = read_markers(first)
    # the factors written out here, not the reader's own table: an inch is 25.4 mm exactly
    np.testing.assert_allclose(in_mm.xyz, values * MM_PER_UNIT[unit], rtol=1e-9)
    again = tmp_path / f"again_{unit}_{seed}.trc"
    write_markers(again, in_mm, overwrite=True)
    once_more = tmp_path / f"once_more_{unit}_{seed}.trc"
    twice = read_markers(again)
    write_markers(once_more, twice, overwrite=True)
    np.testing.assert_allclose(twice.xyz, in_mm.xyz, rtol=1e-9)
    assert np.array_equal(read_markers(once_more).xyz, twice.xyz)       # a fixed point


# -- readers on arbitrary bytes -------------------------------------------------------------------

SUFFIXES = [".c3d", ".trc", ".nii", ".nii.gz", ".npz", ".ply", ".stl", ".obj"]


def _read_or_refuse(path):
    from skel.io import read

    try:
        read(path)
    except SkelError as exc:
        assert str(exc).startswith(str(path)), str(exc)   # the message names the file


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=3000), suffix=st.sampled_from(SUFFIXES))
def test_readers_fail_only_with_skel_error_on_random_bytes(tmp_path, data, suffix):
    path = tmp_path / f"random{suffix}"
    path.write_bytes(data)
    _read_or_refuse(path)


def _valid_files(folder):
    """One valid small file per format."""
    from skel.io import write_markers, write_mesh, write_npz, write_volume
    from skel.types import Markers, Mesh, Tracks, Volume

    rng = np.random.default_rng(0)
    markers = Markers(["a", "b", "c"], np.arange(20) / 100.0, rng.normal(0, 50, (20, 3, 3)))
    volume = Volume(rng.normal(size=(6, 5, 4)).astype(np.float32), np.eye(4))
    mesh = Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]),
                np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    out = {}
    for suffix, write, obj in ((".c3d", write_markers, markers), (".trc", write_markers, markers),
                               (".nii", write_volume, volume), (".nii.gz", write_volume, volume),
                               (".ply", write_mesh, mesh), (".stl", write_mesh, mesh),
                               (".obj", write_mesh, mesh)):
        path = folder / f"valid{suffix}"
        write(path, obj)
        out[suffix] = path.read_bytes()
    path = folder / "valid.npz"
    write_npz(path, Tracks(rng.normal(size=(1, 4, 3, 2)), np.ones((1, 4, 3), bool)))
    out[".npz"] = path.read_bytes()
    return out


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory):
    return _valid_files(tmp_path_factory.mktemp("valid"))


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(suffix=st.sampled_from(SUFFIXES), cut=st.floats(0.0, 1.0),
       flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=6))
def test_readers_fail_only_with_skel_error_on_damaged_files(tmp_path, valid_files, suffix, cut,
                                                            flips):
    """A valid file cut short and with some bytes changed: read, or refused by SkelError."""
    data = bytearray(valid_files[suffix])
    for where, value in flips:
        if data:
            data[min(int(where * len(data)), len(data) - 1)] = value
    path = tmp_path / f"damaged{suffix}"
    path.write_bytes(bytes(data[:max(1, int(cut * len(data)))] if cut < 1.0 else data))
    _read_or_refuse(path)

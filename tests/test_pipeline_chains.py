"""skel.pipeline.chains, skel.pipeline.shapes and the samples of skel.synth.samples: what the Blender add-on draws, without Blender."""

from __future__ import annotations

import numpy as np
import pytest

from skel.errors import SkelError
from skel.pipeline.chains import CHAIN_METHODS, read_study, write_study
from skel.pipeline.shapes import align_to, read_shapes, write_shapes_npz
from skel.synth.samples import knee_flexion_steps, knee_flexion_study
from skel.types import Shapes


@pytest.fixture(scope="module")
def study():
    return knee_flexion_study(duration_s=1.0, rate_hz=20.0, mri_scale=0.3, artefact_mm=0.0,
                              noise_mm=0.0)


def test_without_artefact_every_method_puts_the_mri_meshes_on_the_true_bones(study):
    for method in CHAIN_METHODS:
        for segment, meshes in study.meshes.items():
            composed = study.chains[method][segment].compose().matrix
            centre = np.r_[meshes[0].vertices.mean(axis=0), 1.0]
            error = np.linalg.norm((composed - study.truth[segment]) @ centre, axis=1)
            assert error.max() < 1.0, (method, segment, error.max())   # mm


def test_meshes_ride_their_segments(study):
    names = {s: [m.name for m in meshes] for s, meshes in study.meshes.items()}
    assert names == {"thigh": ["femur", "femoral cartilage", "patella", "patellar cartilage"],
                     "shank": ["tibia", "tibial cartilage"]}
    assert study.fixed == "shank"


def test_chains_file_round_trips(study, tmp_path):
    path = tmp_path / "k_CHAINS.npz"
    write_study(path, study)
    back = read_study(path)
    assert back.methods == study.methods and back.segments == study.segments
    for method in study.methods:
        for segment in study.segments:
            np.testing.assert_array_equal(back.chains[method][segment].compose().matrix,
                                          study.chains[method][segment].compose().matrix)
    np.testing.assert_array_equal(back.meshes["shank"][0].faces, study.meshes["shank"][0].faces)
    with pytest.raises(SkelError, match="exists already"):
        write_study(path, study)


def test_a_file_that_is_not_a_chains_file_is_refused(tmp_path):
    path = tmp_path / "x.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(SkelError, match="not a CHAINS.npz"):
        read_study(path)
    np.savez(path, skel_chains=np.array(1), time=np.zeros(2))
    with pytest.raises(SkelError, match="missing"):
        read_study(path)


def test_steps_report_progress_then_return_the_study():
    steps = knee_flexion_steps(duration_s=0.5, rate_hz=20.0, mri_scale=0.3, methods=("rigid",))
    seen = []
    while True:
        try:
            seen.append(next(steps))
        except StopIteration as end:
            study = end.value
            break
    assert [done for _, done, _ in seen] == list(range(len(seen)))
    assert study.methods == ("rigid",)


def test_alignment_undoes_rotation_reflection_and_scale():
    rng = np.random.default_rng(3)
    basis = rng.normal(size=(3, 40, 3)) * [[[50.0]], [[5.0]], [[5.0]]]
    basis -= basis.mean(axis=1, keepdims=True)
    coeffs = np.c_[np.ones(10), rng.normal(size=(10, 2))]
    truth = Shapes(np.einsum("fk,kpc->fpc", coeffs, basis), basis, coeffs)
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0] @ np.diag([1.0, 1.0, -1.0])
    est_basis = basis @ Q.T * 0.02
    estimate = Shapes(np.einsum("fk,kpc->fpc", coeffs, est_basis), est_basis, coeffs)
    aligned = align_to(estimate, truth)
    np.testing.assert_allclose(aligned.points, truth.points, atol=1e-9)
    np.testing.assert_array_equal(aligned.coeffs, coeffs)


def test_shapes_file_round_trips_and_names_what_is_missing(tmp_path):
    shapes = Shapes(np.zeros((2, 3, 3)), np.zeros((1, 3, 3)), np.ones((2, 1)))
    write_shapes_npz(tmp_path / "s.npz", shapes, method="truth")
    back, method = read_shapes(tmp_path / "s.npz")
    assert method == "truth" and back.k == 1
    np.savez(tmp_path / "bad.npz", points=np.zeros((2, 3, 3)))
    with pytest.raises(SkelError, match="basis"):
        read_shapes(tmp_path / "bad.npz")

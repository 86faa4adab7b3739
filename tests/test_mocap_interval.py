"""Interval deformation (skel.mocap.interval; paper eq. 2-8) against known bone motion.

Each test builds its own ground truth: a bone moving through a large rotation, a cluster of 8 skin
markers, and skin artefact that the chosen functional form can represent exactly (every marker
slides over the bone with its own pattern: not a common rigid slide of the cluster), plus white
noise. The bone frame is the cluster frame of the reference posture, so the true bone poses are
the generator's bone poses carried into that frame.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.polynomial import legendre
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import (fit_rigid, invert_transform, make_transform, rotation_angle_deg,
                           transform_points)
from skel.mocap.cluster import cluster_frames, principal_frame
from skel.mocap.interval import interval_poses

RATE_HZ = 100.0


@dataclass
class Trial:
    xyz: np.ndarray            # (N, M, 3) world, mm
    time: np.ndarray           # (N,) s
    reference: np.ndarray      # (M, 3) static reference posture (mean of a static trial), world
    reference_frame: int       # the frame in which the skin is at its reference place
    flexion_deg: np.ndarray    # (N,)
    T_true: np.ndarray         # (N, 4, 4) T_world_bone, bone = cluster frame of `reference`
    T_true_frame: np.ndarray   # (N, 4, 4) T_world_bone, bone = cluster frame of xyz[n_ref]


def _layout(rng, m: int) -> np.ndarray:
    """Markers on the antero-lateral skin of a thigh, in the generator's bone frame (mm), drawn
    until the principal moments are well apart (>= 15 %), so the cluster frame is well defined
    in every frame despite the artefact."""
    while True:
        angle = np.radians(np.linspace(-60.0, 90.0, m) + rng.uniform(-8, 8, m))
        z = np.linspace(-100.0, -330.0, m)[rng.permutation(m)]
        points = np.stack([65.0 * np.cos(angle), 65.0 * np.sin(angle), z], axis=1)
        moments = cluster_frames(points[None]).moments[0]
        if np.all(np.diff(moments) >= 0.15 * moments[2]):
            return points


def make_trial(*, seed: int = 0, n_frames: int = 400, form: str = "harmonic", order: int = 2,
               artefact_mm: tuple[float, float] = (5.0, 15.0), noise_mm: float = 0.1,
               reference_frame: int = 0, common_slide: bool = False,
               n_markers: int = 8) -> Trial:
    rng = np.random.default_rng(seed)
    n = np.arange(n_frames)
    time = n / RATE_HZ
    phase = 2.0 * np.pi * n / n_frames              # one cycle over the trial (period N frames)
    u = 2.0 * n / (n_frames - 1) - 1.0               # normalised time in [-1, 1]
    # knee flexion: two unequal flexion-extension cycles, so that flexion is no function of time
    flexion = 35.0 * (1.0 - np.cos(2 * phase)) * (1.0 + 0.3 * np.sin(phase)) + 5.0

    if form == "poly":  # a non-periodic movement: a rise with a turn
        angles = np.stack([60.0 * (1 - u) / 2, 12.0 * u ** 2, 15.0 * u], axis=1)
        origin = np.stack([200.0 * u, 30.0 * u ** 2, 500.0 + 400.0 * (u + 1) / 2], axis=1)
    else:               # a gait-like cycle
        angles = np.stack([40.0 * np.sin(phase), 10.0 * np.sin(2 * phase + 0.3),
                           8.0 * np.cos(phase)], axis=1)
        origin = np.stack([300.0 * np.sin(phase), 50.0 * np.cos(phase),
                           900.0 + 20.0 * np.sin(2 * phase)], axis=1)
    T_gen = make_transform(Rotation.from_euler("yxz", angles, degrees=True).as_matrix(), origin)
    layout = _layout(rng, n_markers)

    if form == "harmonic":
        shapes = np.concatenate([np.cos(phase[:, None] * np.arange(1, order + 1)),
                                 np.sin(phase[:, None] * np.arange(1, order + 1))], axis=1)
    elif form == "poly":
        shapes = legendre.legvander(u, order)[:, 1:]
    else:
        shapes = legendre.legvander(2.0 * (flexion - flexion.min()) / np.ptp(flexion) - 1.0,
                                    order)[:, 1:]
    shapes = shapes - shapes[reference_frame]        # the skin is at its reference place there
    if common_slide:  # the whole cluster turns and slides over the bone as one
        rotvec = shapes[:, :1] * np.radians([4.0, -3.0, 2.0])
        slide = shapes[:, :1] * np.array([6.0, -4.0, 3.0])
        T_skin = make_transform(Rotation.from_rotvec(rotvec).as_matrix(), slide)
        skin = transform_points(T_skin, layout)
    else:
        coeffs = rng.normal(size=(shapes.shape[1], n_markers, 3))
        artefact = np.einsum("nk,kmj->nmj", shapes, coeffs)
        peak = np.abs(artefact).max(axis=(0, 2))
        artefact *= (rng.uniform(*artefact_mm, n_markers) / peak)[None, :, None]
        skin = layout + artefact
    clean = transform_points(T_gen, skin)
    xyz = clean + rng.normal(scale=noise_mm, size=clean.shape)

    # static reference trial: the subject stands elsewhere, skin at its reference place; the lab
    # averages 100 frames of it
    T_static = make_transform(Rotation.from_euler("z", 30.0, degrees=True).as_matrix(),
                              [1000.0, -500.0, 880.0])
    static = transform_points(T_static, layout) + rng.normal(scale=noise_mm,
                                                             size=(100, n_markers, 3))
    reference = static.mean(axis=0)

    def bone_from(points, T_gen_at):
        T_gen_bone = invert_transform(T_gen_at) @ principal_frame(points).T_world_cluster()[0]
        return T_gen @ T_gen_bone

    return Trial(xyz=xyz, time=time, reference=reference, reference_frame=reference_frame,
                 flexion_deg=flexion, T_true=bone_from(reference, T_static),
                 T_true_frame=bone_from(xyz[reference_frame], T_gen[reference_frame]))


def errors(T, T_true):
    """Mean bone orientation error (deg) and mean bone origin error (mm) over the frames."""
    angle = rotation_angle_deg(T[:, :3, :3], T_true[:, :3, :3])
    position = np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1)
    return float(np.mean(angle)), float(np.mean(position))


def rigid_poses(xyz, reference):
    """Spoor & Veldpaus baseline: the reference posture fitted to every frame, in the bone
    frame (the reference cluster frame)."""
    T_world_ref, _ = fit_rigid(reference, xyz)
    return T_world_ref @ principal_frame(reference).T_world_cluster()[0]


# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("form", ["harmonic", "poly", "flexion"])
def test_bone_poses_are_exact_without_artefact_or_noise(form):
    trial = make_trial(seed=1, form=form, artefact_mm=(0.0, 0.0), noise_mm=0.0)
    res = interval_poses(trial.xyz, reference_frame=0, form=form, order=2, time=trial.time,
                         flexion_deg=trial.flexion_deg)
    angle, position = errors(res.T_world_bone, trial.T_true_frame)
    assert angle < 1e-6 and position < 1e-6
    assert res.success and res.residual_rms_mm < 1e-6


@pytest.mark.parametrize("form", ["harmonic", "poly", "flexion"])
def test_artefact_of_the_model_form_is_removed_exactly_without_noise(form):
    trial = make_trial(seed=2, form=form, noise_mm=0.0)
    res = interval_poses(trial.xyz, reference_frame=0, form=form, order=2, time=trial.time,
                         flexion_deg=trial.flexion_deg)
    angle, _ = errors(res.T_world_bone, trial.T_true_frame)
    rigid_angle, _ = errors(rigid_poses(trial.xyz, trial.xyz[0]), trial.T_true_frame)
    assert rigid_angle > 0.5          # the artefact matters to the rigid fit
    assert angle < 1e-6


def _fit(trial, form, xyz=None, **options):
    options = {"reference": trial.reference, "reference_frame": trial.reference_frame,
               "form": form, "order": 2, "time": trial.time, "flexion_deg": trial.flexion_deg,
               "sigma": 0.1, **options}
    return interval_poses(trial.xyz if xyz is None else xyz, **options)


@pytest.mark.parametrize("form, seed", [("harmonic", 0), ("harmonic", 1), ("poly", 0),
                                        ("poly", 2), ("flexion", 0), ("flexion", 1)])
def test_interval_halves_the_rigid_orientation_error(form, seed):
    # The target: with a functional form that matches the artefact, bone orientation
    # error at least 50% below the Spoor & Veldpaus fit. Noise 0.1 mm per coordinate; the
    # reference posture is the mean of a 100-frame static trial, as a lab would record it.
    trial = make_trial(seed=seed, form=form, noise_mm=0.1)
    res = _fit(trial, form)
    angle, position = errors(res.T_world_bone, trial.T_true)
    rigid_angle, rigid_position = errors(rigid_poses(trial.xyz, trial.reference), trial.T_true)
    assert res.success
    assert angle <= 0.5 * rigid_angle
    # the fit is at the noise level: chi-square per observation near 1
    assert 0.8 < res.chi2 / trial.xyz.size < 1.1
    # the bone origin sits at the cluster's centre of mass in both (the translational gauge),
    # so positions agree with the rigid fit's
    assert position == pytest.approx(rigid_position, abs=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_orientation_sd_matches_the_actual_error_when_the_form_fits(seed):
    trial = make_trial(seed=seed, noise_mm=0.1)
    res = _fit(trial, "harmonic")
    error = rotation_angle_deg(res.T_world_bone[:, :3, :3], trial.T_true[:, :3, :3])
    rms_error = np.sqrt(np.mean(error ** 2))
    rms_sd = np.sqrt(np.mean(res.orientation_sd_deg ** 2))
    assert 0.5 < rms_error / rms_sd < 2.0
    # without noise the data fix the orientation completely
    exact = _fit(make_trial(seed=seed, noise_mm=0.0), "harmonic", sigma=1.0)
    assert np.all(exact.orientation_sd_deg < 1e-6)


@pytest.mark.parametrize("form", ["harmonic", "poly", "flexion"])
def test_missing_markers_count_with_weight_zero(form):
    trial = make_trial(seed=3, form=form, noise_mm=0.1)
    rng = np.random.default_rng(7)
    hidden = rng.uniform(size=trial.xyz.shape[:2]) < 0.05
    hidden[100:150, 3] = True           # one marker gone for half a second
    hidden[200:205, :6] = True          # only 2 markers left: no pose there
    hidden[trial.reference_frame] = False
    xyz = trial.xyz.copy()
    xyz[hidden] = np.nan
    full = _fit(trial, form)
    part = _fit(trial, form, xyz=xyz)
    posed = np.isfinite(part.T_world_bone).all(axis=(1, 2))
    np.testing.assert_array_equal(posed, (~hidden).sum(axis=1) >= 3)
    assert np.isnan(part.T_world_bone[200:205]).all()
    change = rotation_angle_deg(full.T_world_bone[posed, :3, :3],
                                part.T_world_bone[posed, :3, :3])
    rigid_angle, _ = errors(rigid_poses(trial.xyz, trial.reference), trial.T_true)
    assert change.mean() < 0.15 * rigid_angle
    angle, _ = errors(part.T_world_bone[posed], trial.T_true[posed])
    assert angle <= 0.5 * rigid_angle


@pytest.mark.parametrize("form", ["harmonic", "poly", "flexion"])
def test_reference_frame_estimate_is_the_reference_cluster_frame(form):
    trial = make_trial(seed=4, form=form, noise_mm=0.2, reference_frame=150)
    res = interval_poses(trial.xyz, reference_frame=150, form=form, order=2, time=trial.time,
                         flexion_deg=trial.flexion_deg, sigma=0.2)
    np.testing.assert_allclose(res.basis[150], 0.0, atol=0)
    np.testing.assert_allclose(res.R_hat[150], res.R_ref, atol=1e-12)
    reference_frame = principal_frame(trial.xyz[150]).T_world_cluster()[0]
    np.testing.assert_allclose(res.T_world_bone[150], reference_frame, atol=1e-9)
    # with a separate static reference posture, the trajectories still pass through R_ref at
    # n_ref, so the estimate there is that frame's cluster frame
    res = _fit(trial, form, reference_frame=150)
    np.testing.assert_allclose(res.R_hat[150], res.R_ref, atol=1e-12)
    np.testing.assert_allclose(res.T_world_bone[150],
                               principal_frame(trial.xyz[150]).T_world_cluster()[0], atol=1e-9)


def test_reference_posture_alone_finds_the_frame_where_the_skin_is_at_rest():
    trial = make_trial(seed=5, noise_mm=0.0, reference_frame=120)
    res = interval_poses(trial.xyz, reference=trial.reference, time=trial.time)
    assert res.reference_frame == 120
    assert errors(res.T_world_bone, trial.T_true)[0] < 1e-6


def test_an_integer_reference_is_the_reference_frame():
    trial = make_trial(seed=5, n_frames=200, noise_mm=0.1)
    a = interval_poses(trial.xyz, reference=20, time=trial.time)
    b = interval_poses(trial.xyz, reference_frame=20, time=trial.time)
    assert a.reference_frame == 20
    np.testing.assert_array_equal(a.T_world_bone, b.T_world_bone)


def test_default_reference_is_the_first_frame_that_sees_all_markers():
    trial = make_trial(seed=6, noise_mm=0.0, artefact_mm=(0.0, 0.0))
    xyz = trial.xyz.copy()
    xyz[:3, 0] = np.nan
    res = interval_poses(xyz, time=trial.time)
    assert res.reference_frame == 3


def test_a_common_rigid_slide_of_the_cluster_is_taken_for_bone_motion():
    # The documented limitation (the gauge): when all markers move over the bone together,
    # nothing in the cluster's shape tells it from bone motion; interval deformation then
    # agrees with the rigid fit, and both carry the slide.
    trial = make_trial(seed=7, noise_mm=0.0, common_slide=True)
    res = interval_poses(trial.xyz, reference_frame=0, time=trial.time)
    rigid = rigid_poses(trial.xyz, trial.xyz[0])
    assert errors(rigid, trial.T_true_frame)[0] > 1.0
    assert errors(res.T_world_bone, rigid)[0] < 1e-6


def test_chi_square_is_eq_8_and_sigma_only_scales_it():
    trial = make_trial(seed=8, n_frames=200, noise_mm=0.1)
    a = _fit(trial, "harmonic", sigma=1.0)
    b = _fit(trial, "harmonic", sigma=0.1)
    np.testing.assert_allclose(b.T_world_bone, a.T_world_bone, atol=1e-6)
    assert b.chi2 == pytest.approx(100.0 * a.chi2, rel=1e-6)
    assert a.chi2 == pytest.approx(a.residual_rms_mm ** 2 * trial.xyz.size, rel=1e-9)


def test_time_defaults_to_frame_numbers_and_period_to_the_trial():
    trial = make_trial(seed=9, n_frames=200, noise_mm=0.1)
    with_time = _fit(trial, "harmonic")
    frames_only = _fit(trial, "harmonic", time=None)
    explicit = _fit(trial, "harmonic", period_s=200 / RATE_HZ)
    np.testing.assert_allclose(frames_only.T_world_bone, with_time.T_world_bone, atol=1e-9)
    np.testing.assert_allclose(explicit.T_world_bone, with_time.T_world_bone, atol=1e-9)


def test_frames_without_a_flexion_angle_get_no_pose():
    trial = make_trial(seed=10, form="flexion", n_frames=200, noise_mm=0.1)
    flexion = trial.flexion_deg.copy()
    flexion[50:60] = np.nan
    res = _fit(trial, "flexion", flexion_deg=flexion)
    assert np.isnan(res.T_world_bone[50:60]).all()
    assert np.isfinite(np.delete(res.T_world_bone, np.s_[50:60], axis=0)).all()


@pytest.mark.parametrize("change, message", [
    ({"xyz": np.zeros((10, 3, 3))}, "at least 4 markers"),
    ({"xyz": np.zeros((10, 8))}, "shape"),
    ({"form": "spline"}, "expected one of"),
    ({"form": "flexion", "flexion_deg": None}, "flexion angle"),
    ({"form": "flexion", "flexion_deg": np.zeros(5)}, "angles"),
    ({"order": 0}, "positive integer"),
    ({"order": 3, "xyz_frames": 6}, "lower the order"),
    ({"form": "poly", "order": 6, "xyz_frames": 6}, "lower the order"),
    ({"reference_frame": 400}, "frame index"),
    ({"reference": np.zeros((7, 3))}, "reference"),
    ({"reference": np.zeros((8, 3))}, "undefined"),
    ({"period_s": 2.0, "time": None}, "period_s"),
    ({"period_s": -1.0}, "positive period"),
    ({"sigma": 0.0}, "positive"),
    ({"time": np.zeros(200)}, "increasing"),
])
def test_bad_input_is_a_clear_error(change, message):
    trial = make_trial(seed=11, n_frames=200, noise_mm=0.1)
    change = dict(change)
    n = change.pop("xyz_frames", None)
    xyz = change.pop("xyz", trial.xyz if n is None else trial.xyz[:n])
    options = {"reference_frame": 0, "time": trial.time if n is None else trial.time[:n],
               **change}
    with pytest.raises(SkelError, match=message):
        interval_poses(xyz, **options)


def test_reference_frame_must_see_all_markers():
    trial = make_trial(seed=12, n_frames=100, noise_mm=0.1)
    xyz = trial.xyz.copy()
    xyz[10, 2] = np.nan
    with pytest.raises(SkelError, match="must see all"):
        interval_poses(xyz, reference_frame=10)


# -- a functional form of one's own (basis=) ---------------------------------------------------

@pytest.mark.parametrize("common_fraction", [0.0, 0.4])
def test_the_generators_own_artefact_modes_recover_the_bone_exactly(common_fraction):
    # On skel.synth's gait trial (sliding, muscle bulge and a common-mode part tied to flexion),
    # noise-free, the true temporal modes of the artefact as the basis: eq. 8 is zero at the true
    # bone motion and the optimiser finds it, so no bug hides behind the bench's misses.
    from skel.synth.markers import artefact_modes, gait

    trial = gait(seed=3, artefact_mm=15.0, noise_mm=0.0, jiggle_mm=0.0,
                 common_fraction=common_fraction)
    names = trial.segments["thigh"]
    xyz = trial.markers.select(names).xyz
    modes = artefact_modes(trial.artefact["thigh"])
    res = interval_poses(xyz, reference_frame=0, basis=modes, equal_tol=0.01)
    truth = trial.T_world_thigh.matrix
    moved = truth @ invert_transform(truth[0])
    estimate = res.T_world_bone @ invert_transform(res.T_world_bone[0])
    rigid = rigid_poses(xyz, xyz[0])
    rigid_moved = rigid @ invert_transform(rigid[0])
    assert rotation_angle_deg(rigid_moved[:, :3, :3], moved[:, :3, :3]).mean() > 0.5
    assert rotation_angle_deg(estimate[:, :3, :3], moved[:, :3, :3]).max() < 1e-5
    assert res.success and res.residual_rms_mm < 1e-6


def test_a_given_basis_is_the_same_as_the_built_in_form():
    trial = make_trial(seed=4, form="poly", noise_mm=0.1)
    u = 2.0 * np.arange(len(trial.xyz)) / (len(trial.xyz) - 1) - 1.0
    built_in = interval_poses(trial.xyz, reference_frame=0, form="poly", order=2,
                              time=trial.time)
    given = interval_poses(trial.xyz, reference_frame=0, basis=np.stack([u, u ** 2], axis=1))
    # the same span (Legendre P1, P2 against u, u^2) gives the same minimum
    assert errors(given.T_world_bone, built_in.T_world_bone)[0] < 1e-6
    assert given.chi2 == pytest.approx(built_in.chi2, rel=1e-8)


@pytest.mark.parametrize("basis, message", [
    (np.ones((5, 1)), "of shape (400, K)"),
    (np.full((400, 2), np.inf), "finite or NaN"),
    (np.full((400, 1), np.nan), "NaN at the reference frame"),
    (np.ones((400, 2)), "use fewer functions"),
])
def test_a_bad_basis_is_a_clear_error(basis, message):
    trial = make_trial(seed=0, noise_mm=0.0)
    with pytest.raises(SkelError, match=re.escape(message)) as info:
        interval_poses(trial.xyz, reference_frame=0, basis=basis)
    assert info.value.field == "basis"

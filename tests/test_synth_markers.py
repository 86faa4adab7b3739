"""The synthetic knee flexion and gait generators of skel.synth.markers."""

import itertools

import numpy as np
import pytest

from skel.errors import SkelError
from skel.geometry import fit_rigid, invert_transform, transform_points
from skel.mocap.kinematics import knee_angles
from skel.synth.markers import (SyntheticTrial, gait, gait_knee_flexion, knee_flexion,
                                knee_flexion_trial, table3_datasets)
from skel.types import Markers


def bone_frame_displacement(trial, segment):
    """Each marker's displacement from its bone-fixed position, in the bone frame (N, M, 3)."""
    T = {"thigh": trial.T_world_thigh, "shank": trial.T_world_shank}[segment].matrix
    idx = [trial.markers.index(n) for n in trial.segments[segment]]
    return transform_points(invert_transform(T), trial.markers.xyz[:, idx]) \
        - trial.local[segment][None]


def test_the_sample_scene_generator_still_gives_its_markers():
    markers = knee_flexion_trial(seed=0, duration_s=4.0, rate_hz=100.0)
    assert isinstance(markers, Markers)
    assert markers.xyz.shape == (400, 16, 3) and np.isfinite(markers.xyz).all()
    assert markers.names[:2] == ("thigh_1", "thigh_2") and markers.names[-1] == "shank_8"
    trial = knee_flexion()
    assert isinstance(trial, SyntheticTrial)
    assert trial.knee_flexion_deg.max() == pytest.approx(90.0, abs=0.1)


@pytest.mark.parametrize("make", [lambda s: knee_flexion(seed=s, artefact_mm=12, noise_mm=0.5),
                                  lambda s: gait(seed=s)])
def test_trials_are_deterministic_from_the_seed(make):
    a, b, c = make(3), make(3), make(4)
    np.testing.assert_array_equal(a.markers.xyz, b.markers.xyz)
    np.testing.assert_array_equal(a.clean.xyz, b.clean.xyz)
    np.testing.assert_array_equal(a.T_world_thigh.matrix, b.T_world_thigh.matrix)
    assert not np.allclose(a.markers.xyz, c.markers.xyz)


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("make", [knee_flexion, gait])
def test_without_artefact_and_noise_markers_are_rigid_in_their_bone_frames(make, side):
    trial = make(seed=1, side=side, artefact_mm=0.0, noise_mm=0.0,
                 **({"jiggle_mm": 0.0} if make is gait else {}))
    np.testing.assert_allclose(trial.markers.xyz, trial.clean.xyz, atol=1e-9)
    for segment, names in trial.segments.items():
        xyz = trial.markers.select(names).xyz
        for i, j in itertools.combinations(range(len(names)), 2):
            d = np.linalg.norm(xyz[:, i] - xyz[:, j], axis=-1)
            assert np.ptp(d) < 1e-9
        np.testing.assert_allclose(bone_frame_displacement(trial, segment), 0, atol=1e-9)


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("make", [knee_flexion, gait])
def test_true_knee_angles_from_the_kinematics_equal_the_generator_signals(make, side):
    trial = make(seed=2, side=side)
    k = knee_angles(trial.T_world_thigh, trial.T_world_shank, trial.side,
                    femur_point=trial.params["femur_point"],
                    tibia_point=trial.params["tibia_point"])
    np.testing.assert_allclose(k.flexion, trial.knee_flexion_deg, atol=1e-9)
    for key, value in k.as_dict().items():
        np.testing.assert_allclose(value, trial.knee[key], atol=1e-9, err_msg=key)
    # every knee coordinate is exercised
    assert all(np.ptp(v) > 0.3 for v in trial.knee.values())


def test_bone_frames_are_isb_and_the_legs_stand_where_they_should():
    for side, lateral in (("right", -1.0), ("left", 1.0)):  # lab Y points to the left
        trial = gait(seed=0, side=side, artefact_mm=0, jiggle_mm=0, noise_mm=0)
        R = trial.T_world_shank.matrix[0, :3, :3]
        assert R[2, 1] > 0.9          # shank y (proximal) is up
        assert R[0, 0] > 0.7          # shank x (anterior) is forward
        assert R[1, 2] < -0.9         # z (right) is lab -Y
        hip = trial.T_world_thigh.matrix[:, :3, 3]
        assert np.sign(hip[:, 1].mean()) == lateral
        # cluster markers sit on the lateral side of the limb
        local = trial.local["thigh"]
        assert np.mean(local[:, 2]) * (1 if side == "right" else -1) > 0


def test_gait_knee_flexion_has_a_stance_bump_and_a_swing_peak_between_0_and_60():
    phase = np.linspace(0, 1, 1001)
    f = gait_knee_flexion(phase)
    assert f.min() == pytest.approx(0.0, abs=1e-3) and f.max() == pytest.approx(60.0, abs=1e-3)
    assert f.min() >= 0.0 and f.max() <= 60.0
    assert 0.68 < phase[np.argmax(f)] < 0.76                      # swing peak
    stance = (phase > 0.05) & (phase < 0.3)
    assert 10 < f[stance].max() < 25                              # loading response
    assert f[(phase > 0.3) & (phase < 0.5)].min() < 5             # mid-stance extension
    trial = gait(seed=0, cycles=3, cycle_s=1.0)
    assert trial.markers.n_frames == 300 and trial.markers.rate == pytest.approx(100.0)
    np.testing.assert_allclose(trial.knee_flexion_deg[:100], trial.knee_flexion_deg[100:200],
                               atol=1e-9)  # periodic
    np.testing.assert_allclose(trial.params["heel_strikes_s"], [0.0, 1.0, 2.0])


@pytest.mark.parametrize("make", [knee_flexion, gait])
def test_systematic_artefact_has_the_stated_peak_varies_per_marker_and_is_not_only_rigid(make):
    extra = {"jiggle_mm": 0.0} if make is gait else {}
    trial = make(seed=5, artefact_mm=20.0, shank_artefact_mm=8.0, noise_mm=0.0, **extra)
    for segment, peak in (("thigh", 20.0), ("shank", 8.0)):
        d = bone_frame_displacement(trial, segment)
        per_marker = np.linalg.norm(d, axis=-1).max(axis=0)
        assert per_marker.max() == pytest.approx(peak, rel=1e-9)
        assert per_marker.min() < 0.9 * peak                      # different per marker
        # The common-mode part: the whole cluster moves (its centroid) ...
        centroid = np.linalg.norm(d.mean(axis=1), axis=-1).max()
        assert centroid > 0.1 * peak
        # ... and the deformation: what is left after the best rigid motion of the cluster.
        local = trial.local[segment]
        T, rms = fit_rigid(local, local[None] + d)
        assert rms.max() > 0.1 * peak
        # systematic: it follows the knee; at full extension only a little muscle tone is left
        if make is knee_flexion:
            assert np.linalg.norm(d[0], axis=-1).max() < 0.1 * peak


def test_the_shank_gets_less_artefact_by_default():
    trial = gait(seed=0, artefact_mm=15.0, jiggle_mm=0.0, noise_mm=0.0)
    thigh = np.linalg.norm(bone_frame_displacement(trial, "thigh"), axis=-1).max()
    shank = np.linalg.norm(bone_frame_displacement(trial, "shank"), axis=-1).max()
    assert thigh == pytest.approx(15.0) and shank == pytest.approx(6.0)


def test_jiggle_rings_after_each_heel_strike_and_dies_away():
    trial = gait(seed=6, artefact_mm=0.0, noise_mm=0.0, jiggle_mm=4.0, cycle_s=1.0, cycles=2)
    d = np.linalg.norm(bone_frame_displacement(trial, "thigh"), axis=-1).max(axis=1)
    t = trial.markers.time
    assert d.max() == pytest.approx(4.0, rel=1e-9)
    for strike in trial.params["heel_strikes_s"]:
        burst = (t >= strike) & (t < strike + 0.15)
        late = (t >= strike + 0.4) & (t < strike + 0.9)
        assert d[burst].max() > 2.0 and d[late].max() < 0.05 * d[burst].max()
    assert d[0] < 0.5  # a burst starts from zero, without a jump
    # it oscillates: the displacement along its main direction changes sign in the burst
    first = bone_frame_displacement(trial, "thigh")[(t >= 0) & (t < 0.2), 0]
    main = first[np.argmax(np.linalg.norm(first, axis=1))]
    assert (first @ main).min() < -0.1 * (first @ main).max()


def test_noise_is_white_with_the_stated_deviation():
    trial = knee_flexion(seed=7, artefact_mm=0.0, noise_mm=0.8, duration_s=20.0)
    residual = trial.markers.xyz - trial.clean.xyz
    assert np.std(residual) == pytest.approx(0.8, rel=0.02)
    assert abs(np.mean(residual)) < 0.02


def test_table3_datasets_are_twenty_gait_trials_within_the_stated_ranges():
    trials = table3_datasets()
    again = table3_datasets()
    assert len(trials) == 20
    assert {t.side for t in trials} == {"right", "left"}
    for trial, twin in zip(trials, again):
        np.testing.assert_array_equal(trial.markers.xyz, twin.markers.xyz)
        p = trial.params
        assert p["kind"] == "gait" and len(trial.segments["thigh"]) == 8
        assert len(trial.segments["shank"]) == 8
        assert 10.0 <= p["artefact_mm"] <= 25.0
        assert p["shank_artefact_mm"] < p["artefact_mm"]
        assert 0.3 <= p["noise_mm"] <= 1.0 and 0.95 <= p["cycle_s"] <= 1.15
        assert 50.0 < trial.knee_flexion_deg.max() <= 65.0
        # the data hold what the parameters say: systematic + jiggle peak, noise on top
        d = np.linalg.norm(bone_frame_displacement(trial, "thigh"), axis=-1).max()
        assert p["artefact_mm"] * 0.8 < d < p["artefact_mm"] + p["jiggle_mm"] + 5 * p["noise_mm"]
    assert len({round(t.params["artefact_mm"], 6) for t in trials}) == 20
    assert not np.allclose(trials[0].markers.xyz[:10], trials[2].markers.xyz[:10])


def test_bad_parameters_are_named():
    with pytest.raises(SkelError, match="side"):
        gait(side="middle")
    with pytest.raises(SkelError, match="artefact_mm"):
        knee_flexion(artefact_mm=-1)
    with pytest.raises(SkelError, match="duration"):
        knee_flexion(duration_s=0)
    with pytest.raises(ValueError):  # SkelError is a ValueError, as the old generator raised
        gait(cycle_s=-1)

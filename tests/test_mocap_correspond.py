"""Which MRI marker is which skin marker: `skel.mocap.correspond`."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.mocap import correspond
from skel.mocap.correspond import match_cluster, match_segments, parse_marker_map


def cluster(rng, n=8, radius=55.0, heights=(35.0, 70.0), spacing_mm=20.0):
    """An asymmetric cluster on the front of a limb, no two markers closer than ``spacing_mm``
    (as a lab places one), mm."""
    points = []
    while len(points) < n:
        angle, z = np.radians(rng.uniform(-80, 80)), rng.uniform(*heights)
        p = np.array([radius * np.sin(angle), radius * np.cos(angle), z])
        if all(np.linalg.norm(p - q) >= spacing_mm for q in points):
            points.append(p)
    return np.array(points)


def scan(points, seed, noise_mm=0.0):
    """The points moved to a scanner by a random rigid motion, shuffled and renamed."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    moved = points @ R.T + rng.uniform(-300, 300, 3) + rng.normal(scale=noise_mm,
                                                                    size=points.shape)
    order = rng.permutation(len(points))
    names = {f"MRI{k + 1}": int(i) for k, i in enumerate(order)}
    return {name: moved[i] for name, i in names.items()}, names


@pytest.mark.parametrize("noise_mm", [0.0, 1.0, 2.0])
def test_shuffled_markers_of_two_segments_are_assigned_right(noise_mm):
    rng = np.random.default_rng(3)
    thigh, shank = cluster(rng), cluster(rng, radius=45.0, heights=(-70.0, -40.0))
    mri, names = scan(np.vstack([thigh, shank]), seed=5, noise_mm=noise_mm)
    clusters = {"thigh": {f"T{i}": p for i, p in enumerate(thigh)},
                "shank": {f"S{i}": p for i, p in enumerate(shank)}}
    matches = match_segments(clusters, mri)
    for seg, prefix, offset in (("thigh", "T", 0), ("shank", "S", 8)):
        pairs = matches[seg].pairs
        assert {m: names[r] for m, r in pairs.items()} == \
            {f"{prefix}{i}": offset + i for i in range(8)}
        # the residual of the right pairing is the noise: sqrt(3) sigma less the fit's dof
        assert matches[seg].rms_mm < 2.0 * np.sqrt(3) * noise_mm + 1e-6
        assert matches[seg].unmatched == ()


def test_fit_carries_the_cluster_onto_the_scan():
    rng = np.random.default_rng(0)
    points = cluster(rng)
    mri, names = scan(points, seed=1)
    match = match_cluster({f"T{i}": p for i, p in enumerate(points)}, mri)
    moved = points @ match.T_mri_cluster[:3, :3].T + match.T_mri_cluster[:3, 3]
    by_index = {i: name for name, i in names.items()}
    np.testing.assert_allclose(moved, [mri[by_index[i]] for i in range(8)], atol=1e-9)


def test_symmetric_constellation_is_refused_naming_both_candidates():
    # six markers on a regular hexagon with two rows: a rotation by 120 deg maps it onto itself
    angle = np.radians(np.arange(6) * 60.0)
    points = np.stack([60 * np.cos(angle), 60 * np.sin(angle), np.where(np.arange(6) % 2, 20.0,
                                                                          0.0)], axis=1)
    mri, _ = scan(points, seed=2)
    with pytest.raises(SkelError) as err:
        match_cluster({f"T{i}": p for i, p in enumerate(points)}, mri, segment="thigh")
    message = str(err.value)
    assert "two assignments fit about equally well" in message
    assert message.count("RMS") == 2 and "--marker-map" in message


@pytest.mark.parametrize("field_of_view", [False, True])
def test_marker_not_in_the_scan_is_left_out_and_a_spurious_one_ignored(field_of_view):
    rng = np.random.default_rng(7)
    points = cluster(rng)
    mri, names = scan(points, seed=4, noise_mm=0.5)
    lost = next(n for n, i in names.items() if i == 3)
    where = mri.pop(lost)
    mri["MRI99"] = np.array([500.0, 500.0, 500.0])       # a false detection far away

    def inside(p):
        # the scan ends short of the lost marker: a slab a few mm before it
        return np.linalg.norm(p - where, axis=1) > 5.0

    match = match_cluster({f"T{i}": p for i, p in enumerate(points)}, mri,
                          inside=inside if field_of_view else None)
    assert match.unmatched == ("T3",)
    assert "MRI99" not in match.pairs.values() and len(match.pairs) == 7
    assert all(names[r] == int(m[1:]) for m, r in match.pairs.items())


@pytest.mark.parametrize("seed", range(10))
def test_another_layout_is_refused(seed):
    # the trial's cluster against another subject's markers of the same kind
    rng = np.random.default_rng(seed)
    points, other = cluster(rng), cluster(rng)
    mri, _ = scan(other, seed=seed + 100)
    with pytest.raises(SkelError, match="above 6.0 mm|no 3 of its markers|equally well"):
        match_cluster({f"T{i}": p for i, p in enumerate(points)}, mri)


def test_best_residual_above_the_threshold_is_refused_with_the_candidates(monkeypatch):
    rng = np.random.default_rng(9)
    points = cluster(rng)
    mri, _ = scan(points, seed=6, noise_mm=1.0)
    monkeypatch.setattr(correspond, "MAX_RMS_MM", 0.5)   # below the 1 mm noise's residual
    with pytest.raises(SkelError, match="RMS above 0.5 mm, implausible") as err:
        match_cluster({f"T{i}": p for i, p in enumerate(points)}, mri)
    assert str(err.value).count("MRI") >= 8 and "; next MRI" in str(err.value)


def test_two_segments_claiming_one_marker_is_refused():
    rng = np.random.default_rng(11)
    points = cluster(rng)
    mri, _ = scan(points, seed=8)
    same = {f"T{i}": p for i, p in enumerate(points)}
    with pytest.raises(SkelError, match="matches a marker of segment 'a'"):
        match_segments({"a": same, "b": dict(same)}, mri)


def test_too_few_markers_is_refused():
    with pytest.raises(SkelError, match="at least 3"):
        match_cluster({"A": np.zeros(3), "B": np.ones(3)}, {"M1": np.zeros(3)})


def test_a_twin_under_a_half_turn_is_resolved_by_the_other_segment():
    rng = np.random.default_rng(4)
    thigh = cluster(rng)
    # the shank: four markers and their images under a half turn about the anterior (y) axis
    # through its centre, so that alone it has two equally good pairings
    half = cluster(rng, n=4, radius=45.0, heights=(-70.0, -40.0))
    centre = np.array([0.0, 0.0, -55.0])
    shank = np.vstack([half, (half - centre) * [-1.0, 1.0, -1.0] + centre])
    mri, names = scan(np.vstack([thigh, shank]), seed=12, noise_mm=0.5)
    shank_markers = {f"S{i}": p for i, p in enumerate(shank)}
    with pytest.raises(SkelError, match="two assignments fit about equally well"):
        match_cluster(shank_markers, mri, segment="shank")
    matches = match_segments({"thigh": {f"T{i}": p for i, p in enumerate(thigh)},
                              "shank": shank_markers}, mri)
    assert {m: names[r] for m, r in matches["shank"].pairs.items()} == \
        {f"S{i}": 8 + i for i in range(8)}
    # with no other segment to lean on, it stays refused
    with pytest.raises(SkelError, match="equally well"):
        match_segments({"shank": shank_markers}, mri)


def test_segments_turned_apart_are_refused():
    # the two clusters reach the scan by motions far apart: not one leg in one posture
    rng = np.random.default_rng(21)
    thigh, shank = cluster(rng), cluster(rng, radius=45.0, heights=(-70.0, -40.0))
    mri_thigh, _ = scan(thigh, seed=1)
    mri_shank, _ = scan(shank, seed=2)
    mri = {**mri_thigh, **{f"MRI{k + 9}": p for k, p in enumerate(mri_shank.values())}}
    with pytest.raises(SkelError, match="deg apart"):
        match_segments({"thigh": {f"T{i}": p for i, p in enumerate(thigh)},
                        "shank": {f"S{i}": p for i, p in enumerate(shank)}}, mri)


def test_marker_map_parsing():
    assert parse_marker_map(["MRI1=A,MRI2=B", "MRI3=C"]) == {"A": "MRI1", "B": "MRI2",
                                                             "C": "MRI3"}
    with pytest.raises(SkelError, match="MRI_NAME=MOCAP_NAME"):
        parse_marker_map(["MRI1"])
    with pytest.raises(SkelError, match="repeats"):
        parse_marker_map(["MRI1=A,MRI2=A"])

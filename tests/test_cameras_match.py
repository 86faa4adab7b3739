"""Correspondence between cameras recovers a shuffled order; the unmatched are left out."""

from __future__ import annotations

import numpy as np
import pytest

from skel.cameras.match import match_quality, match_tracks, reorder
from skel.cameras.triangulate import triangulate
from skel.synth.cameras import rig, shoe_tracks


@pytest.fixture(scope="module")
def cameras():
    return rig(4, seed=0)


def test_noise_free_shuffled_tracks_are_matched_exactly(cameras):
    rt = shoe_tracks(cameras, frames=120, points=40, seed=1)
    m = match_tracks(cameras, rt.uv, rt.visible)
    precision, recall = match_quality(m.index, rt.order, rt.visible, min_frames=20)
    assert precision == 1.0 and recall > 0.9
    # re-ordered and triangulated, every matched point is its true point
    uv, vis = reorder(rt.uv, rt.visible, m.index)
    result = triangulate(cameras, uv, vis)
    first = np.argmax(m.index >= 0, axis=0)
    truth = rt.order[first, m.index[first, np.arange(m.index.shape[1])]]
    ok = np.isfinite(result.xyz[..., 0])
    assert np.abs(result.xyz[ok] - rt.xyz[:, truth][ok]).max() < 1e-6
    assert np.all(m.score_px < 1e-6)


def test_noisy_tracks_are_matched_with_high_precision(cameras):
    rt = shoe_tracks(cameras, frames=150, points=50, seed=2, noise_px=0.5, missing=0.05)
    m = match_tracks(cameras, rt.uv, rt.visible)
    precision, recall = match_quality(m.index, rt.order, rt.visible, min_frames=20)
    assert precision > 0.95 and recall > 0.85
    # the score of a true match is the half-normal mean of the noise, ~0.8 sigma
    assert 0.2 < np.median(m.score_px) < 0.8


def test_a_track_with_no_partner_is_left_out(cameras):
    rt = shoe_tracks(cameras[:2], frames=100, points=30, seed=3, self_occlusion=False)
    uv = rt.uv.copy()
    # camera 1 sees a point nobody else sees: a random walk in its image
    uv[1, :, 0] = 300 + np.cumsum(np.random.default_rng(0).normal(0, 3, (100, 2)), axis=0)
    vis = rt.visible.copy()
    vis[1, :, 0] = True
    m = match_tracks(cameras[:2], uv, vis)
    assert 0 not in m.index[1]
    assert m.index.shape[1] == 29


def test_patch_ncc_prefers_the_same_texture():
    from skel.cameras.match import patch_ncc_cost

    rng = np.random.default_rng(5)
    texture = (rng.random((120, 160)) * 255).astype(np.uint8)
    shifted = np.roll(texture, (3, 7), axis=(0, 1))       # camera 1 sees it moved by (7, 3) px
    points = rng.uniform(20, 100, (1, 6, 2))
    uv = np.stack([points, points + [7.0, 3.0]])           # (C=2, F=1, P=6, 2)
    cost = patch_ncc_cost([[texture], [shifted]], uv, half=5, frames=[0], weight_px=2.0)(0, 1)
    assert cost.shape == (6, 6)
    assert np.allclose(np.diag(cost), 0.0, atol=1e-9)      # identical patches: NCC = 1
    off = cost[~np.eye(6, dtype=bool)]
    assert off.min() > 1.0                                  # unrelated noise: NCC near 0


def test_match_quality_with_a_different_subset_per_camera():
    """Cameras tracking different points (padding -1): a perfect matching scores 1 / 1, a
    matching with one wrong pair loses precision, one missing pair loses recall."""
    from skel.cameras.match import match_quality

    order = np.array([[0, 1, 2, 3, -1], [4, 3, 1, 2, 0]])        # camera 1 also sees point 4
    visible = np.ones((2, 30, 5), bool)
    visible[0, :, 4] = False
    perfect = np.array([[0, 1, 2, 3], [4, 2, 3, 1]])            # point g: track of each camera
    assert match_quality(perfect, order, visible) == (1.0, 1.0)
    swapped = np.array([[0, 1, 2, 3], [4, 3, 2, 1]])            # points 1 and 2 swapped
    assert match_quality(swapped, order, visible) == (0.5, 0.5)
    missing = np.array([[0, 1, 2], [4, 2, 3]])
    assert match_quality(missing, order, visible) == (1.0, 0.75)


# -- with appearance: per-frame epipolar gate, inlier frames, rectified patches ------------------

def _ideal_appearance(order, high=0.9, low=0.0):
    """An appearance that knows the truth: NCC ``high`` for tracks of one point, ``low``
    (no better than chance, so never a match) otherwise: what is tested is the epipolar gate
    and the evidence, not the patches."""
    def appearance(a, b):
        same = np.where(order[a][:, None] == order[b][None, :], high, low)
        return lambda f: same
    return appearance


def _drift(rt, fraction=0.3, start=40, rate_px=2.0, seed=0, axis=0):
    """A ``fraction`` of camera 1's tracks drift off their point from frame ``start`` (``rate_px``
    a frame along x, or y with ``axis=1``) while still reported visible, as a tracker that slid
    onto another surface."""
    rng = np.random.default_rng(seed)
    uv = rt.uv.copy()
    tracks = rng.choice(uv.shape[2], int(fraction * uv.shape[2]), replace=False)
    steps = np.clip(np.arange(uv.shape[1]) - start, 0, None) * rate_px
    uv[1, :, tracks, axis] += steps[None, :]
    return uv, tracks


def test_pair_cost_with_a_gate_counts_the_frames_before_a_drift(cameras):
    """A true pair whose track drifts from frame 40: with the gate, only the frames within it
    count (about the 40 before the drift) and their mean is the noise-free zero."""
    from skel.cameras.match import pair_cost

    rt = shoe_tracks(cameras[:2], frames=100, points=20, seed=4, self_occlusion=False)
    uv, _ = _drift(rt, fraction=1.0, start=40, rate_px=2.0)
    x = [cam.normalized(uv[c]) for c, cam in enumerate(cameras[:2])]
    total, count = pair_cost(cameras[0], cameras[1], x[0], rt.visible[0], x[1], rt.visible[1])
    gated, n_in = pair_cost(cameras[0], cameras[1], x[0], rt.visible[0], x[1], rt.visible[1],
                            inlier_px=1.0)
    tb = np.argsort(rt.order[1])                         # track of camera 1 for each point
    true = (np.arange(20), tb[rt.order[0]])
    assert np.all(count[true] == 100)
    assert np.all(total[true] / count[true] > 5.0)      # the mean over all frames is ruined
    # 1 px of drift is reached after at most 1 / (2 px sin(angle)) frames of drift; the
    # motion is along x, so at least frames 0..40 are in and at most ~60 (a drift along the
    # epipolar line) are
    assert np.all(n_in[true] >= 40) and np.all(gated[true] / n_in[true] < 1.0)


def test_the_gate_follows_the_noise(cameras):
    """With sigma px of noise per coordinate in each camera the distance of a true pair is
    about |N(0, sqrt(2) sigma)| per frame (the noise of both points across the epipolar line),
    so the gate INLIER_Z sigma_e comes out near INLIER_Z sqrt(2) sigma."""
    from skel.cameras.match import INLIER_Z

    for sigma in (0.2, 0.4):
        rt = shoe_tracks(cameras, frames=150, points=50, seed=2, noise_px=sigma)
        m = match_tracks(cameras, rt.uv, rt.visible, appearance=_ideal_appearance(rt.order))
        expected = INLIER_Z * np.sqrt(2) * sigma
        assert 0.7 * expected < m.gate_px < 1.3 * expected
        precision, recall = match_quality(m.index, rt.order, rt.visible, min_frames=20)
        # unrelated tracks look like chance (NCC 0) here, so geometry alone must exclude
        # them: one pair in ~190 lies within the gate long enough
        assert precision > 0.98 and recall > 0.98


def test_drifted_tracks_are_still_matched_with_appearance(cameras):
    """Tracks that drift while reported visible (30 % of camera 1's) ruin the mean over all
    frames, so without appearance they go unmatched; with the gate their 50 frames before the
    drift are the evidence and they are matched."""
    rt = shoe_tracks(cameras, frames=120, points=40, seed=1, noise_px=0.3,
                     self_occlusion=False)
    uv, drifted = _drift(rt, fraction=0.3, start=50, rate_px=1.0)
    plain = match_tracks(cameras, uv, rt.visible)
    gated = match_tracks(cameras, uv, rt.visible, appearance=_ideal_appearance(rt.order))
    assert not np.isin(drifted, plain.index[1]).any()
    assert np.isin(drifted, gated.index[1]).all()
    precision, recall = match_quality(gated.index, rt.order, rt.visible, min_frames=20)
    assert precision == 1.0 and recall == 1.0


def test_frames_after_a_drift_are_left_to_reorder():
    """`Matching.agree`: two undistorted cameras; from frame 50 a third of camera 1's tracks
    drift 1 px a frame across their epipolar line (the line of camera 0's point). They agree
    before the drift and not once the drift exceeds the gate (frames 50 + gate..), and
    `reorder` leaves those frames out."""
    from skel.cameras.rig import essential

    cams = rig(2, seed=0, spread_deg=60.0, distortion=False)
    rt = shoe_tracks(cams, frames=100, points=30, seed=1, noise_px=0.3, self_occlusion=False)
    K0, K1 = cams[0].matrix, cams[1].matrix
    F = np.linalg.inv(K1).T @ essential(*cams) @ np.linalg.inv(K0)
    tb = np.argsort(rt.order[1])[rt.order[0]]               # camera 1's track of each track 0
    lines = np.concatenate([rt.uv[0], np.ones((100, 30, 1))], -1) @ F.T     # (F, P, 3)
    normal = lines[..., :2] / np.linalg.norm(lines[..., :2], axis=-1, keepdims=True)
    drifted = np.arange(0, 30, 3)
    steps = np.clip(np.arange(100) - 50, 0, None).astype(float)
    uv = rt.uv.copy()
    uv[1][:, tb[drifted]] += steps[:, None, None] * normal[:, drifted]
    m = match_tracks(cams, uv, rt.visible, appearance=_ideal_appearance(rt.order))
    g = np.flatnonzero(np.isin(m.index[1], tb[drifted]))
    assert len(g) == len(drifted)
    after = 50 + int(np.ceil(m.gate_px)) + 2                # + 2 px for the noise
    assert m.agree[1][:50, g].mean() > 0.95
    assert not m.agree[:, after:, g].any()                  # both cameras' tracks disagree
    uv_m, vis_m = reorder(uv, rt.visible, m.index, m.agree)
    assert not vis_m[:, after:, g].any() and np.isnan(uv_m[:, after:, g]).all()


def test_the_cost_allows_a_drifted_fraction_of_frames(cameras):
    """Noise-free tracks, one camera's track of every point thrown off its point (50 px a
    frame, so off the line at once) for a fraction q of the frames, appearance at chance (NCC
    0): the pair cost is about q + APPEARANCE_WEIGHT / 2, so under MAX_COST = 0.8 for
    q = 0.4 (matched) and over it for q = 0.7 (not)."""
    from skel.cameras.match import APPEARANCE_WEIGHT, MAX_COST

    rt = shoe_tracks(cameras[:2], frames=100, points=20, seed=4, self_occlusion=False)
    chance = _ideal_appearance(rt.order, high=0.0, low=0.0)
    for q, matched in ((0.4, True), (0.7, False)):
        assert (q + APPEARANCE_WEIGHT / 2 < MAX_COST) == matched
        uv, _ = _drift(rt, fraction=1.0, start=int(100 * (1 - q)), rate_px=50.0)
        m = match_tracks(cameras[:2], uv, rt.visible, appearance=chance)
        precision, recall = match_quality(m.index, rt.order, rt.visible)
        assert (recall == 1.0 and precision == 1.0) if matched else m.index.shape[1] == 0


def test_two_weak_pairs_do_not_add_up_to_a_match():
    """Anchored assembly: a track of camera 2 seen 5 frames with each of cameras 0 and 1
    (10 in all) is not matched with min_frames 8; 8 frames with one of them are enough."""
    from skel.cameras.match import _assemble

    present = np.ones((3, 1), bool)
    zero = np.zeros((1, 1))
    five, eight = np.full((1, 1), 5.0), np.full((1, 1), 8.0)
    sums = {(0, 1): zero, (0, 2): zero, (1, 2): zero}
    counts = {(0, 1): np.full((1, 1), 20.0), (0, 2): five, (1, 2): five}
    limit = lambda n: np.ones(n.shape)                  # noqa: E731
    summed = _assemble(present, sums, counts, limit, 8)
    anchored = _assemble(present, sums, counts, limit, 8, anchored=True)
    assert summed.shape[1] == 1 and np.all(summed[:, 0] == 0)
    assert anchored.shape[1] == 1 and anchored[2, 0] == -1
    counts[1, 2] = eight
    assert _assemble(present, sums, counts, limit, 8, anchored=True)[2, 0] == 0


def test_rectified_epipolar_lines_are_rows(cameras):
    """Seen through the rectifying rotation, a 3D point lands on the same row in both
    cameras (the baseline is the x axis of both virtual cameras)."""
    from skel.cameras.match import rectifying_rotation

    a, b = cameras[0], cameras[1]
    R = rectifying_rotation(a, b)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    pts = np.random.default_rng(0).normal([0, 0, 100], 100, (20, 3))
    rows = []
    for cam in (a, b):
        r = (pts - cam.center) @ R.T
        rows.append(r[:, 1] / r[:, 2])
    assert np.allclose(rows[0], rows[1], atol=1e-12)


def test_rectified_patches_agree_where_raw_patches_do_not():
    """A textured plane facing a pair of cameras, one rolled 40 deg about its axis: after
    rectification the two views of the plane differ by a translation, so a point's patches
    correlate (NCC near 1) while the raw patches (`patch_ncc_cost`) do not."""
    import cv2

    from skel.cameras.match import patch_ncc_cost, rectified_ncc, rectifying_rotation
    from skel.cameras.rig import Camera
    from skel.synth.cameras import look_at

    K = np.array([[600.0, 0, 160], [0, 600, 120], [0, 0, 1]])
    cams = []
    for x, roll in ((-150.0, 0.0), (150.0, 40.0)):
        rvec, tvec = look_at(np.array([x, -1000.0, 0.0]), np.zeros(3), roll)
        cams.append(Camera(f"c{x}", (320, 240), K, np.zeros(5), rvec, tvec))
    R = rectifying_rotation(*cams)
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.random((400, 400)).astype(np.float32), (0, 0), 2.0)
    normal = R[2]                                        # the plane faces the virtual cameras

    def render(cam):
        u, v = np.meshgrid(np.arange(320.0), np.arange(240.0))
        ray = np.stack([(u - 160) / 600, (v - 120) / 600, np.ones_like(u)], -1) @ cam.R
        t = -(cam.center @ normal) / (ray @ normal)
        hit = cam.center + t[..., None] * ray            # on the plane through the origin
        s, w = hit @ R[0], hit @ R[1]                    # plane coordinates, mm
        return cv2.remap(texture, (s + 200).astype(np.float32), (w + 200).astype(np.float32),
                         cv2.INTER_LINEAR)

    images = [[render(c)] for c in cams]
    pts = rng.uniform(-60, 60, (8, 2))
    xyz = pts[:, :1] * R[0] + pts[:, 1:] * R[1]
    uv = np.stack([c.project(xyz)[None] for c in cams])          # (2, 1, 8, 2)
    vis = np.ones((2, 1, 8), bool)
    ncc = rectified_ncc(cams[0], cams[1], images[0], images[1], uv[0], vis[0], uv[1], vis[1],
                        half=7)(0)
    assert np.all(np.diag(ncc) > 0.95)
    assert np.all(ncc[~np.eye(8, dtype=bool)] < 0.6)
    raw = 1.0 - patch_ncc_cost([[im[0]] for im in images], uv, half=7, frames=[0],
                               weight_px=1.0)(0, 1)
    assert np.median(np.diag(raw)) < 0.6


def test_extra_cost_with_images_is_refused(cameras):
    """extra_cost belongs to the image-less matching: with appearance it would be ignored."""
    from skel.errors import SkelError

    rt = shoe_tracks(cameras, frames=20, points=10, seed=3)
    with pytest.raises(SkelError, match="extra_cost"):
        match_tracks(cameras, rt.uv, rt.visible, appearance=lambda a, b: None,
                     extra_cost=lambda a, b: 0.0)

"""Rank-constrained multi-frame flow (skel.track.rank) on a plane whose motion has rank 3."""

from __future__ import annotations

import numpy as np
import pytest

from skel.errors import SkelError
from skel.synth.video import plane
from skel.track.lk import pyramidal_lk, track_affine
from skel.track.rank import choose_rank, low_rank_fill, rank_flow


def _lk_tracks(video):
    """The reliable features tracked by affine LK, as rank_flow takes them: (reliable, tracks,
    known)."""
    reliable = video.kind == "reliable"
    lk = track_affine(video.frames, video.uv[0, reliable])
    tracks = np.zeros((1,) + video.uv.shape)
    known = np.zeros((1,) + video.uv.shape[:2], bool)
    tracks[0][:, reliable] = np.nan_to_num(lk.uv)
    known[0][:, reliable] = lk.visible
    return reliable, tracks, known


def _rank_tracks(video, rank=3):
    reliable, tracks, known = _lk_tracks(video)
    return rank_flow(video.frames[None], video.uv[None, 0], tracks, known, ~reliable,
                     rank=rank, levels=2)


@pytest.fixture(scope="module")
def turning_plane():
    # an affine motion of a plane: every trajectory is M_f [x0, y0, 1], rank 3 exactly
    return plane(frames=30, seed=0, noise=1.0)


def test_low_rank_fill_recovers_missing_entries_of_an_exact_low_rank_matrix():
    rng = np.random.default_rng(0)
    W = rng.normal(size=(60, 4)) @ rng.normal(size=(4, 25))
    mask = rng.random(W.shape) > 0.3
    Q, B = low_rank_fill(W, mask, 4)
    assert np.abs(Q @ B - W).max() < 1e-4


def _smooth_motion_matrix(rng, frames=120, columns=24, rank=6):
    """Tracks (2F, N) of rank ``rank`` whose motion factor varies smoothly in time, and a
    mask in which 20 frames in the middle see only rank - 2 of the columns (a frame's reliable
    entries too few to fix its row of Q)."""
    t = np.linspace(0.0, 1.0, frames)[:, None]
    Q = np.concatenate([np.sin(2 * np.pi * (t * rng.uniform(0.3, 1.0, rank) + rng.random(rank))),
                        np.cos(2 * np.pi * (t * rng.uniform(0.3, 1.0, rank)
                                            + rng.random(rank)))], axis=1)
    Q = Q.reshape(frames, 2, rank).reshape(2 * frames, rank) * 50.0
    W = Q @ rng.normal(size=(rank, columns))
    mask = np.ones(W.shape, bool)
    mask[2 * 50:2 * 70, rank - 2:] = False
    return W, mask


def test_low_rank_fill_smooth_motion_fills_frames_that_see_too_few_columns():
    rng = np.random.default_rng(3)
    W, mask = _smooth_motion_matrix(rng)
    F = W.shape[0] // 2
    chains = np.arange(2 * F).reshape(1, F, 2)
    Q0, B0 = low_rank_fill(W, mask, 6)
    Q1, B1 = low_rank_fill(W, mask, 6, chains=chains, smooth=1.0)
    scale = np.sqrt(np.mean(W ** 2))
    err0 = np.sqrt(np.mean((Q0 @ B0 - W)[~mask] ** 2)) / scale
    err1 = np.sqrt(np.mean((Q1 @ B1 - W)[~mask] ** 2)) / scale
    # alone, each of those rows of Q has 4 equations for 6 unknowns: the fill is arbitrary;
    # the neighbouring frames decide the rest (a smooth motion's second differences are
    # ~(2 pi / F)^2 of it: the prior costs next to nothing on the known entries)
    assert err0 > 0.3
    assert err1 < 0.01
    assert np.sqrt(np.mean((Q1 @ B1 - W)[mask] ** 2)) / scale < 0.01


def test_low_rank_fill_smooth_banded_solve_is_the_dense_one():
    from skel.geometry import _smooth_rows

    rng = np.random.default_rng(1)
    n, L, g, r = 2, 7, 2, 3
    chains = rng.permutation(n * L * g).reshape(n, L, g)
    A = rng.normal(size=(n * L * g, r, r))
    G = A @ np.swapaxes(A, 1, 2) + np.eye(r)
    for rows in chains:                      # the rows of an instant share their matrix
        G[rows[:, 1]] = G[rows[:, 0]]
    rhs = rng.normal(size=(n * L * g, r))
    S0 = rng.normal(size=(r, r))
    S = S0 @ S0.T
    Q = _smooth_rows(G, rhs, chains, S)
    D = np.diff(np.eye(L), 2, axis=0)
    for rows in chains:
        H = np.kron(D.T @ D, S)
        for t in range(L):
            H[t * r:(t + 1) * r, t * r:(t + 1) * r] += G[rows[t, 0]]
        for j in range(g):
            q = np.linalg.solve(H, rhs[rows[:, j]].reshape(-1)).reshape(L, r)
            np.testing.assert_allclose(Q[rows[:, j]], q, atol=1e-10)


def test_low_rank_fill_smooth_needs_every_row_in_one_chain():
    W = np.ones((8, 5))
    with pytest.raises(SkelError, match="chains"):
        low_rank_fill(W, np.ones(W.shape, bool), 2, chains=np.arange(6).reshape(1, 3, 2),
                      smooth=1.0)


def test_rank_constraint_tracks_edge_features_that_plain_lk_loses(turning_plane):
    video = turning_plane
    edge = video.kind == "edge"
    plain, _ = pyramidal_lk(video.frames, video.uv[0])
    plain_error = np.linalg.norm(plain - video.uv, axis=-1)[:, edge]
    result = _rank_tracks(video)
    error = np.linalg.norm(result.uv[0] - video.uv, axis=-1)
    assert np.sqrt(np.mean(plain_error ** 2)) > 3.0        # the aperture problem
    # 1 grey level of noise on stripes of ~45 grey levels: a few hundredths of a pixel
    assert np.sqrt(np.mean(error[:, edge] ** 2)) < 0.2
    assert np.sqrt(np.mean(error[:, ~edge] ** 2)) < 0.3
    assert result.observed[0][:, edge].mean() > 0.95
    # the reliable features' motion spans the space: Q B reproduces their own tracks
    assert result.Q.shape == (1, 30, 2, 3) and result.B.shape == (len(edge), 3)


def test_occluded_frames_of_an_edge_feature_are_filled_from_the_low_rank_model():
    clean = plane(frames=30, seed=0)
    j = int(np.flatnonzero(clean.kind == "edge")[0])
    x, y = clean.uv[18, j]
    video = plane(frames=30, seed=0, occluder=(18, x, y, 6))
    result = _rank_tracks(video)
    hidden = np.linalg.norm(video.uv[18:, j] - [x, y], axis=-1) < 4
    assert hidden.sum() >= 3
    assert not result.observed[0, 18:, j][hidden].any()
    error = np.linalg.norm(result.uv[0, 18:, j] - video.uv[18:, j], axis=-1)
    assert error[hidden].max() < 0.5


def test_rank_above_the_reliable_features_is_refused(turning_plane):
    video = turning_plane
    reliable = video.kind == "reliable"
    tracks = np.zeros((1,) + video.uv.shape)
    known = np.zeros((1,) + video.uv.shape[:2], bool)
    known[0][:, reliable] = True
    with pytest.raises(SkelError, match="reliable features"):
        rank_flow(video.frames[None], video.uv[None, 0], tracks, known, ~reliable,
                  rank=int(reliable.sum()) + 1)
    with pytest.raises(SkelError, match="positive integer"):
        rank_flow(video.frames[None], video.uv[None, 0], tracks, known, ~reliable, rank=0)


def _noisy_with_gaps(video):
    """The plane's tracks with 0.1 px noise and some entries unknown, as if features were lost
    for a while."""
    tracks = video.uv[None]
    known = np.ones(tracks.shape[:3], bool)
    known[0, 10:20, :5] = False
    return tracks + np.random.default_rng(0).normal(scale=0.1, size=tracks.shape), known


def test_choose_rank_finds_the_rank_of_affine_motion(turning_plane):
    # x_f = A_f x_0 + t_f: rank 3
    noisy, known = _noisy_with_gaps(turning_plane)
    best, errors = choose_rank(noisy, known, ranks=range(2, 8))
    assert best == 3
    assert errors[3] < 0.3 < errors[2]


def test_choose_rank_stops_the_sweep_with_the_rank_of_the_full_sweep(turning_plane):
    # the held-out error rises past the true rank; stopping once it has clearly risen picks
    # what trying every candidate picks, with the same errors for the candidates tried
    noisy, known = _noisy_with_gaps(turning_plane)
    best_all, errors_all = choose_rank(noisy, known, patience=None)
    best, errors = choose_rank(noisy, known)
    assert best == best_all == 3
    assert len(errors) < len(errors_all) == 15
    assert all(errors[r] == errors_all[r] for r in errors)


def test_a_refit_that_fails_after_dropping_drift_keeps_the_fit_before(turning_plane,
                                                                      monkeypatch):
    # one reliable feature jumps 20 px in the last 3 frames: the first fit marks entries as
    # drift and the model is refitted without them; a refit that comes out worse (here: made to
    # fail, as alternating least squares can on too few entries of a frame) is not taken
    import skel.track.rank as rank_module

    video = turning_plane
    reliable, tracks, known = _lk_tracks(video)
    j = int(np.flatnonzero(reliable)[0])
    tracks[0, 27:, j] += [20.0, 0.0]
    fits = []
    fill = rank_module.low_rank_fill

    def failing_refit(W, mask, r, **options):
        Q, B = fill(W, mask, r, **options)
        fits.append(mask.sum())
        return (Q, B) if len(fits) == 1 else (1e3 * Q, B)

    monkeypatch.setattr(rank_module, "low_rank_fill", failing_refit)
    result = rank_flow(video.frames[None], video.uv[None, 0], tracks, known, ~reliable,
                       rank=3, levels=2)
    assert len(fits) == 2 and fits[1] < fits[0]        # refitted without the drift, once
    error = np.linalg.norm(result.uv[0] - video.uv, axis=-1)
    assert np.sqrt(np.mean(error[:, video.kind == "edge"] ** 2)) < 0.2


def test_model_patch_area_is_zero_where_the_warp_is_degenerate():
    """det A_cfp = det J_cf / det J_c0 (J_cf = Q_cf G_p): the patch's area against its first;
    where the model squashes the patch to a line or blows it up tenfold the warp falls back to
    the identity for the flow, but the area is 0, so the occlusion gate does not count it seen."""
    from skel.track.rank import _warps

    G = np.array([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]])                   # (P=1, r=3, 2)
    scales = [(1.0, 1.0), (0.5, 0.5), (1.0, -1.0), (1.0, 0.001), (20.0, 20.0)]
    Q = np.array([[[[a, 0.0, 0.0], [0.0, b, 0.0]] for a, b in scales]])     # (C=1, F=5, 2, 3)
    A, area = _warps(Q, G, areas=True)
    np.testing.assert_allclose(area[0, :, 0], [1.0, 0.25, -1.0, 0.0, 0.0])
    np.testing.assert_allclose(A[0, 3, 0], np.eye(2))
    np.testing.assert_allclose(A[0, 1, 0], 0.5 * np.eye(2))

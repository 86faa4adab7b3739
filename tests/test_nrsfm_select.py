"""Choosing K by held-out prediction (skel.nrsfm.select)."""

from __future__ import annotations

import numpy as np
import pytest

from skel.errors import SkelError
from skel.nrsfm.bregler import bregler
from skel.nrsfm.select import choose_k
from skel.synth.nrsfm import scene


def fit(uv, visible, k):
    return bregler(uv, visible, k=k, polish=False)


@pytest.mark.parametrize("name, k", [("face", 4), ("shoe", 2)])
def test_the_true_number_of_basis_shapes_is_chosen(name, k):
    # 0.3 px of noise; the held-out error falls until K reaches the truth, then stops falling
    truth = scene(name, k=k, frames=120, noise_px=0.3, seed=2)
    curve = choose_k(fit, truth.uv, truth.visible, ks=range(1, k + 3), stop_early=False)
    assert curve.best == k
    mean = np.nanmean(curve.heldout_px, axis=1)
    assert np.all(np.diff(mean[:k]) < 0)
    # the training residual keeps falling (or stays) with K: it could not have chosen
    train = np.nanmean(curve.train_px, axis=1)
    assert train[-1] <= train[k - 1] * 1.01
    assert curve.heldout_px.shape == (k + 2, 3)


def test_progress_is_reported_per_fit():
    truth = scene("shoe", k=1, frames=40, seed=0)
    calls = []
    choose_k(fit, truth.uv, truth.visible, ks=[1, 2], progress=lambda d, t: calls.append((d, t)))
    assert calls == [(1, 6), (2, 6), (3, 6), (4, 6), (5, 6), (6, 6)]


def test_candidates_beyond_the_points_are_refused():
    truth = scene("shoe", k=1, frames=20, points=12, seed=0)
    with pytest.raises(SkelError, match="1 <= K <= P / 3 = 4") as info:
        choose_k(fit, truth.uv, truth.visible, ks=[2, 5])
    assert info.value.field == "basis"

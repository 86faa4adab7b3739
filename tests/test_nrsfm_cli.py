"""`skel nrsfm`: tracks in, shapes out, and a clear one-line error for degenerate tracks."""

from __future__ import annotations

import numpy as np
import pytest

from skel.cli import main
from skel.synth.nrsfm import scene


@pytest.fixture(scope="module")
def shoe():
    return scene("shoe", frames=60, k=2, noise_px=0.2, seed=1)


def _tracks(tmp_path, name="tracks.npz", **arrays):
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


def test_writes_shapes_that_reproject_onto_the_tracks(tmp_path, shoe, capsys):
    tracks = _tracks(tmp_path, uv=shoe.uv, visible=shoe.visible)
    out = tmp_path / "shapes.npz"
    assert main(["nrsfm", str(tracks), "--basis", "2", "--method", "bregler",
                 "--out", str(out)]) == 0
    assert "K = 2" in capsys.readouterr().out
    with np.load(out, allow_pickle=False) as data:
        points, rotations, translations = data["points"], data["rotations"], data["translations"]
        assert points.shape == (60, shoe.tracks.n_points, 3)
        assert rotations.shape == (1, 60, 2, 3) and data["basis"].shape == (2, shoe.tracks.n_points, 3)
        np.testing.assert_allclose(np.einsum("fk,kpj->fpj", data["coeffs"], data["basis"]),
                                   points, atol=1e-8)
        model = np.einsum("cfij,fpj->cfpi", rotations, points) + translations[:, :, None]
        # 0.2 px noise: the model is within a few noise levels of every track
        assert np.sqrt(np.mean(np.sum((model - shoe.uv) ** 2, -1))) < 0.5
        assert float(data["residual_px"]) < 0.5


def test_reads_a_skel_tracks_container(tmp_path, shoe, capsys):
    from skel.io.npz import write_npz

    tracks = tmp_path / "tracks.npz"
    write_npz(tracks, shoe.tracks)
    out = tmp_path / "shapes.npz"
    assert main(["nrsfm", str(tracks), "--basis", "1", "--method", "bregler",
                 "--out", str(out)]) == 0
    assert "60 frames x 100 points, 1 camera(s)" in capsys.readouterr().out


def test_auto_basis_writes_the_curve_that_chose_k(tmp_path, shoe, capsys):
    tracks = _tracks(tmp_path, uv=shoe.uv[0], visible=shoe.visible[0])   # (F, P, 2) accepted
    out = tmp_path / "shapes.npz"
    assert main(["nrsfm", str(tracks), "--basis", "auto", "--max-basis", "4", "--method",
                 "bregler", "--out", str(out)]) == 0
    assert "chosen by held-out prediction" in capsys.readouterr().out
    with np.load(out, allow_pickle=False) as data:
        ks, heldout = data["k_candidates"], data["k_heldout_px"]
        assert int(data["k"]) in ks and heldout.shape[0] == len(ks)
        # the rigid model (K = 1) predicts the hidden entries of a bending shoe worst
        assert np.nanmean(heldout[0]) > np.nanmean(heldout[list(ks).index(int(data["k"]))])


def _error(tmp_path, capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("skel: error:")
    return err


@pytest.mark.parametrize("arrays, message", [
    ({"xy": np.zeros((5, 10, 2))}, "expected an array 'uv'"),
    ({"uv": np.zeros((5, 10))}, "expected image positions of shape"),
    ({"uv": np.full((5, 10, 2), np.nan)}, "no 'visible' mask"),
    ({"uv": np.zeros((1, 10, 2))}, "at least 2 frames"),
    ({"uv": np.zeros((5, 10, 2)), "visible": np.ones((5, 9), bool)}, "mask of shape"),
    ({"uv": np.zeros((5, 10, 2)), "visible": np.eye(5, 10, dtype=bool) & False},
     "frame 0 has no visible point"),
    ({"uv": np.array([["a"] * 2] * 3)}, "expected numbers"),
])
def test_degenerate_tracks_are_one_line_errors(tmp_path, capsys, arrays, message):
    tracks = _tracks(tmp_path, **arrays)
    err = _error(tmp_path, capsys, ["nrsfm", str(tracks), "--basis", "1", "--method",
                                    "bregler", "--out", str(tmp_path / "s.npz")])
    assert message in err and "tracks.npz" in err
    assert not (tmp_path / "s.npz").exists()


def test_too_many_basis_shapes_pickles_and_existing_outputs_are_refused(tmp_path, shoe, capsys):
    tracks = _tracks(tmp_path, uv=shoe.uv[:, :, :9], visible=shoe.visible[:, :, :9])
    err = _error(tmp_path, capsys, ["nrsfm", str(tracks), "--basis", "4", "--method",
                                    "bregler", "--out", str(tmp_path / "s.npz")])
    assert "at least 3K = 12 points, got 9" in err
    pickled = _tracks(tmp_path, "pickled.npz", uv=np.array([{"a": 1}], dtype=object))
    err = _error(tmp_path, capsys, ["nrsfm", str(pickled), "--out", str(tmp_path / "s.npz")])
    assert "pickled.npz" in err
    existing = tmp_path / "exists.npz"
    existing.write_bytes(b"keep me")
    err = _error(tmp_path, capsys, ["nrsfm", str(tracks), "--basis", "1", "--out",
                                    str(existing)])
    assert "exists already" in err and existing.read_bytes() == b"keep me"
    err = _error(tmp_path, capsys, ["nrsfm", str(tracks), "--basis", "two", "--out",
                                    str(tmp_path / "s.npz")])
    assert "--basis" in err


@pytest.mark.parametrize("name, k", [("shoe", 2), ("face", 4)])
def test_the_default_auto_basis_chooses_the_true_k(tmp_path, capsys, name, k):
    # the CLI's defaults (BMM, --basis auto): screened by held-out prediction, the chosen K
    # fitted by BMM; 0.3 px of noise, as tests/test_nrsfm_select.py
    truth = scene(name, k=k, frames=120, noise_px=0.3, seed=2)
    tracks = _tracks(tmp_path, uv=truth.uv, visible=truth.visible)
    out = tmp_path / "shapes.npz"
    assert main(["nrsfm", str(tracks), "--out", str(out)]) == 0
    assert f"K = {k} (chosen by held-out prediction" in capsys.readouterr().out
    with np.load(out, allow_pickle=False) as data:
        assert int(data["k"]) == k and str(data["method"]) == "bmm"
        # the sweep stopped after the first K that did not improve on the chosen one
        fitted = np.isfinite(data["k_heldout_px"]).all(axis=1)
        assert list(data["k_candidates"][fitted]) == list(range(1, k + 2))

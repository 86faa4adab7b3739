"""The study's markerless sections (skel_study.study.video) at small sizes, and their scores."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel_study.study import video as study
from skel.synth.nrsfm import scene
from skel.types import Shapes

PNG = b"\x89PNG\r\n\x1a\n"


def check_section(sec, out, id_):
    """The fields the report needs, JSON round trip, every figure a PNG that exists."""
    assert sec["id"] == id_
    assert json.loads(json.dumps(sec, allow_nan=False)) == sec
    for fig in sec["figures"]:
        path = out / fig["path"]
        assert path.read_bytes()[:8] == PNG, fig["path"]
        assert fig["path"] in sec["outputs"]
    for rel in sec["outputs"]:
        assert (out / rel).is_file(), rel
    for table in sec["tables"]:
        for row in table["rows"]:
            assert all(isinstance(c, (str, int, float)) or c is None for c in row)


def column(table, name):
    i = table["header"].index(name)
    return [row[i] for row in table["rows"]]


def model_key(label):
    """The key of a row's model in the paper's tables: "rigid", the K of "K = 3 (bmm)", or None
    (a row the paper has no number for)."""
    if label.startswith("rigid"):
        return "rigid"
    if label.startswith("K = "):
        return int(label.split()[2])
    return None


# -- scores ---------------------------------------------------------------------------------------

def test_an_aligned_copy_of_the_truth_scores_zero():
    sc = scene("face", frames=10, seed=0)
    truth = sc.shapes
    # any rotation, a reflection (the depth flip) and a scale are not errors
    Q = Rotation.from_euler("xyz", [30, -50, 80], degrees=True).as_matrix() @ np.diag([1, 1, -1])
    moved = Shapes(truth.points @ Q.T * 3.7, truth.basis @ Q.T * 3.7, truth.coeffs)
    assert study.percent_of_size(moved, truth) < 1e-9


def test_the_percent_error_is_the_rms_distance_over_the_size():
    truth = np.array([[[0.0, 0, 0], [100.0, 0, 0], [50.0, 30, 10], [50.0, -30, -10]]])
    assert study.object_size_mm(truth) == pytest.approx(100.0)
    # two of four points moved 1 mm apart along their line: a change of shape, RMS sqrt(1/2) mm
    # before alignment; alignment and scale reduce it but cannot undo it
    estimate = truth.copy()
    estimate[0, 0, 0] -= 1.0
    estimate[0, 1, 0] += 1.0
    t = Shapes(truth, truth, np.ones((1, 1)))
    e = Shapes(estimate, estimate, np.ones((1, 1)))
    rms = study.rms_error_mm(e, t)
    assert 0.1 < rms <= np.sqrt(0.5) + 1e-9
    assert study.percent_of_size(e, t) == pytest.approx(100 * rms / 100.0)


def test_tracking_rms_is_over_the_mask_only():
    truth = np.zeros((1, 2, 2, 2))
    estimate = truth.copy()
    estimate[0, 0, 0] = [3.0, 4.0]
    estimate[0, 1, 1] = [100.0, 0.0]
    mask = np.array([[[True, True], [True, False]]])
    assert study.tracking_rms_px(estimate, truth, mask) == pytest.approx(np.sqrt(25 / 3))


def test_the_rigid_factorisation_of_a_rigid_scene_is_exact():
    sc = scene("shoe", k=1, frames=30, seed=0)           # rigid, noise-free
    result = study._rigid_factorisation(sc.uv, sc.visible)
    assert study.percent_of_size(result.shapes, sc.shapes) < 1e-3


# -- sections -------------------------------------------------------------------------------------

def test_table2_has_the_papers_column_and_the_non_rigid_model_beats_rigid(tmp_path):
    calls = []
    sec = study.table2(tmp_path, frames=40, progress=lambda d, t: calls.append((d, t)))
    check_section(sec, tmp_path, "table2")
    assert sec["title"].startswith("Table 2")
    (table,) = sec["tables"]
    # each row's paper column is the paper's entry for that row's model, in the paper's order
    keys = [model_key(label) for label in column(table, "method")]
    assert keys == ["rigid", 1, 2, 3, 4, 5]
    assert column(table, "paper (% of face size)") == [study.PAPER_TABLE2_PCT[k] for k in keys]
    skel = column(table, "Skel error (% of face size)")
    rigid, k1, true_k = skel[0], skel[1], skel[4]
    # rigid and K = 1 are the same model (one rigid shape), fitted by two algorithms
    assert k1 == pytest.approx(rigid, rel=0.05)
    # the face's modes are 3-20 % of its size; with the true K only noise (0.5 px) is left
    assert true_k < 0.5 * rigid
    assert calls[-1][0] == calls[-1][1]


def _k_curves(tmp_path, data_root, **options):
    return study.k_curves(tmp_path, frames=20, data_root=data_root, **options)


def check_scene_rows(sec, table, n_rows):
    assert len(table["rows"]) == n_rows          # each scene with one camera and with two
    for row in table["rows"]:
        true_k = row[3]
        errors = row[5:]
        if row[0] != "shoe":                     # Bregler fails on the shoe (see the report)
            assert errors[true_k - 1] < errors[0]
        if errors[true_k - 1] >= errors[0]:
            assert row[0] in sec["text"]         # a miss is named in the text


def test_k_curves_without_the_data_says_so_and_still_draws_the_scenes(tmp_path):
    # one scene here: the three are checked, with the data, in the next test
    sec = _k_curves(tmp_path, tmp_path / "no data here", scenes=("torso",))
    check_section(sec, tmp_path, "k_curves")
    assert "not run" in sec["text"] and "not found" in sec["text"]
    (table,) = sec["tables"]                     # only the synthetic scenes
    check_scene_rows(sec, table, 2)


@pytest.mark.data
def test_k_curves_on_the_standard_sequences_sits_beside_dai(tmp_path, data_dir):
    sec = _k_curves(tmp_path, data_dir)
    check_section(sec, tmp_path, "k_curves")
    check_scene_rows(sec, sec["tables"][0], 6)
    assert "not run" not in sec["text"]
    sequences = sec["tables"][1]
    # each sequence is fitted at its published K and shown beside its own published error
    names = column(sequences, "sequence")
    assert names == list(study.DAI_2012)
    assert column(sequences, "K") == [study.DAI_2012[n][0] for n in names]
    assert column(sequences, "Dai et al. 2012 error") == [study.DAI_2012[n][1] for n in names]
    skel = dict(zip(column(sequences, "sequence"), column(sequences, "Skel BMM error")))
    # BMM is the same method as Dai et al.: within a factor of 1.5 of each published number
    for name, (_, dai) in study.DAI_2012.items():
        assert skel[name] < 1.5 * dai


def test_table4_has_the_papers_column_and_the_truth_k_beats_rigid(tmp_path):
    sec = study.table4(tmp_path, points=40, frames=40)     # fewer frames: too few matches
    check_section(sec, tmp_path, "table4")
    assert sec["title"].startswith("Table 4")
    (table,) = sec["tables"]
    # each row's paper column is the paper's entry for that row's model; triangulation has none
    keys = [model_key(label) for label in column(table, "model")]
    assert keys == ["rigid", 1, 2, 3, 4, 5, None]
    assert column(table, "paper (mm)") == [study.PAPER_TABLE4_MM.get(k) for k in keys]
    skel = column(table, "Skel RMS, triangulated entries (mm)")
    # triangulation of 0.5 px noise at ~1.5 m with a 900 px focal length: ~1 mm
    assert skel[-1] < 2.0
    # the shoe bends (K = 3): its true model beats one rigid shape
    assert skel[3] < skel[0]
    assert "precision" in sec["text"] and "projected" in sec["text"]


def test_video_to_shapes_runs_the_chain_and_draws_figure_4(tmp_path):
    # The scene covers the same motion whatever the number of frames, so a short video has
    # large steps between frames and no tracker holds (Skel's needs about 200 frames, the
    # section's default): at this size only the chain and its outputs are checked.
    sec = study.video_to_shapes(tmp_path, frames=40)
    check_section(sec, tmp_path, "video")
    tracking, recon = sec["tables"]
    assert tracking["header"] == ["tracker", "reliable features (px)", "edge features (px)"]
    assert len(tracking["rows"]) == 3
    assert all(isinstance(v, float) for row in tracking["rows"] for v in row[1:])
    errors = dict(recon["rows"])
    assert set(errors) == {"Skel tracks", "true 2D positions", "plain LK tracks"}
    assert {f["path"] for f in sec["figures"]} == {"report/video_overlay.png",
                                                   "report/video_error.png"}

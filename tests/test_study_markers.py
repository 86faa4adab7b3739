"""The report's skin-marker sections (skel_study.study.markers) at small sizes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skel.geometry import make_transform
from skel_study.study import markers as M
from skel.synth.markers import gait

PNG = b"\x89PNG\r\n\x1a\n"


def clean_gait(side="right", seed=1):
    """One stride without skin artefact or noise: every marker is fixed to its bone."""
    return gait(seed=seed, cycles=1, side=side, artefact_mm=0.0, jiggle_mm=0.0, noise_mm=0.0)


def check_section(result, out, section_id):
    """What every section must satisfy: JSON round trip, numbers in rows, PNG figures."""
    assert result["id"] == section_id
    assert json.loads(json.dumps(result)) == result
    for table in result["tables"]:
        for row in table["rows"]:
            assert len(row) == len(table["header"])
            # Leading labels (segment, method), then numbers or None: never formatted strings.
            first = next(i for i, cell in enumerate(row) if not isinstance(cell, str))
            assert first in (1, 2)
            assert all(cell is None or isinstance(cell, (int, float)) for cell in row[first:])
    for figure in result["figures"]:
        path = out / figure["path"]
        assert path.is_file() and path.read_bytes()[:8] == PNG
        assert figure["path"] in result["outputs"]


class Progress(list):
    def __call__(self, done, total):
        self.append((done, total))


# -- scoring --------------------------------------------------------------------------------------

def test_table3_errors_are_zero_for_the_true_motion_in_any_bone_frame():
    trial = clean_gait()
    T = trial.T_world_thigh.matrix
    clean = trial.clean.select(trial.segments["thigh"]).xyz
    assert M.table3_errors(T, T, clean) == pytest.approx((0, 0, 0), abs=1e-9)
    # Each method's bone frame is its own: a constant change of the bone frame is no error.
    T_other = T @ make_transform(np.eye(3)[[1, 2, 0]], [10.0, -5.0, 3.0])
    assert M.table3_errors(T_other, T, clean) == pytest.approx((0, 0, 0), abs=1e-9)


def test_table3_errors_of_a_known_offset_rotation():
    trial = clean_gait()
    T = trial.T_world_thigh.matrix
    clean = trial.clean.select(trial.segments["thigh"]).xyz
    # A 2 deg rotation about the lab's vertical through the origin from frame 1 on.
    c, s = np.cos(np.radians(2.0)), np.sin(np.radians(2.0))
    Q = make_transform([[c, -s, 0], [s, c, 0], [0, 0, 1]], [0, 0, 0])
    T_est = T.copy()
    T_est[1:] = Q @ T[1:]
    _, orientation_deg, _ = M.table3_errors(T_est, T, clean)
    assert orientation_deg == pytest.approx(2.0 * (len(T) - 1) / len(T), rel=1e-9)


def test_pin_errors_of_the_pins_themselves_are_zero():
    trial = clean_gait()
    T = trial.T_world_shank.matrix
    angle, origin = M.pin_errors(T, T, ref=5)
    assert np.allclose(angle, 0, atol=1e-6) and np.allclose(origin, 0, atol=1e-9)


def test_every_method_is_exact_on_artefact_free_markers():
    """No skin artefact, no noise: rigid, PCT, interval and factorisation K=1, 2 all give the
    true motion (to rounding), and K=1 of a rigid scene is the rigid fit."""
    scores = M.score_trials([clean_gait()], M.table3_methods(max_basis=2))
    assert {name for _, name in scores} == {m[0] for m in M.table3_methods(max_basis=2)}
    for key, values in scores.items():
        assert np.all(np.abs(values) < 1e-6), key


# -- sections -------------------------------------------------------------------------------------

def test_table3_section_has_the_papers_column_and_a_figure(tmp_path):
    progress = Progress()
    result = M.table3(tmp_path, n_datasets=1, progress=progress)
    check_section(result, tmp_path, "table3")
    assert result["title"].startswith("Table 3")
    assert progress[-1] == (2, 2)                     # one data set, two segments
    (table,) = result["tables"]
    assert "paper (mm)" in table["header"]
    rows = {row[0]: row for row in table["rows"]}
    paper = table["header"].index("paper (mm)")
    # each row's paper column is the paper's entry for that row's model, in the paper's order;
    # the methods the paper did not run have none
    assert list(rows) == ["rigid (Spoor & Veldpaus)", *(f"factorisation K={k}" for k in
                                                        range(1, 6)),
                          "point cluster technique", "interval deformation (harmonic)"]
    assert rows["rigid (Spoor & Veldpaus)"][paper] == M.PAPER_TABLE3_RIGID_MM
    assert [rows[f"factorisation K={k}"][paper] for k in range(1, 6)] == [
        M.PAPER_TABLE3_FACTOR_MM[k] for k in range(1, 6)]
    assert rows["point cluster technique"][paper] is None
    assert rows["interval deformation (harmonic)"][paper] is None
    rigid = rows["rigid (Spoor & Veldpaus)"]
    # The mean column is the mean of the thigh and shank columns.
    assert rigid[3] == pytest.approx(0.5 * (rigid[1] + rigid[2]))
    # K=1 is a rigid shape fitted to all frames instead of the reference: close to the rigid fit.
    assert rows["factorisation K=1"][1] == pytest.approx(rigid[1], rel=0.05)
    assert rows["factorisation K=1"][2] == pytest.approx(rigid[2], rel=0.05)
    assert rigid[1] > 0 and rigid[2] > 0


def test_sta_pins_without_data_says_so(tmp_path):
    result = M.sta_pins(tmp_path / "out", data_root=tmp_path)
    check_section(result, tmp_path / "out", "sta_pins")
    assert result["tables"] == [] and result["figures"] == []
    assert "not found" in result["text"] and "sta_isb" in result["text"]


@pytest.mark.data
def test_sta_pins_on_two_small_real_trials(tmp_path, data_dir):
    """Two of the ISB samples (linked, not copied) keep the test to a few seconds."""
    folder = tmp_path / "data" / "sta_isb"
    folder.mkdir(parents=True)
    for stem in ("UNIBO_stepUp", "NTU_walking"):
        source = data_dir / "sta_isb" / f"dataSample_{stem}.mat"
        (folder / source.name).symlink_to(source)
    progress = Progress()
    result = M.sta_pins(tmp_path / "out", data_root=tmp_path / "data", progress=progress)
    check_section(result, tmp_path / "out", "sta_pins")
    assert progress[-1][0] == progress[-1][1]
    pose_table, knee_table = result["tables"]
    rows = {(row[0], row[1]): row for row in pose_table["rows"]}
    for kind in ("thigh", "shank"):
        rigid = rows[(kind, "rigid (Spoor & Veldpaus)")]
        assert rigid[3] == pytest.approx(0.0, abs=1e-9)       # rigid against itself
        assert rigid[5] == rigid[6] == 2                      # defined on both segments
        assert rigid[2] > 0 and rigid[4] > 0
        k1 = rows[(kind, "factorisation K=1")]
        assert k1[2] == pytest.approx(rigid[2], rel=0.05)
    knee = {row[0]: row for row in knee_table["rows"]}
    assert knee["rigid (Spoor & Veldpaus)"][1] == 2
    assert all(v >= 0 for v in knee["rigid (Spoor & Veldpaus)"][2:])


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_table1_chain_gives_the_true_knee_angles_without_artefact(side):
    trial = clean_gait(side)
    for method in M.knee_methods():
        angles = M.chain_knee_angles(trial, *method)
        for key, _ in M.KNEE_ANGLES:
            assert np.allclose(angles[key], trial.knee[key], atol=1e-6), (method[0], key)


def test_knee_angles_section(tmp_path):
    progress = Progress()
    result = M.knee_angles(tmp_path, seed=0, cycles=1, progress=progress)
    check_section(result, tmp_path, "knee_angles")
    assert progress[-1] == (len(M.knee_methods()),) * 2
    (table,) = result["tables"]
    rows = {row[0]: row for row in table["rows"]}
    assert set(rows) == {"truth"} | {m[0] for m in M.knee_methods()}
    peak = float(np.max(gait(seed=0, cycles=1).knee["flexion_deg"]))
    assert rows["truth"][1:4] == [0.0, 0.0, 0.0]
    assert rows["truth"][4] == pytest.approx(peak)
    assert all(row[5] == pytest.approx(peak) for row in rows.values())
    rigid = rows["rigid (Spoor & Veldpaus)"]
    assert all(isinstance(v, float) and v >= 0 for v in rigid[1:4])
    (figure,) = result["figures"]
    assert figure["path"].endswith(".png")

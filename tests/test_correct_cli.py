"""`skel correct`: files in, bone poses out, through the command line."""

import numpy as np
import pytest

from skel.cli import main
from skel.geometry import invert_transform
from skel.io import write_markers
from skel.synth.markers import knee_flexion

THIGH = ",".join(f"thigh_{i}" for i in range(1, 9))
SHANK = ",".join(f"shank_{i}" for i in range(1, 9))


@pytest.fixture
def trial(tmp_path):
    truth = knee_flexion(duration_s=2.0, rate_hz=50.0)
    path = tmp_path / "trial.trc"
    write_markers(path, truth.markers)
    return path, truth


def relative(T, ref=0):
    return T @ invert_transform(T[ref])


def test_rigid_correction_recovers_noise_free_bone_motion(tmp_path, trial):
    path, truth = trial
    out = tmp_path / "poses.npz"
    assert main(["correct", str(path), "--segment", f"thigh={THIGH}", "--segment",
                 f"shank={SHANK}", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as poses:
        np.testing.assert_allclose(poses["time"], truth.markers.time)
        for name, true in (("thigh", truth.T_world_thigh), ("shank", truth.T_world_shank)):
            # TRC keeps 10 significant digits: ~1e-7 mm on 1 m coordinates.
            np.testing.assert_allclose(relative(poses[f"T_world_{name}"]),
                                       relative(true.matrix), atol=1e-5)


def test_csv_output_has_a_header_naming_units(tmp_path, trial):
    path, _ = trial
    out = tmp_path / "poses.csv"
    assert main(["correct", str(path), "--segment", f"thigh={THIGH}", "--out", str(out)]) == 0
    header = out.read_text().splitlines()[0].split(",")
    assert header == ["time_s", "thigh_x_mm", "thigh_y_mm", "thigh_z_mm", "thigh_qw",
                      "thigh_qx", "thigh_qy", "thigh_qz"]
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:8], axis=1), 1.0, atol=1e-8)


def test_frames_with_too_few_markers_are_nan_with_a_warning(tmp_path, trial, capsys):
    path, truth = trial
    xyz = truth.markers.xyz.copy()
    xyz[10:15, :6] = np.nan  # only 2 thigh markers left in frames 10-14
    from skel.types import Markers

    gappy = tmp_path / "gappy.trc"
    write_markers(gappy, Markers(truth.markers.names, truth.markers.time, xyz))
    out = tmp_path / "p.npz"
    with pytest.warns(UserWarning, match="thigh: 5 of 100 frames"):
        assert main(["correct", str(gappy), "--segment", f"thigh={THIGH}", "--out",
                     str(out)]) == 0
    with np.load(out, allow_pickle=False) as poses:
        T = poses["T_world_thigh"]
    assert np.isnan(T[10:15]).all() and np.isfinite(T[:10]).all()


def test_existing_output_is_kept_unless_overwrite(tmp_path, trial, capsys):
    path, _ = trial
    out = tmp_path / "p.npz"
    out.write_bytes(b"old")
    assert main(["correct", str(path), "--segment", f"thigh={THIGH}", "--out", str(out)]) == 2
    assert out.read_bytes() == b"old"
    assert "exists already" in capsys.readouterr().err
    assert main(["correct", str(path), "--segment", f"thigh={THIGH}", "--out", str(out),
                 "--overwrite"]) == 0


@pytest.mark.parametrize("segment, message", [
    ("thigh=thigh_1,thigh_2", "at least 3 markers"),
    ("thigh=thigh_1,thigh_2,nope", "no marker named 'nope'"),
])
def test_bad_segments_exit_2_naming_the_problem(tmp_path, trial, capsys, segment, message):
    path, _ = trial
    assert main(["correct", str(path), "--segment", segment, "--out",
                 str(tmp_path / "p.npz")]) == 2
    assert message in capsys.readouterr().err


def test_knee_angles_from_the_standing_reference_match_the_truth(tmp_path, trial):
    # The generator's subject stands in frame 0 with straight knee and hip, facing +X, Z up: the
    # anatomical frames are lab-aligned there, which is what --lab-axes x,z,-y assumes.
    path, truth = trial
    out = tmp_path / "poses.npz"
    assert main(["correct", str(path), "--segment", f"thigh={THIGH}", "--segment",
                 f"shank={SHANK}", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as poses:
        flexion = poses["knee_flexion_deg"]
        rotation = poses["knee_internal_rotation_deg"]
    np.testing.assert_allclose(flexion, truth.knee["flexion_deg"], atol=1e-4)
    np.testing.assert_allclose(rotation, truth.knee["internal_rotation_deg"], atol=1e-4)


@pytest.mark.parametrize("method", ["pct", "pct-mass", "interval", "factor"])
def test_every_method_recovers_noise_free_rigid_motion(tmp_path, trial, method):
    # Without artefact every correction must reduce to the rigid motion of the bone.
    path, truth = trial
    out = tmp_path / f"{method}.npz"
    assert main(["correct", str(path), "--segment", f"thigh={THIGH}", "--method", method,
                 "--order", "1", "--basis", "2", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as poses:
        np.testing.assert_allclose(relative(poses["T_world_thigh"]),
                                   relative(truth.T_world_thigh.matrix), atol=1e-4)

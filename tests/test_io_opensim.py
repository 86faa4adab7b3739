"""Files for OpenSim: `skel correct --out ANGLES.mot --out MARKERS.trc`, read back by a reader
written here from OpenSim's own format rules (no opensim dependency: it needs numpy 2).

MOT (OpenSim Storage, version 1): header lines up to ``endheader`` with ``nRows``, ``nColumns``
(time included) and ``inDegrees``; a row of labels starting with ``time``; nRows rows of nColumns
numbers. TRC (OpenSim's TRCFileAdapter): ``PathFileType`` line; a line of keys and one of values
(DataRate, CameraRate, NumFrames, NumMarkers, Units, ...); ``Frame#``/``Time``/marker names; the
X1 Y1 Z1 ... row; then per frame its number, time and 3 NumMarkers coordinates (empty when
missing). OpenSim's ground: X forward, Y up, Z right.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_mocap_global import hinge_trial

from skel.cli import main
from skel.errors import SkelError
from skel.io import write_markers
from skel.io.opensim import to_opensim_axes, write_mot
from skel.io.poses import read_poses
from skel.mocap.kinematics import axes_matrix
from skel.types import Markers


def read_mot_by_the_rules(path):
    lines = path.read_text().splitlines()
    end = lines.index("endheader")
    header = dict(line.split("=", 1) for line in lines[1:end] if "=" in line)
    labels = lines[end + 1].split("\t")
    rows = [line.split("\t") for line in lines[end + 2:] if line.strip()]
    assert header["version"] == "1" and header["inDegrees"] == "yes"
    assert int(header["nRows"]) == len(rows) and int(header["nColumns"]) == len(labels)
    assert labels[0] == "time" and all(len(r) == len(labels) for r in rows)
    return labels, np.array(rows, dtype=float)


def read_trc_by_the_rules(path):
    lines = path.read_text().split("\n")
    assert lines[0].startswith("PathFileType\t4")
    info = dict(zip(lines[1].split("\t"), lines[2].split("\t")))
    n, m = int(info["NumFrames"]), int(info["NumMarkers"])
    names = [c for c in lines[3].split("\t")[2:] if c]
    assert lines[3].startswith("Frame#\tTime") and len(names) == m
    assert lines[4].split("\t")[2:5] == ["X1", "Y1", "Z1"]
    rows = [line.split("\t") for line in lines[5:] if line.strip()]
    assert len(rows) == n and all(len(r) == 2 + 3 * m for r in rows)
    assert [int(r[0]) for r in rows] == list(range(1, n + 1))
    xyz = np.array([[float(v) if v else np.nan for v in r[2:]] for r in rows]).reshape(n, m, 3)
    return info["Units"], names, np.array([float(r[1]) for r in rows]), xyz


@pytest.fixture
def trial(tmp_path):
    xyz_t, xyz_s, _, _ = hinge_trial(n=80)
    names = [f"t{i}" for i in range(8)] + [f"s{i}" for i in range(6)]
    xyz = np.concatenate([xyz_t, xyz_s], axis=1)
    xyz[10:14, 3] = np.nan
    write_markers(tmp_path / "t.trc", Markers(names, np.arange(80) / 100.0, xyz))
    return tmp_path / "t.trc", names, xyz


def test_mot_and_trc_for_opensim_read_back_by_its_rules(trial, tmp_path):
    path, names, xyz = trial
    segs = ["--segment", "thigh=" + ",".join(names[:8]), "--segment",
            "shank=" + ",".join(names[8:])]
    outs = [tmp_path / "a.mot", tmp_path / "m.trc", tmp_path / "p.npz"]
    assert main(["correct", str(path), *segs, "--angles", "hinge=thigh,shank", *[
        a for o in outs for a in ("--out", str(o))]]) == 0
    poses = read_poses(outs[2])
    labels, table = read_mot_by_the_rules(outs[0])
    assert labels == ["time", "knee_flexion", "knee_adduction", "knee_rotation",
                      "hinge_flexion", "hinge_adduction", "hinge_rotation"]
    np.testing.assert_allclose(table[:, 0], poses.time, atol=1e-9)
    np.testing.assert_allclose(table[:, 1], poses.knee["flexion_deg"], atol=1e-7)
    assert np.ptp(table[:, 1]) > 50                          # the trial flexes 60 deg
    units, trc_names, time, virtual = read_trc_by_the_rules(outs[1])
    assert units == "mm" and trc_names == names
    # The clusters here are rigid: the bone-embedded markers are the markers (also where one
    # was unseen), in OpenSim's axes: X = lab x, Y = lab z (up), Z = -lab y (right).
    truth = xyz.copy()
    truth[10:14, 3] = hinge_trial(n=80)[0][10:14, 3]
    expected = np.stack([truth[..., 0], truth[..., 2], -truth[..., 1]], axis=-1)
    np.testing.assert_allclose(virtual, expected, atol=1e-6)
    np.testing.assert_allclose(to_opensim_axes(truth, axes_matrix("x,z,-y")), expected)


def test_outputs_are_checked_before_the_work(trial, tmp_path, capsys):
    path, names, _ = trial
    seg = ["--segment", "thigh=" + ",".join(names[:8])]
    assert main(["correct", str(path), *seg, "--out", str(tmp_path / "a.xlsx")]) == 2
    assert "expected one of .npz, .csv, .mot, .trc" in capsys.readouterr().err
    assert main(["correct", str(path), *seg, "--out", str(tmp_path / "a.mot")]) == 2
    assert "no angles to write" in capsys.readouterr().err
    assert not (tmp_path / "a.mot").exists()
    with pytest.raises(SkelError, match="spaces"):
        write_mot(tmp_path / "b.mot", np.zeros(2), {"knee flexion": np.zeros(2)})


def test_trc_after_filling_carries_the_filled_reference_posture(trial, tmp_path):
    """With --fill-gaps and --reference auto the reference frame may hold a marker the raw file
    lost: the virtual markers start from the filled posture, so they are complete there."""
    path, names, xyz = trial
    raw = xyz.copy()
    raw[:3, :2] = np.nan                # no complete raw frame before 3; filled, frame 0 is
    write_markers(path, Markers(names, np.arange(80) / 100.0, raw), overwrite=True)
    out = tmp_path / "m.trc"
    assert main(["correct", str(path), "--segment", "thigh=" + ",".join(names[:8]),
                 "--reference", "auto", "--fill-gaps", "0.05", "--out", str(out)]) == 0
    _, _, _, virtual = read_trc_by_the_rules(out)
    assert np.isfinite(virtual).all()
    truth = hinge_trial(n=80)[0]         # the rigid thigh cluster, with nothing lost
    expected = np.stack([truth[..., 0], truth[..., 2], -truth[..., 1]], axis=-1)
    np.testing.assert_allclose(virtual, expected, atol=1e-6)

"""`skel correct --angles JOINT=PROXIMAL,DISTAL[:side]`: joint angles of any two named segments.

The knee trial of test_mocap_global under other segment names must give the knee angles that
the thigh/shank naming gives, and the written files must carry them back.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_mocap_global import hinge_trial

from skel.cli import main
from skel.errors import SkelError
from skel.io import write_markers
from skel.io.poses import read_poses
from skel.pipeline.correct import correct, parse_angles
from skel.types import Markers


def trial(n=120):
    xyz_t, xyz_s, _, _ = hinge_trial(n=n)
    names = [f"t{i}" for i in range(8)] + [f"s{i}" for i in range(6)]
    return Markers(names, np.arange(n) / 100.0, np.concatenate([xyz_t, xyz_s], axis=1)), names


def test_named_joint_angles_equal_the_knee_angles_of_thigh_and_shank():
    markers, names = trial()
    knee = correct(markers, {"thigh": names[:8], "shank": names[8:]}, reference="0")
    other = correct(markers, {"upper": names[:8], "lower": names[8:]}, reference="0",
                    angles=["knee=upper,lower"])
    assert not other.knee                      # no thigh/shank names: no implicit knee
    for key in ("flexion_deg", "adduction_deg", "internal_rotation_deg"):
        np.testing.assert_allclose(other.joints["knee"][key], knee.knee[key], atol=1e-9)
    assert np.ptp(other.joints["knee"]["flexion_deg"]) > 50      # the trial flexes 60 deg
    left = correct(markers, {"upper": names[:8], "lower": names[8:]}, reference="0",
                   angles=["knee=upper,lower:left"])
    # The left side mirrors adduction and rotation, not flexion.
    np.testing.assert_allclose(left.joints["knee"]["flexion_deg"],
                               other.joints["knee"]["flexion_deg"], atol=1e-9)


def test_joint_angles_are_written_and_read_back(tmp_path):
    markers, names = trial()
    write_markers(tmp_path / "t.trc", markers)
    outs = [tmp_path / "p.npz", tmp_path / "p.csv"]
    assert main(["correct", str(tmp_path / "t.trc"), "--segment", "a=" + ",".join(names[:8]),
                 "--segment", "b=" + ",".join(names[8:]), "--angles", "knee=a,b", "--out",
                 str(outs[0]), "--out", str(outs[1])]) == 0
    npz, csv = (read_poses(p) for p in outs)
    np.testing.assert_allclose(csv.joints["knee"]["flexion_deg"],
                               npz.joints["knee"]["flexion_deg"], rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("spec, message", [
    ("knee=thigh", "JOINT=PROXIMAL,DISTAL"),
    ("knee=thigh,foot", "no segment named 'foot'"),
    ("knee=thigh,shank:up", "side left or right"),
    ("knee=thigh,thigh", "two different segments"),
])
def test_bad_joint_specs_say_what_is_expected(spec, message):
    with pytest.raises(SkelError, match=message) as err:
        parse_angles([spec], {"thigh": [], "shank": []})
    assert err.value.field == "--angles"

"""Functional joint calibration: SCoRE centre and SARA axis on motion with a known joint.

Ground truth: segment a moves smoothly; segment b hangs from it at a known centre (c_a in a's
frame, c_b in b's), turning about a known axis (hinge) or about three axes (ball). Noise-free,
the equations are exact, so the centre and axis come back to round-off (1e-6 mm / 1e-6 rad is
far above float error on 1 m coordinates and far below anything a lab would notice).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skel.errors import SkelError
from skel.geometry import make_transform
from skel.mocap.joint import calibrate_joint, sara_axis, score_centre
from skel.synth.clusters import smooth_motion

C_A = np.array([10.0, -420.0, 5.0])      # knee centre in the thigh frame, mm
C_B = np.array([-3.0, 8.0, 2.0])         # and in the shank frame
AXIS_B = np.array([0.1, 0.05, 1.0]) / np.linalg.norm([0.1, 0.05, 1.0])


def jointed(n=200, seed=0, ball=False):
    """Poses of a and b meeting at (C_A, C_B); b turns about AXIS_B, or freely when ``ball``."""
    T_a = smooth_motion(n, [0.0, 0.0, 900.0], seed=seed)
    t = np.linspace(0, 1, n)
    rotvec = np.radians(70) * (1 - np.cos(2 * np.pi * t))[:, None] / 2 * AXIS_B
    if ball:
        rotvec = rotvec + np.radians(15) * np.c_[np.sin(3 * np.pi * t), np.sin(5 * t), 0 * t]
    R_ab = Rotation.from_rotvec(rotvec).as_matrix()
    T_ab = make_transform(R_ab, C_A - R_ab @ C_B)
    return T_a, T_a @ T_ab, R_ab


def test_score_recovers_a_ball_joint_centre_exactly():
    T_a, T_b, _ = jointed(ball=True)
    c_a, c_b, rms, _ = score_centre(T_a, T_b)
    np.testing.assert_allclose(c_a, C_A, atol=1e-6)
    np.testing.assert_allclose(c_b, C_B, atol=1e-6)
    assert rms < 1e-6


def test_sara_recovers_a_hinge_axis_and_the_centre_lies_on_it():
    T_a, T_b, R_ab = jointed()
    cal = calibrate_joint(T_a, T_b)
    axis_a = R_ab[0] @ AXIS_B           # the hinge axis is fixed in a as well
    sign = np.sign(cal.axis_b @ AXIS_B)
    np.testing.assert_allclose(sign * cal.axis_b, AXIS_B, atol=1e-6)
    np.testing.assert_allclose(sign * cal.axis_a, axis_a, atol=1e-6)
    assert cal.axis_rms_deg < 1e-4 and cal.centre_rms_mm < 1e-6
    # Along a pure hinge the data say nothing: the centre may slide along the axis (both copies
    # together) but must stay on it.
    for c, true, u in ((cal.centre_a, C_A, axis_a), (cal.centre_b, C_B, AXIS_B)):
        off = (c - true) - ((c - true) @ u) * u
        assert np.linalg.norm(off) < 1e-6
    s_a, s_b = (cal.centre_a - C_A) @ axis_a, (cal.centre_b - C_B) @ AXIS_B
    assert abs(s_a - s_b) < 1e-6
    # ... and the prior decides where: the point of the axis nearest the guess.
    prior = np.r_[C_A + 30 * axis_a + [5, 0, 0], C_B + 30 * AXIS_B]
    c_a, _, _, _ = score_centre(T_a, T_b, prior=prior)
    np.testing.assert_allclose((c_a - C_A) @ axis_a, (30 + 5 * axis_a[0] + 30) / 2, atol=1e-4)
    assert cal.along_axis_sd_mm > 10   # reported: the trial does not locate it


def test_a_hinge_centre_is_located_when_the_joint_also_rotates():
    T_a, T_b, _ = jointed(ball=True)
    cal = calibrate_joint(T_a, T_b)
    assert cal.along_axis_sd_mm < 1e-2
    assert cal.axis_rms_deg > 1.0   # a ball joint is no hinge: the residual says so


def test_noise_gives_a_residual_of_the_size_of_the_noise():
    rng = np.random.default_rng(3)
    T_a, T_b, _ = jointed(n=400, ball=True)
    T_b = T_b.copy()
    T_b[:, :3, 3] += rng.normal(scale=1.0, size=(400, 3))
    c_a, _, rms, cov = score_centre(T_a, T_b)
    # 3 x 400 equations, 6 unknowns: the gap's RMS is sqrt(3) sigma, the centre within ~4 SD.
    assert abs(rms - np.sqrt(3)) < 0.2
    assert np.all(np.abs(c_a - C_A) < 4 * np.sqrt(np.diag(cov)[:3]) + 1e-9)


def test_bad_input_is_refused_with_the_field_named():
    T_a, T_b, _ = jointed()
    with pytest.raises(SkelError, match="T_world_b.*same frames"):
        calibrate_joint(T_a, T_b[:-1])
    with pytest.raises(SkelError, match="T_world_a.*shape"):
        calibrate_joint(T_a[:, :3], T_b)
    with pytest.raises(SkelError, match="at least 3 frames"):
        sara_axis(T_a[:2], T_b[:2])
    still = np.repeat(T_a[:1], 50, axis=0)
    with pytest.raises(SkelError, match="needs at least 5 deg"):
        calibrate_joint(still, still)
    with pytest.raises(SkelError, match="prior_sd_mm"):
        score_centre(T_a, T_b, prior_sd_mm=0.0)
    with pytest.raises(SkelError, match="prior"):
        score_centre(T_a, T_b, prior=np.zeros(3))

"""Gap filling (rigid body, spline), the zero-lag Butterworth filter and `--reference auto`
(skel.mocap.gaps; `skel correct --fill-gaps --lowpass --reference auto`).

A rigid cluster moved smoothly gives exact answers: the rigid-body fill carries a lost marker with
the others, so it is exact to round-off. A spline through a sine has a known error bound. A
Butterworth filter has a known gain at its cut-off.
"""

from __future__ import annotations

import numpy as np
import pytest

from skel.cli import main
from skel.errors import SkelError
from skel.io import write_markers
from skel.io.poses import read_poses
from skel.mocap.gaps import MISSING, OBSERVED, RIGID, SPLINE, fill_gaps, lowpass, runs
from skel.pipeline.correct import correct
from skel.synth.clusters import smooth_motion
from skel.types import Markers

LOCAL = np.array([[60.0, 0, 0], [0, 50, 0], [0, 0, 40], [-30, -20, 25], [20, -40, -30]])


def rigid_trial(n=300, seed=0):
    T = smooth_motion(n, [0.0, 0.0, 900.0], seed=seed)
    return np.einsum("nij,mj->nmi", T[:, :3, :3], LOCAL) + T[:, None, :3, 3], T


def test_runs_finds_each_gap():
    assert runs(np.array([0, 1, 1, 0, 1, 0, 0, 1], bool)) == [(1, 3), (4, 5), (7, 8)]
    assert runs(np.zeros(4, bool)) == []


def test_rigid_fill_is_exact_inside_at_the_start_and_with_two_markers_lost():
    xyz, _ = rigid_trial()
    lost = xyz.copy()
    lost[100:140, 1] = np.nan          # inside: both sides
    lost[:25, 3] = np.nan              # at the start: the side after only
    lost[200:210, 0] = lost[205:215, 4] = np.nan   # overlapping gaps: 3 others still seen
    filled, flags = fill_gaps(lost, max_gap_frames=50)
    np.testing.assert_allclose(filled, xyz, atol=1e-9)
    assert (flags[100:140, 1] == RIGID).all() and (flags[:25, 3] == RIGID).all()
    assert (flags[np.isfinite(lost).all(axis=2)] == OBSERVED).all()


def test_a_gap_longer_than_asked_stays_missing():
    xyz, _ = rigid_trial()
    lost = xyz.copy()
    lost[50:120, 2] = np.nan
    filled, flags = fill_gaps(lost, max_gap_frames=69)
    assert np.isnan(filled[50:120, 2]).all() and (flags[50:120, 2] == MISSING).all()
    filled, flags = fill_gaps(lost, max_gap_frames=70)
    assert (flags[50:120, 2] == RIGID).all()


def test_spline_fill_where_no_three_others_are_seen_within_its_error_bound():
    n, amplitude, period = 400, 10.0, 100.0
    t = np.arange(n)
    track = amplitude * np.c_[np.sin(2 * np.pi * t / period), np.cos(2 * np.pi * t / period),
                              0 * t]
    xyz = track[:, None] + LOCAL[None, :3]      # three markers: no rigid fill is possible
    lost = xyz.copy()
    lost[200:210, 0] = np.nan
    filled, flags = fill_gaps(lost, max_gap_frames=20)
    assert (flags[200:210, 0] == SPLINE).all()
    # Cubic interpolation over a gap of L frames errs by at most L^4 / 384 max|f''''|
    # (the cubic Hermite bound); the spline's end slopes come from samples 1 frame apart, so
    # allow twice that.
    bound = 2 * 10 ** 4 / 384 * amplitude * (2 * np.pi / period) ** 4
    assert np.abs(filled[200:210, 0] - xyz[200:210, 0]).max() < bound
    # No samples on one side: nothing to interpolate, no extrapolation.
    lost[:5, 1] = np.nan
    filled, flags = fill_gaps(lost, max_gap_frames=20)
    assert (flags[:5, 1] == MISSING).all()


def test_lowpass_gain_is_minus_3_db_at_the_cut_off_and_passes_slow_motion():
    rate, cutoff = 100.0, 6.0
    t = np.arange(4000) / rate
    def gain(f):
        x = np.sin(2 * np.pi * f * t)
        xyz = np.stack([x, x, x], axis=1)[:, None]
        y, skipped = lowpass(xyz, rate_hz=rate, cutoff_hz=cutoff)
        assert skipped == 0
        middle = slice(1000, 3000)        # away from the ends' padding
        basis = np.stack([np.sin(2 * np.pi * f * t[middle]), np.cos(2 * np.pi * f * t[middle])],
                         axis=1)
        coef = np.linalg.lstsq(basis, y[middle, 0, 0], rcond=None)[0]
        return float(np.hypot(*coef))
    # Two passes of a digital second-order Butterworth whose pre-warped cut-off is
    # tan(pi fc / fs) / C, C^4 = sqrt(2) - 1, have the gain
    # 1 / (1 + C^4 (tan(pi f / fs) / tan(pi fc / fs))^4): 1/sqrt(2) at the cut-off.
    def expected(f):
        ratio = np.tan(np.pi * f / rate) / np.tan(np.pi * cutoff / rate)
        return 1 / (1 + (np.sqrt(2) - 1) * ratio ** 4)
    for f in (cutoff, cutoff / 5, 4 * cutoff):
        assert gain(f) == pytest.approx(expected(f), abs=1e-4), f
    assert gain(cutoff) == pytest.approx(1 / np.sqrt(2), abs=1e-4)


def test_lowpass_filters_runs_between_gaps_and_refuses_a_cut_off_above_nyquist():
    xyz, _ = rigid_trial(n=200)
    xyz[100:103, 0] = np.nan
    xyz[150:155, 1] = np.nan
    xyz[157:160, 1] = np.nan             # frames 155, 156: a run too short to filter
    out, skipped = lowpass(xyz, rate_hz=100.0, cutoff_hz=10.0)
    assert np.isnan(out[100:103, 0]).all() and np.isfinite(out[:100, 0]).all()
    assert skipped == 2
    np.testing.assert_array_equal(out[155:157, 1], xyz[155:157, 1])
    with pytest.raises(SkelError) as err:
        lowpass(xyz, rate_hz=100.0, cutoff_hz=55.0)
    assert err.value.field == "cutoff_hz"


def write_trial(path, xyz, rate=100.0):
    names = [f"M{i}" for i in range(xyz.shape[1])]
    write_markers(path, Markers(names, np.arange(len(xyz)) / rate, xyz))
    return names


def test_correct_with_filled_gaps_gives_the_complete_trials_poses_and_flags_them(tmp_path):
    xyz, _ = rigid_trial()
    lost = xyz.copy()
    lost[:12] = np.nan                   # no complete frame before 12
    lost[100:130, 2] = np.nan
    names = write_trial(tmp_path / "t.trc", lost)
    whole = correct(Markers(names, np.arange(300) / 100.0, xyz), {"thigh": names},
                    reference="12")
    result = correct(Markers(names, np.arange(300) / 100.0, lost), {"thigh": names},
                     reference="auto", fill_gap_s=0.5)
    assert result.reference == 12
    T, T_whole = result.poses["thigh"].matrix, whole.poses["thigh"].matrix
    np.testing.assert_allclose(T[12:], T_whole[12:], atol=1e-6)
    assert (result.filled["M2"][100:130] == RIGID).all()
    assert (result.filled["M0"][:12] == MISSING).all()      # no marker seen: nothing to fill
    out = tmp_path / "p.npz"
    assert main(["correct", str(tmp_path / "t.trc"), "--segment", "thigh=" + ",".join(names),
                 "--reference", "auto", "--fill-gaps", "0.5", "--lowpass", "10", "--out",
                 str(out), "--out", str(tmp_path / "p.csv")]) == 0
    for path in (out, tmp_path / "p.csv"):
        back = read_poses(path)
        assert list(back.filled) == names
        assert (back.filled["M2"][100:130] == RIGID).all()
    assert read_poses(out).reference == 12


def test_reference_auto_says_why_when_no_frame_is_complete(tmp_path, capsys):
    xyz, _ = rigid_trial(n=50)
    xyz[::2, 0] = np.nan
    xyz[1::2, 1] = np.nan
    names = write_trial(tmp_path / "t.trc", xyz)
    assert main(["correct", str(tmp_path / "t.trc"), "--segment", "thigh=" + ",".join(names),
                 "--reference", "auto", "--out", str(tmp_path / "p.npz")]) == 2
    err = capsys.readouterr().err
    assert "--reference" in err and "complete" in err
    # ... and with the gaps filled there is one.
    assert main(["correct", str(tmp_path / "t.trc"), "--segment", "thigh=" + ",".join(names),
                 "--reference", "auto", "--fill-gaps", "0.05", "--out",
                 str(tmp_path / "p.npz")]) == 0
    assert "reference: frame 0" in capsys.readouterr().out
    assert main(["correct", str(tmp_path / "t.trc"), "--segment", "thigh=" + ",".join(names),
                 "--lowpass", "80", "--out", str(tmp_path / "q.npz")]) == 2
    assert "--lowpass" in capsys.readouterr().err

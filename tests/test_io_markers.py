"""Marker files: C3D (through ezc3d) and OpenSim TRC, round trips, real files and bad input."""

from __future__ import annotations

import csv
import warnings

import numpy as np
import pytest

from skel.errors import SkelError
from skel.io import read, read_markers, write_markers
from skel.types import Markers

ezc3d = pytest.importorskip("ezc3d")

C3D_FILES = ["kinematics_basket_sprint.c3d", "kinematics_racing_probing_medial_epicondyle_R.c3d",
             "kinematics_racing_propulsion.c3d", "kinematics_racing_static.c3d",
             "pyomeca_markers_analogs.c3d"]
UNITS = {"mm": 1.0, "m": 1000.0, "cm": 10.0}


def gait_markers(n=120, m=6, rate=100.0, t0=0.0, seed=0) -> Markers:
    """Smooth trajectories around a metre from the origin, with gaps (NaN) in two markers."""
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / rate
    centre = rng.uniform(-1000, 1000, (m, 3))
    xyz = centre + 50 * np.sin(2 * np.pi * t[:, None, None] + rng.uniform(0, 6, (m, 3)))
    xyz[10:25, 1] = np.nan
    xyz[-5:, m - 1] = np.nan
    return Markers(tuple(f"M{k}_{'LR'[k % 2]}" for k in range(m)), t, xyz)


def float32_tolerance(xyz: np.ndarray) -> float:
    """C3D stores float32: rounding moves a value by at most half an ulp, |x| * 2**-24."""
    return float(np.nanmax(np.abs(xyz))) * 2.0**-24 * 1.01


def write_raw_c3d(path, xyz_m, labels, *, units="mm", rate=100.0, residuals=None):
    """A C3D written by ezc3d directly: ``xyz_m`` (N, M, 3) in ``units``."""
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c3d["parameters"]["POINT"]["UNITS"]["value"] = [units]
    points = np.ones((4,) + xyz_m.shape[1::-1])
    points[:3] = xyz_m.transpose(2, 1, 0)
    c3d["data"]["points"] = points
    if residuals is not None:
        c3d["data"]["meta_points"] = {"residuals": residuals.T[None]}
    c3d.write(str(path))


# -- round trips ---------------------------------------------------------------------------------

def test_c3d_round_trip_keeps_names_times_positions_and_gaps(tmp_path):
    markers = gait_markers()
    write_markers(tmp_path / "trial.c3d", markers)
    back = read_markers(tmp_path / "trial.c3d")
    assert back.names == markers.names
    np.testing.assert_allclose(back.time, markers.time, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.isnan(back.xyz), np.isnan(markers.xyz))
    np.testing.assert_allclose(back.xyz, markers.xyz, rtol=0, atol=float32_tolerance(markers.xyz))


def test_c3d_round_trip_keeps_a_late_first_frame(tmp_path):
    markers = gait_markers(n=30, rate=120.0, t0=2.5)   # starts at frame 300
    write_markers(tmp_path / "late.c3d", markers)
    back = read_markers(tmp_path / "late.c3d")
    np.testing.assert_allclose(back.time, markers.time, rtol=1e-6)
    assert ezc3d.c3d(str(tmp_path / "late.c3d"))["header"]["points"]["first_frame"] == 300


def test_c3d_with_more_than_255_markers_uses_labels2(tmp_path):
    markers = gait_markers(n=5, m=300)
    write_markers(tmp_path / "many.c3d", markers)
    assert "LABELS2" in ezc3d.c3d(str(tmp_path / "many.c3d"))["parameters"]["POINT"]
    back = read_markers(tmp_path / "many.c3d")
    assert back.names == markers.names
    np.testing.assert_allclose(back.xyz, markers.xyz, atol=float32_tolerance(markers.xyz))


def test_trc_round_trip_keeps_ten_significant_digits_and_gaps(tmp_path):
    markers = gait_markers()
    write_markers(tmp_path / "trial.trc", markers)
    back = read_markers(tmp_path / "trial.trc")
    assert back.names == markers.names
    np.testing.assert_allclose(back.time, markers.time, rtol=1e-9)
    np.testing.assert_array_equal(np.isnan(back.xyz), np.isnan(markers.xyz))
    np.testing.assert_allclose(back.xyz, markers.xyz, rtol=1e-9)


def test_trc_written_is_tab_separated_opensim_layout(tmp_path):
    markers = gait_markers(n=3, m=2)
    write_markers(tmp_path / "t.trc", markers)
    lines = (tmp_path / "t.trc").read_text().split("\n")
    assert lines[0].split("\t")[:3] == ["PathFileType", "4", "(X/Y/Z)"]
    assert lines[1].split("\t") == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units",
                                    "OrigDataRate", "OrigDataStartFrame", "OrigNumFrames"]
    assert lines[2].split("\t") == ["100", "100", "3", "2", "mm", "100", "1", "3"]
    assert lines[3].split("\t") == ["Frame#", "Time", "M0_L", "", "", "M1_R", "", ""]
    assert lines[4].split("\t") == ["", "", "X1", "Y1", "Z1", "X2", "Y2", "Z2"]
    assert lines[5] == ""
    assert lines[6].split("\t")[:2] == ["1", "0"]


def test_large_trajectories_round_trip_through_c3d_and_trc(tmp_path):
    # C3D frame counters are 16-bit: 65535 frames is the most ezc3d writes.
    rng = np.random.default_rng(3)
    n, m = 65535, 40
    xyz = rng.uniform(-2000, 2000, (n, m, 3))
    xyz[rng.random((n, m)) < 0.02] = np.nan
    markers = Markers(tuple(f"m{k}" for k in range(m)), np.arange(n) / 200.0, xyz)
    for name, atol in (("big.c3d", float32_tolerance(xyz)), ("big.trc", 2000 * 1e-9)):
        write_markers(tmp_path / name, markers)
        back = read_markers(tmp_path / name)
        np.testing.assert_array_equal(np.isnan(back.xyz), np.isnan(xyz))
        np.testing.assert_allclose(back.xyz, xyz, rtol=0, atol=atol)


# -- units and C3D conventions -------------------------------------------------------------------

@pytest.mark.parametrize("unit", ["m", "cm"])
def test_c3d_in_other_units_reads_back_in_mm(tmp_path, unit):
    xyz_mm = gait_markers(n=10, m=3).xyz
    xyz_mm = np.nan_to_num(xyz_mm)
    write_raw_c3d(tmp_path / "u.c3d", xyz_mm / UNITS[unit], ["a", "b", "c"], units=unit)
    back = read_markers(tmp_path / "u.c3d")
    np.testing.assert_allclose(back.xyz, xyz_mm, rtol=2.0**-23)


def test_trc_in_metres_reads_back_in_mm(tmp_path):
    markers = gait_markers(n=4, m=2)
    write_markers(tmp_path / "t.trc", markers)
    text = (tmp_path / "t.trc").read_text().split("\n")
    text[2] = text[2].replace("\tmm\t", "\tm\t")
    rows = [r.split("\t") for r in text[6:] if r]
    scaled = ["\t".join(r[:2] + [f"{float(v) / 1000!r}" if v else "" for v in r[2:]])
              for r in rows]
    (tmp_path / "m.trc").write_text("\n".join(text[:6] + scaled) + "\n")
    np.testing.assert_allclose(read_markers(tmp_path / "m.trc").xyz, markers.xyz, rtol=1e-9)


def test_c3d_points_with_negative_residual_read_as_nan(tmp_path):
    xyz = np.arange(2 * 3 * 3, dtype=float).reshape(2, 3, 3) + 1
    residuals = np.zeros((2, 3))
    residuals[1, 2] = -1  # invalid, though its coordinates are finite
    write_raw_c3d(tmp_path / "r.c3d", xyz, ["a", "b", "c"], residuals=residuals)
    back = read_markers(tmp_path / "r.c3d")
    assert np.isnan(back.xyz[1, 2]).all()
    assert np.isfinite(back.xyz[~np.isnan(back.xyz[..., 0])]).all()
    assert np.isnan(back.xyz).sum() == 3


def _patched_labels(tmp_path, labels, patch):
    """A C3D whose label bytes are edited after writing (ezc3d refuses duplicates itself)."""
    path = tmp_path / "labels.c3d"
    write_raw_c3d(path, np.ones((2, len(labels), 3)), labels)
    raw = path.read_bytes()
    for old, new in patch:
        assert raw.count(old) == 1
        raw = raw.replace(old, new)
    path.write_bytes(raw)
    return path


def test_c3d_empty_labels_are_named_by_index(tmp_path):
    path = _patched_labels(tmp_path, ["KNEE", "XXXX", "HIP"], [(b"XXXX", b"    ")])
    assert read_markers(path).names == ("KNEE", "unnamed_1", "HIP")


def test_c3d_duplicate_labels_are_an_error_naming_them(tmp_path):
    path = _patched_labels(tmp_path, ["KNEE", "KNEX", "HIP"], [(b"KNEX", b"KNEE")])
    with pytest.raises(SkelError, match="KNEE") as info:
        read_markers(path)
    assert "labels.c3d" in str(info.value) and "duplicate" in str(info.value)


def test_c3d_writer_refuses_times_it_cannot_store(tmp_path):
    uneven = Markers(("a",), [0.0, 0.01, 0.03], np.zeros((3, 1, 3)))
    with pytest.raises(SkelError, match="not uniform"):
        write_markers(tmp_path / "u.c3d", uneven)
    too_long = Markers(("a",), np.arange(65536) / 100, np.zeros((65536, 1, 3)))
    with pytest.raises(SkelError, match="65535"):
        write_markers(tmp_path / "l.c3d", too_long)
    assert not list(tmp_path.iterdir())


def test_c3d_beyond_65535_frames_is_an_error_not_silently_cut(tmp_path):
    # ezc3d writes all 70000 frames but saturates the frame counters at 65535; reading back
    # through ezc3d would return the first 65535 frames without a word.
    write_raw_c3d(tmp_path / "long.c3d", np.ones((70000, 2, 3)), ["a", "b"])
    assert ezc3d.c3d(str(tmp_path / "long.c3d"))["data"]["points"].shape[2] == 65535
    with pytest.raises(SkelError, match="65535") as info:
        read_markers(tmp_path / "long.c3d")
    assert "long.c3d" in str(info.value)


# -- the real files ------------------------------------------------------------------------------

@pytest.mark.data
@pytest.mark.parametrize("name", C3D_FILES)
def test_real_c3d_reads_as_ezc3d_sees_it(data_dir, name):
    path = data_dir / "c3d" / name
    markers = read_markers(path)
    raw = ezc3d.c3d(str(path))
    point = raw["parameters"]["POINT"]
    header = raw["header"]["points"]
    assert len(markers.names) == point["USED"]["value"][0] == header["size"]
    assert markers.n_frames == header["last_frame"] - header["first_frame"] + 1
    assert markers.rate == pytest.approx(point["RATE"]["value"][0], rel=1e-9)
    assert markers.names == tuple(point["LABELS"]["value"])
    scale = UNITS[point["UNITS"]["value"][0]]
    expected = raw["data"]["points"][:3].transpose(2, 1, 0) * scale
    np.testing.assert_allclose(markers.xyz, expected, rtol=1e-12)  # NaN where ezc3d says NaN


@pytest.mark.data
def test_real_trc_reads_despite_its_header_quirks(data_dir):
    # pyomeca's markers.trc: comma separated, trailing commas, a blank line, and a NumFrames (652)
    # that no longer matches the 93 rows the file was cut to.
    path = data_dir / "c3d" / "pyomeca_markers.trc"
    with pytest.warns(UserWarning, match="NumFrames is 652"):
        markers = read_markers(path)
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    names = [c for c in rows[3][2:] if c]
    data = [r for r in rows[5:] if any(r)]
    assert markers.names == tuple(names) and len(names) == int(rows[2][3]) == 51
    assert markers.n_frames == len(data) == 93
    np.testing.assert_allclose(markers.time, [float(r[1]) for r in data])
    np.testing.assert_allclose(markers.xyz[0, 0], [float(v) for v in data[0][2:5]])
    np.testing.assert_allclose(markers.xyz[-1, -1], [float(v) for v in data[-1][-3:]])
    assert markers.rate == pytest.approx(100.0)


@pytest.mark.data
def test_rigid_box_keeps_its_inter_marker_distances(data_dir):
    """The 8 ``boite:*`` markers sit on one rigid box: every pairwise distance is constant up to
    optoelectronic noise. Measured here: per-pair SD over the 580 frames has median 0.13 mm and
    maximum 0.41 mm (distances 35 to 502 mm); 0.5 mm bounds it. The skin markers of the arm, on
    the same trial, vary several times more (median SD ~2.8 mm): the bound discriminates."""
    markers = read_markers(data_dir / "c3d" / "pyomeca_markers_analogs.c3d")

    def pair_sd(names):
        xyz = markers.select(names).xyz
        d = np.linalg.norm(xyz[:, :, None] - xyz[:, None], axis=-1)
        i, j = np.triu_indices(len(names), 1)
        return np.nanstd(d[:, i, j], axis=0)

    box = [n for n in markers.names if n.startswith("boite:")]
    assert len(box) == 8
    box_sd = pair_sd(box)
    assert box_sd.max() < 0.5
    arm = [f"Daphnee:{n}" for n in ("DELT", "ARMl", "ARMm", "ARMp_up", "ARMp_do")]
    assert np.median(pair_sd(arm)) > 5 * np.median(box_sd)


# -- bad input -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def real_c3d_bytes(data_dir):
    return (data_dir / "c3d" / "pyomeca_markers_analogs.c3d").read_bytes()


@pytest.mark.data
@pytest.mark.parametrize("cut", ["first_1000_bytes", "half"])
def test_truncated_c3d_is_an_error_naming_the_file(tmp_path, real_c3d_bytes, cut):
    size = 1000 if cut == "first_1000_bytes" else len(real_c3d_bytes) // 2
    path = tmp_path / f"cut_{cut}.c3d"
    path.write_bytes(real_c3d_bytes[:size])
    with pytest.raises(SkelError, match="truncated") as info:
        read_markers(path)
    assert path.name in str(info.value)


@pytest.mark.data
def test_c3d_with_a_broken_parameter_record_is_an_error_not_a_crash(tmp_path, data_dir):
    # Found by fuzzing: one flipped byte (the group id of MANUFACTURER:SOFTWARE, 2 -> -52) turns
    # a text parameter into a "group" whose description length reads as -1; ezc3d segfaults.
    raw = bytearray((data_dir / "c3d" / "kinematics_basket_sprint.c3d").read_bytes())
    record = raw.index(b"SOFTWARE") - 2
    assert raw[record] == len("SOFTWARE") and raw[record + 1] > 0
    raw[record + 1] = 0xCC
    path = tmp_path / "broken.c3d"
    path.write_bytes(bytes(raw))
    with pytest.raises(SkelError, match="parameter section") as info:
        read_markers(path)
    assert "broken.c3d" in str(info.value)


@pytest.mark.parametrize("suffix", [".c3d", ".trc"])
@pytest.mark.parametrize("content", ["missing", "empty", "random"])
def test_bad_marker_files_are_errors_naming_the_file(tmp_path, suffix, content):
    path = tmp_path / f"bad_{content}{suffix}"
    if content == "empty":
        path.write_bytes(b"")
    elif content == "random":
        path.write_bytes(np.random.default_rng(7).integers(0, 256, 20000, np.uint8).tobytes())
    with pytest.raises(SkelError) as info:
        read(path)
    assert path.name in str(info.value)


def test_trc_with_windows_line_endings_and_trailing_tabs_reads(tmp_path):
    markers = gait_markers(n=5, m=3)
    write_markers(tmp_path / "t.trc", markers)
    lines = (tmp_path / "t.trc").read_text().split("\n")
    (tmp_path / "w.trc").write_bytes("\r\n".join(l + "\t" if l else l for l in lines).encode())
    back = read_markers(tmp_path / "w.trc")
    assert back.names == markers.names
    np.testing.assert_allclose(back.xyz, markers.xyz, rtol=1e-9)


def test_trc_whose_marker_count_disagrees_with_its_names_is_an_error(tmp_path):
    write_markers(tmp_path / "t.trc", gait_markers(n=3, m=2))
    lines = (tmp_path / "t.trc").read_text().split("\n")
    lines[2] = lines[2].replace("\t2\tmm", "\t3\tmm")
    (tmp_path / "t.trc").write_text("\n".join(lines))
    with pytest.raises(SkelError, match="NumMarkers") as info:
        read_markers(tmp_path / "t.trc")
    assert "t.trc" in str(info.value)


def test_trc_with_text_in_a_data_cell_is_an_error(tmp_path):
    write_markers(tmp_path / "t.trc", gait_markers(n=3, m=2))
    text = (tmp_path / "t.trc").read_text().split("\n")
    text[7] = text[7].replace(text[7].split("\t")[3], "oops", 1)
    (tmp_path / "t.trc").write_text("\n".join(text))
    with pytest.raises(SkelError, match="not numeric"):
        read_markers(tmp_path / "t.trc")


def test_trc_rows_that_drop_trailing_missing_markers_are_padded(tmp_path):
    markers = gait_markers(n=4, m=2)
    write_markers(tmp_path / "t.trc", markers)
    lines = (tmp_path / "t.trc").read_text().split("\n")
    lines[7] = "\t".join(lines[7].split("\t")[:5])  # second marker left out of frame 2
    (tmp_path / "t.trc").write_text("\n".join(lines))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = read_markers(tmp_path / "t.trc")
    assert np.isnan(back.xyz[1, 1]).all()
    np.testing.assert_allclose(back.xyz[1, 0], markers.xyz[1, 0], rtol=1e-9)

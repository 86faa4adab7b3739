"""The `skel` command: `skel info` on real files, exit codes and one-line errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from skel.cli import main

C3D_FILES = ["pyomeca_markers_analogs.c3d", "kinematics_basket_sprint.c3d",
             "kinematics_racing_static.c3d", "kinematics_racing_propulsion.c3d",
             "kinematics_racing_probing_medial_epicondyle_R.c3d"]


def run_info(capsys, *args):
    code = main(["info", "--json", *map(str, args)])
    record = json.loads(capsys.readouterr().out)
    assert record["command"] == "info" and record["ok"] == (code == 0)
    return code, (record["files"][0] if len(record.get("files", [])) == 1 else record)


@pytest.mark.parametrize("name", C3D_FILES)
def test_info_on_c3d_matches_the_file_header(capsys, data_dir, name):
    import ezc3d

    path = data_dir / "c3d" / name
    c3d = ezc3d.c3d(str(path))
    points = c3d["data"]["points"][:3]
    code, info = run_info(capsys, path)
    assert code == 0 and info["kind"] == "markers"
    assert info["frames"] == points.shape[2]
    assert info["rate_hz"] == pytest.approx(c3d["parameters"]["POINT"]["RATE"]["value"][0],
                                            rel=1e-6)
    names = [r["name"] for r in info["markers"]]
    assert names == [s.strip() for s in c3d["parameters"]["POINT"]["LABELS"]["value"]]
    seen = ~np.isnan(points).any(axis=0)  # (markers, frames)
    assert [r["frames_seen"] for r in info["markers"]] == seen.sum(axis=1).tolist()
    assert info["units"] == "mm"


def test_info_counts_gaps_of_a_marker(capsys, tmp_path):
    from skel.io import write_markers
    from skel.types import Markers

    xyz = np.ones((10, 2, 3))
    xyz[2:4, 0] = np.nan
    xyz[7, 0] = np.nan
    write_markers(tmp_path / "gaps.trc", Markers(["a", "b"], np.arange(10) / 50.0, xyz))
    code, info = run_info(capsys, tmp_path / "gaps.trc")
    a, b = info["markers"]
    assert (a["frames_seen"], a["gaps"], a["longest_gap_frames"]) == (7, 2, 2)
    assert (b["frames_seen"], b["gaps"]) == (10, 0)
    assert info["rate_hz"] == pytest.approx(50.0)


def test_info_on_the_dicom_folder(capsys, data_dir):
    code, info = run_info(capsys, data_dir / "knee_mri_dess" / "dicom_echo1")
    assert code == 0 and info["kind"] == "volume"
    assert sorted(info["shape"]) == [80, 512, 512]
    assert sorted(info["spacing_mm"]) == pytest.approx([0.3125, 0.3125, 1.5], abs=1e-4)
    # Sagittal slices, ImageOrientationPatient [0,1,0, 0,0,-1] (LPS): i runs along +y (posterior),
    # j along -z (inferior); slices are stacked along the normal row x col = -x (LPS), the right.
    assert info["orientation"] == "PIR"
    assert info["value_range"][0] >= 0 and info["value_range"][1] == pytest.approx(15470)


def test_info_on_a_mesh(capsys, tmp_path):
    from skel.io import write_mesh
    from skel.types import Mesh

    vertices = np.array([[0, 0, 0], [10, 0, 0], [0, 20, 0], [0, 0, 30.0]])
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    write_mesh(tmp_path / "tet.ply", Mesh(vertices, faces, name="tet"))
    code, info = run_info(capsys, tmp_path / "tet.ply")
    assert (info["vertices"], info["faces"]) == (4, 4)
    assert info["bounds_mm"] == [[0, 0, 0], [10, 20, 30]]


def test_bad_input_exits_2_with_one_line_naming_the_file(tmp_path):
    bad = tmp_path / "broken.c3d"
    bad.write_bytes(b"\x00" * 100)
    result = subprocess.run([sys.executable, "-m", "skel.cli", "info", str(bad)],
                            capture_output=True, text=True)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "broken.c3d" in lines[0] and lines[0].startswith("skel: error:")
    assert "Traceback" not in result.stderr


def test_debug_shows_the_traceback(tmp_path):
    result = subprocess.run([sys.executable, "-m", "skel.cli", "--debug", "info",
                             str(tmp_path / "missing.trc")], capture_output=True, text=True)
    assert result.returncode != 0 and "Traceback" in result.stderr


@pytest.mark.parametrize("args", [["--help"], ["info", "--help"]])
def test_help_everywhere(args, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code == 0
    assert "usage: skel" in capsys.readouterr().out


def test_console_script_is_installed():
    skel = subprocess.run([str(sys.executable).replace("python", "skel"), "--version"],
                          capture_output=True, text=True)
    assert skel.returncode == 0 and skel.stdout.startswith("skel 0.")

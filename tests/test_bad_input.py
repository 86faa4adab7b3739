"""The bad-input corpus (bad_inputs) through the `skel` command line.

Every case must end with exit status 2 and one line on stderr, ``skel: error: ...``, naming the
file or argument and saying what was expected; no traceback (unless --debug), and nothing new
left in the folder (no half-written output, no temporary file).
"""

from __future__ import annotations

import numpy as np
import pytest

from skel.cli import main
from skel.errors import SkelError
from bad_inputs import CASES


def _files(folder):
    return {p.relative_to(folder): p.stat().st_size for p in folder.rglob("*")}


def test_the_corpus_has_at_least_30_cases():
    assert len(CASES) >= 30


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_is_one_line_exit_2_naming_the_source(name, tmp_path, capsys):
    case = CASES[name](tmp_path)
    before = _files(tmp_path)
    assert main(case.argv) == 2
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if not line.startswith("skel: warning:")]
    assert len(lines) == 1, err
    message = lines[0]
    assert message.startswith("skel: error: "), message
    assert "Traceback" not in err
    assert case.names.lower() in message.lower(), message
    assert case.expect.lower() in message.lower(), message
    assert _files(tmp_path) == before, "the command left files behind"


def test_debug_shows_the_traceback(tmp_path):
    case = CASES["c3d_random_bytes"](tmp_path)
    with pytest.raises(SkelError, match="not a C3D file"):
        main(["--debug", *case.argv])


def test_an_existing_output_is_kept_byte_for_byte(tmp_path, capsys):
    case = CASES["output_exists"](tmp_path)
    assert main(case.argv) == 2
    assert (tmp_path / "poses.npz").read_bytes() == b"earlier results"


def test_a_header_larger_than_memory_is_refused_before_reading(tmp_path, monkeypatch):
    """The memory check: a consistent file whose voxels would not fit this machine."""
    from skel.io import nifti, read_volume, write_volume
    from skel.types import Volume

    path = tmp_path / "big.nii"
    write_volume(path, Volume(np.zeros((16, 16, 16), np.float32), np.eye(4)))
    monkeypatch.setattr(nifti, "_physical_memory", lambda: 1000)
    with pytest.raises(SkelError, match=r"big\.nii.*more than this machine's memory"):
        read_volume(path)


def test_seeds_outside_the_volume_are_an_error_naming_them():
    from skel.mri.segment import grow_region
    from skel.types import Volume

    volume = Volume(np.random.default_rng(0).normal(size=(10, 10, 10)), np.eye(4))
    with pytest.raises(SkelError, match="seed"):
        grow_region(volume, np.array([[50.0, 5.0, 5.0]]))


def test_gaps_and_a_coplanar_cluster_are_not_errors(tmp_path, capsys):
    """What is not bad input must still work: NaN gaps in some frames, markers in one plane."""
    from skel.io import write_markers
    from skel.types import Markers

    rng = np.random.default_rng(4)
    local = np.c_[rng.normal(0, 40, (5, 2)), np.zeros(5)]          # coplanar cluster
    t = np.arange(60) / 100.0
    xyz = local[None] + np.stack([100 * t, 0 * t, 900 + 0 * t], axis=1)[:, None]
    xyz[10:20, 0] = np.nan                                            # a gap in one marker
    trial = tmp_path / "coplanar.trc"
    write_markers(trial, Markers(list("ABCDE"), t, xyz))
    out = tmp_path / "poses.npz"
    assert main(["correct", str(trial), "--segment", "plate=A,B,C,D,E", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as arrays:
        poses = arrays["T_world_plate"]
    # a pure translation: the bone's rotation never changes, its origin follows the motion
    assert np.allclose(poses[:, :3, :3], poses[0, :3, :3], atol=1e-9)
    assert np.allclose(poses[:, :3, 3] - poses[0, :3, 3], np.stack([100 * t, 0 * t, 0 * t], 1),
                       atol=1e-9)

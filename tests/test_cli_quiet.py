"""`--quiet` and `--json` on every command, and progress that stays quiet when stderr is not a
terminal."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from test_mocap_gaps import rigid_trial, write_trial

from skel.cli import build_parser, main


def test_every_command_takes_quiet():
    commands = build_parser()._subparsers._group_actions[0].choices
    assert {"correct", "mri", "nrsfm", "chain", "info", "learn-artefact"} <= set(commands)
    for name, sub in commands.items():
        assert any("--quiet" in a.option_strings for a in sub._actions), name


def test_quiet_prints_nothing_but_errors(tmp_path, capsys):
    xyz, _ = rigid_trial(n=60)
    xyz[:5] = np.nan                         # a warning: frames without a pose
    names = write_trial(tmp_path / "t.trc", xyz)
    args = ["correct", str(tmp_path / "t.trc"), "--segment", "thigh=" + ",".join(names),
            "--reference", "auto"]
    with pytest.warns(UserWarning, match="too few markers"):
        assert main([*args, "--out", str(tmp_path / "a.npz")]) == 0
    assert "wrote" in capsys.readouterr().out
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main([*args, "--out", str(tmp_path / "b.npz"), "--quiet"]) == 0
    quiet = capsys.readouterr()
    assert quiet.out == "" and quiet.err == "" and not caught
    assert (tmp_path / "b.npz").is_file()
    assert main([*args, "--out", str(tmp_path / "b.npz"), "--quiet"]) == 2   # exists
    assert "exists" in capsys.readouterr().err


def test_progress_is_silent_when_stderr_is_not_a_terminal(tmp_path, capsys):
    from skel.cli import _Bar

    with _Bar(lambda what: f"step {what}") as bar:
        for done in range(4):
            bar("a", done, 3)
    assert capsys.readouterr().err == ""      # pytest's capture is not a terminal


def test_every_command_takes_json():
    commands = build_parser()._subparsers._group_actions[0].choices
    assert "batch" in commands
    for name, sub in commands.items():
        assert any("--json" in a.option_strings for a in sub._actions), name


def test_json_is_the_only_thing_on_stdout_and_says_what_was_made(tmp_path, capsys):
    xyz, _ = rigid_trial(n=60)
    xyz[:5] = np.nan                         # a warning: frames without a pose
    xyz[20:24, 1] = np.nan                   # a gap to fill
    names = write_trial(tmp_path / "t.trc", xyz)
    out = tmp_path / "a.npz"
    code = main(["correct", str(tmp_path / "t.trc"), "--segment", "thigh=" + ",".join(names),
                 "--reference", "auto", "--fill-gaps", "0.1", "--out", str(out), "--json"])
    assert code == 0
    printed = capsys.readouterr()
    record = json.loads(printed.out)          # nothing but the JSON object
    assert record["command"] == "correct" and record["ok"] and record["exit_code"] == 0
    assert record["outputs"] == [str(out)] and record["frames"] == 60
    assert record["reference_frame"] == 5 and record["filled_rigid"] == 4
    assert record["frames_without_pose"] == {"thigh": 5}
    assert any("too few markers" in w for w in record["warnings"])
    assert "too few markers" in printed.err   # and still on stderr for a person watching


def test_json_of_bad_input_names_the_file_and_field(tmp_path, capsys):
    (tmp_path / "t.trc").write_text("not a trc\n")
    code = main(["correct", str(tmp_path / "t.trc"), "--segment", "thigh=A,B,C",
                 "--reference", "x", "--out", str(tmp_path / "a.npz"), "--json"])
    assert code == 2
    record = json.loads(capsys.readouterr().out)
    assert record["ok"] is False and record["exit_code"] == 2
    assert record["source"] == str(tmp_path / "t.trc") and record["error"].startswith(
        str(tmp_path / "t.trc"))
    code = main(["nrsfm", str(tmp_path / "none.npz"), "--max-basis", "0",
                 "--out", str(tmp_path / "s.npz"), "--json"])
    record = json.loads(capsys.readouterr().out)
    assert code == 2 and record["field"] == "--max-basis"    # the option, not core's name

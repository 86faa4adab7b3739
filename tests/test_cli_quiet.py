"""`--quiet` on every command, and progress that stays quiet when stderr is not a terminal."""

from __future__ import annotations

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

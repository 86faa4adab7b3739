"""Writes go to a temporary file beside the target and are renamed: nothing is half-written."""

import pytest

from skel.errors import SkelError
from skel.io.atomic import atomic_path


def test_success_renames_into_place_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.trc"
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".trc" and tmp != target
        tmp.write_text("new")
    assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["out.trc"]


def test_existing_file_is_refused_unless_overwrite(tmp_path):
    target = tmp_path / "out.trc"
    target.write_text("old")
    with pytest.raises(SkelError, match="out.trc: exists already"):
        with atomic_path(target) as tmp:
            tmp.write_text("new")
    assert target.read_text() == "old"
    with atomic_path(target, overwrite=True) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_failure_midway_keeps_the_old_file_and_removes_the_partial(tmp_path, error):
    target = tmp_path / "out.c3d"
    target.write_text("old")
    with pytest.raises(error):
        with atomic_path(target, overwrite=True) as tmp:
            tmp.write_text("half")
            raise error()
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.c3d"]


def test_missing_folder_is_an_error_naming_the_file(tmp_path):
    with pytest.raises(SkelError, match="does not exist"):
        with atomic_path(tmp_path / "nowhere" / "x.npz"):
            pass


def test_output_gets_the_permissions_of_a_new_file(tmp_path):
    import os

    umask = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "x.trc") as tmp:
            tmp.write_text("x")
    finally:
        os.umask(umask)
    assert (tmp_path / "x.trc").stat().st_mode & 0o777 == 0o644


# -- a writer killed midway -----------------------------------------------------------------------

def _big_trial(path, frames=60_000):
    import numpy as np

    from skel.io import write_markers
    from skel.types import Markers

    rng = np.random.default_rng(0)
    local = rng.normal(0.0, 40.0, (3, 3))
    t = np.arange(frames) / 100.0
    xyz = local[None] + np.stack([np.sin(t), np.cos(t), 0 * t], axis=1)[:, None] * 100.0
    write_markers(path, Markers(["A", "B", "C"], t, xyz))


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM", "SIGKILL"])
def test_a_run_killed_while_writing_leaves_the_old_output(tmp_path, signame):
    """`skel correct` is stopped while its CSV is being written: the old CSV is untouched, and
    (unless SIGKILL, which no process can catch) the temporary file is gone."""
    import signal
    import subprocess
    import sys
    import time

    trial, out = tmp_path / "trial.c3d", tmp_path / "poses.csv"
    _big_trial(trial)
    out.write_text("old results\n")
    # eight segments on the same markers: a CSV of some 3 million numbers takes seconds to
    # write, so the signal lands inside the write even on a loaded machine
    segments = [arg for i in range(8) for arg in ("--segment", f"s{i}=A,B,C")]
    # A shell that starts this run in the background without job control gives it SIGINT
    # ignored, and Python keeps an ignored SIGINT: give the child the default disposition.
    proc = subprocess.Popen([sys.executable, "-m", "skel.cli", "correct", str(trial),
                             *segments, "--out", str(out), "--overwrite"],
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".poses.*.tmp.csv")):
        assert proc.poll() is None, f"the run ended before writing: {proc.stderr.read()}"
        assert time.monotonic() < deadline, "the write never started"
        time.sleep(0.005)
    proc.send_signal(getattr(signal, signame))
    code = proc.wait(timeout=60)
    assert code != 0
    assert out.read_text() == "old results\n"
    if signame != "SIGKILL":
        assert code == {"SIGINT": 130, "SIGTERM": 143}[signame]
        assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.csv", "trial.c3d"]

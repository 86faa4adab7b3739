"""`skel batch`: many trials from a folder or a manifest, as a user runs them from the command
line; results identical to each trial run alone, resuming without redoing finished work, a local
pool and a Dask LocalCluster started here."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
from test_mocap_gaps import rigid_trial, write_trial

from skel.cli import main
from skel.synth.samples import KNEE_SAMPLE_SEGMENTS, write_knee_sample

def _trials(folder, n=3):
    """A lab's folder: n trials of two subjects, one with a gap to fill."""
    names = None
    for i in range(n):
        xyz, _ = rigid_trial(n=120, seed=i)
        xyz = xyz + np.random.default_rng(i).normal(0.0, 0.3, xyz.shape)   # not quite rigid
        if i == 1:
            xyz[40:55, 2] = np.nan
        subject = folder / f"S0{i % 2 + 1}"
        subject.mkdir(parents=True, exist_ok=True)
        names = write_trial(subject / f"walk_{i}.trc", xyz)
    return ["--segment", "thigh=" + ",".join(names[:4]),
            "--segment", "shank=" + ",".join(names[2:])]


def _arrays(path):
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _rows(out):
    with open(out / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_a_folder_on_the_local_pool_gives_each_trials_own_results(tmp_path, capsys):
    segments = _trials(tmp_path / "trials")
    options = [*segments, "--method", "pct", "--fill-gaps", "0.2"]
    out = tmp_path / "results"
    assert main(["batch", str(tmp_path / "trials"), "--out", str(out), "--outputs", "npz,csv",
                 "--workers", "2", *options]) == 0
    assert "3 jobs" in capsys.readouterr().out
    for trial in sorted((tmp_path / "trials").rglob("*.trc")):
        alone = tmp_path / "alone" / f"{trial.stem}.npz"
        alone.parent.mkdir(exist_ok=True)
        assert main(["correct", str(trial), *options, "--out", str(alone)]) == 0
        batch = out / trial.parent.name / f"{trial.stem}.npz"
        got, want = _arrays(batch), _arrays(alone)
        assert got.keys() == want.keys()
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        assert (out / trial.parent.name / f"{trial.stem}.csv").is_file()
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["done"] * 3
    assert {r["subject"] for r in rows} == {"S01", "S02"}
    assert "filled" in rows[1]["message"]        # the trial with the gap says what was filled


def test_resumes_without_redoing_finished_jobs(tmp_path, capsys):
    segments = _trials(tmp_path / "trials")
    out = tmp_path / "results"
    argv = ["batch", str(tmp_path / "trials"), "--out", str(out), "--workers", "1", *segments]
    assert main(argv) == 0
    outputs = sorted(out.rglob("*.npz"))
    when = {p: p.stat().st_mtime_ns for p in outputs}
    # an interruption: one job had started and not finished (its output was never renamed)
    first = outputs[0]
    first.unlink()
    record = next((out / ".skel-batch").glob(f"*{first.stem}.npz.json"))
    record.write_text(json.dumps({**json.loads(record.read_text()), "status": "started"}))
    # and one trial was re-exported since
    changed = tmp_path / "trials" / outputs[1].parent.name / f"{outputs[1].stem}.trc"
    changed.write_text(changed.read_text())
    os.utime(changed, ns=(0, changed.stat().st_mtime_ns + 10 ** 9))
    capsys.readouterr()
    assert main(argv) == 0
    status = {r["outputs"]: r["status"] for r in _rows(out)}
    assert status[str(first)] == "done" and status[str(outputs[1])] == "done"
    assert status[str(outputs[2])] == "done earlier"
    assert outputs[2].stat().st_mtime_ns == when[outputs[2]]       # not written again
    assert first.is_file()
    # other options: every job is stale
    assert main([*argv, "--method", "pct"]) == 0
    assert {r["status"] for r in _rows(out)} == {"done"}


def test_refuses_files_it_did_not_write_before_any_work(tmp_path, capsys):
    segments = _trials(tmp_path / "trials", n=2)
    out = tmp_path / "results"
    mine = out / "S01" / "walk_0.npz"
    mine.parent.mkdir(parents=True)
    mine.write_bytes(b"a user's file")
    argv = ["batch", str(tmp_path / "trials"), "--out", str(out), "--workers", "1", *segments]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert str(mine) in err and "--overwrite" in err
    assert mine.read_bytes() == b"a user's file" and not (out / "S02").exists()
    assert main([*argv, "--overwrite"]) == 0
    assert mine.read_bytes() != b"a user's file"


def test_a_failing_trial_is_reported_and_the_others_still_run(tmp_path, capsys):
    segments = _trials(tmp_path / "trials", n=2)
    (tmp_path / "trials" / "S01" / "broken.trc").write_text("not a trc file\n")
    out = tmp_path / "results"
    assert main(["batch", str(tmp_path / "trials"), "--out", str(out), "--workers", "1",
                 *segments]) == 1
    printed = capsys.readouterr().out
    rows = {r["input"].rsplit("/", 1)[-1]: r for r in _rows(out)}
    assert rows["broken.trc"]["status"] == "failed" and "broken.trc" in rows["broken.trc"][
        "message"]
    assert rows["walk_0.trc"]["status"] == rows["walk_1.trc"]["status"] == "done"
    assert "failed: correct" in printed


def test_a_manifest_runs_correct_chain_and_nrsfm_with_per_trial_options(tmp_path, capsys):
    from skel.synth.nrsfm import scene

    knee = write_knee_sample(tmp_path / "S01", duration_s=1.0, artefact_mm=0.0, noise_mm=0.3,
                             mri_folder=True)
    shoe = scene("shoe", frames=40, k=2, noise_px=0.2, seed=1)
    np.savez(tmp_path / "shoe_tracks.npz", uv=shoe.uv, visible=shoe.visible)
    segments = json.dumps([f"{seg}={','.join(names)}"
                           for seg, names in KNEE_SAMPLE_SEGMENTS.items()])
    trial = knee["trial"].relative_to(tmp_path).as_posix()
    mri = knee["mri"].relative_to(tmp_path).as_posix()
    (tmp_path / "lab.toml").write_text(f"""
out = "results"
[correct]
segment = {segments}
outputs = ["npz", "mot"]
[[trial]]
subject = "S01"
markers = "{trial}"
mri = "{mri}"
[[trial]]
subject = "S01"
name = "knee_pct"
markers = "{trial}"
mri = "{mri}"
correct = {{ method = "pct" }}
[chain]
methods = "rigid"
[[nrsfm]]
tracks = "shoe_tracks.npz"
basis = "2"
method = "bregler"
""")
    assert main(["batch", str(tmp_path / "lab.toml"), "--workers", "2"]) == 0
    out = tmp_path / "results"
    rows = _rows(out)
    assert sorted(r["stage"] for r in rows) == ["chain", "chain", "correct", "correct", "nrsfm"]
    assert all(r["status"] == "done" for r in rows)
    # each job equals its command run alone
    alone = tmp_path / "alone.npz"
    assert main(["correct", str(knee["trial"]), *sum((["--segment", s] for s in
                                                    json.loads(segments)), []),
                 "--method", "pct", "--out", str(alone)]) == 0
    got, want = _arrays(out / "S01" / "knee_pct.npz"), _arrays(alone)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    assert (out / "S01" / "knee_pct.mot").is_file()
    assert (out / "S01" / "knee_pct.chains.npz").is_file()
    shapes = _arrays(out / "shoe_tracks.shapes.npz")
    assert shapes["basis"].shape[0] == 2
    capsys.readouterr()
    assert main(["batch", str(tmp_path / "lab.toml"), "--workers", "1"]) == 0
    assert {r["status"] for r in _rows(out)} == {"done earlier"}


@pytest.mark.parametrize("text, message", [
    ('out = "r"\n[[trial]]\nsubject = "S01"\n', "missing 'markers'"),
    ('out = "r"\n[correct]\nsegment = ["t=A,B,C"]\n[[trial]]\nmarkers = "a.trc"\n'
     '[[trial]]\nmarkers = "b/a.trc"\n', "two jobs write"),
    ('out = "r"\n[correct]\nsegment = ["t=A,B,C"]\nmethood = "pct"\n[[trial]]\n'
     'markers = "a.trc"\n', "unrecognized arguments: --methood"),
    ('out = "r"\nout = "x"\n', "not valid TOML"),
    ('out = "r"\n[correct]\nsegment = ["t=A,B,C"]\n[[trial]]\nmarkers = "a.trc"\n'
     'correct = { out = "x.npz" }\n', "set by skel batch"),
    ('out = "r"\n[[trials]]\nmarkers = "a.trc"\n', "unknown key(s) 'trials'"),
])
def test_bad_manifests_are_named_before_any_work(tmp_path, capsys, text, message):
    (tmp_path / "lab.toml").write_text(text)
    assert main(["batch", str(tmp_path / "lab.toml")]) == 2
    err = capsys.readouterr().err
    assert message in err and "lab.toml" in err
    assert not (tmp_path / "r").exists()


def test_on_a_dask_cluster_the_results_are_those_of_the_local_run(tmp_path, capsys):
    import distributed      # `make test` installs it (the extra "dask")

    segments = _trials(tmp_path / "trials")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        assert main(["batch", str(tmp_path / "trials"), "--out", str(tmp_path / "dask"),
                     "--scheduler", cluster.scheduler_address, *segments]) == 0
    assert main(["batch", str(tmp_path / "trials"), "--out", str(tmp_path / "serial"),
                 "--workers", "1", *segments]) == 0
    for path in sorted((tmp_path / "serial").rglob("*.npz")):
        got = _arrays(tmp_path / "dask" / path.relative_to(tmp_path / "serial"))
        for key, want in _arrays(path).items():
            np.testing.assert_array_equal(got[key], want, err_msg=key)
    assert [r["status"] for r in _rows(tmp_path / "dask")] == ["done"] * 3


def test_no_scheduler_there_is_one_line_error(tmp_path, capsys):
    import dask

    segments = _trials(tmp_path / "trials", n=1)
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        assert main(["batch", str(tmp_path / "trials"), "--out", str(tmp_path / "r"),
                     "--scheduler", "tcp://127.0.0.1:9", *segments]) == 2
    assert "no Dask scheduler answered" in capsys.readouterr().err

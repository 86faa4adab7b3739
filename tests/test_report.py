"""The demo's report (Markdown and self-contained HTML) and its stage cache."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest

from skel.errors import SkelError
from skel_study.report import format_number, stage_table, write_report
from skel_study.stages import Stages, code_digest
from skel_study.study import figure_path, save_figure, section


def _figure(out, stem):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([1, 2, 3], [3, 1, 2])
    path, relative = figure_path(out, stem)
    save_figure(fig, path)
    return relative


def test_numbers_are_formatted_for_reading():
    assert format_number(6.8) == "6.80"
    assert format_number(4.2211) == "4.22"
    assert format_number(12.34) == "12.3"
    assert format_number(8716.0) == "8716"
    assert format_number(0.0266) == "0.0266"
    assert format_number(0.58) == "0.580"
    assert format_number(3) == "3"
    assert format_number(None) == "-" and format_number(float("nan")) == "-"
    assert format_number("rigid") == "rigid"


def test_section_rows_become_strict_json():
    s = section("t", "Table 9", "text", tables=[{"caption": "c", "header": ["a", "b"],
                                                 "rows": [["x", np.float64(np.nan)],
                                                          ["y", np.int64(3)]]}])
    text = json.dumps(s, allow_nan=False)           # no NaN token: strict JSON
    assert json.loads(text)["tables"][0]["rows"] == [["x", None], ["y", 3]]
    with pytest.raises(ValueError, match="2 cells"):
        section("t", "T", "", tables=[{"caption": "c", "header": ["a", "b", "c"],
                                       "rows": [[1, 2]]}])


def test_report_has_every_table_and_embeds_every_figure(tmp_path):
    rel = _figure(tmp_path, "curve")
    sections = [
        section("table2", "Table 2: the face", "Skel against **the paper**; `K` basis shapes.",
                tables=[{"caption": "error (%)", "header": ["K", "Skel", "paper"],
                         "rows": [[1, 3.3, 3.28], [2, None, 2.95]]}],
                figures=[{"path": rel, "caption": "error against K"}]),
        section("times", "Time of each stage", "- one\n- two",
                tables=[stage_table([("a", 2.0, False), ("b", 5.0, True)], wall=1.5)]),
    ]
    md, html = write_report(tmp_path, sections, title="Report", preface="made by a test")
    text = md.read_text()
    assert "## Table 2: the face" in text and "| 2 | - | 2.95 |" in text
    assert f"![error against K]({rel})" in text
    page = html.read_text()
    assert "<h2>Table 2: the face</h2>" in page and "<strong>the paper</strong>" in page
    assert "<li>one</li>" in page
    # self-contained: the figure is inside the page, byte for byte, and nothing is fetched
    data = re.search(r'src="data:image/png;base64,([^"]+)"', page).group(1)
    assert base64.b64decode(data) == (tmp_path / rel).read_bytes()
    assert not re.search(r'(src|href)="(?!data:|#)', page)
    # the stage table's total counts only what ran this time
    assert "| total of this run (the stages' times added) | 2.00 |" in text
    assert "| wall clock of this run (stages side by side) | 1.50 |" in text


def test_a_missing_figure_or_a_repeated_section_is_an_error(tmp_path):
    lost = section("a", "A", "", figures=[{"path": "report/lost.png", "caption": "c"}])
    with pytest.raises(SkelError, match="figure not found"):
        write_report(tmp_path, [lost])
    with pytest.raises(SkelError, match="unique section ids"):
        write_report(tmp_path, [section("a", "A", ""), section("a", "B", "")])
    assert not (tmp_path / "report.md").exists()


def test_stages_are_reused_until_an_input_a_parameter_or_the_code_changes(tmp_path):
    calls = []
    source = tmp_path / "input.txt"
    source.write_text("one")

    def work():
        calls.append(1)
        (tmp_path / "result.txt").write_text("done")
        return {"outputs": ["result.txt"], "value": len(calls)}

    def run(code="v1", **params):
        stages = Stages(tmp_path, code=code)
        result = stages.run("s", "a stage", work, params=params, inputs=[source],
                            announce=lambda _: None)
        return result, stages.timings[-1][2]

    assert run() == ({"outputs": ["result.txt"], "value": 1}, False)
    assert run() == ({"outputs": ["result.txt"], "value": 1}, True)      # reused
    source.write_text("two")
    assert run()[1] is False                                            # input changed
    assert run(n=3)[1] is False and run(n=3)[1] is True                 # parameter changed
    assert run(code="v2", n=3)[1] is False                              # code changed
    (tmp_path / "result.txt").unlink()
    assert run(code="v2", n=3)[1] is False                              # output gone
    assert len(calls) == 5


def test_a_failed_stage_leaves_no_record(tmp_path):
    stages = Stages(tmp_path, code="v1")

    def fail():
        raise RuntimeError("broken")

    with pytest.raises(RuntimeError):
        stages.run("s", "a stage", fail, announce=lambda _: None)
    assert not (tmp_path / ".stages" / "s.json").exists()


STUDIES = """
import os

def ok(out, progress=None, value=0):
    progress(1, 1)
    (out / f"ok{value}.txt").write_text("done")
    return {"id": f"s{value}", "outputs": [f"ok{value}.txt"], "pid": os.getpid(),
            "threads": os.environ.get("OMP_NUM_THREADS")}

def fails(out, progress=None):
    raise ValueError("no such knee")
"""


@pytest.mark.parametrize("jobs", [0, 2])
def test_studies_run_beside_this_process_and_come_back_in_order(tmp_path, monkeypatch, jobs):
    import os
    import time

    from skel_study.demo import DemoError, Studies

    # a module of study functions the spawned workers import (they get this sys.path)
    (tmp_path / "fake_studies.py").write_text(STUDIES)
    monkeypatch.syspath_prepend(str(tmp_path))
    import fake_studies

    out = tmp_path / "out"
    out.mkdir()

    def run():
        stages = Stages(out, code="v1")
        pool = Studies(out, stages, jobs=jobs, start=time.time())
        # an input of a Blender stage: waited for on its own, not a section of the report
        handle = pool.submit("s0", "study 0", fake_studies.ok, params={"value": 0},
                             section=False)
        for value in (1, 2, 3):
            pool.submit(f"s{value}", f"study {value}", fake_studies.ok, params={"value": value})
        assert pool.result(handle)["id"] == "s0" and (out / "ok0.txt").is_file()
        assert pool.result(handle)["id"] == "s0"           # asked twice, counted once
        return pool.results(), stages.timings

    results, timings = run()
    assert [r["id"] for r in results] == ["s1", "s2", "s3"]
    assert [t[0] for t in timings] == ["study 0", "study 1", "study 2", "study 3"]
    assert not any(t[2] for t in timings)
    # in workers of their own, one numerical thread each; or here
    assert all((r["pid"] == os.getpid()) == (jobs == 0) for r in results)
    if jobs:
        assert {r["threads"] for r in results} == {"1"}
    assert all((out / ".stages" / f"s{v}.json").is_file() for v in (0, 1, 2, 3))
    results_again, timings_again = run()
    assert results_again == results and all(t[2] for t in timings_again)   # reused

    pool = Studies(out, Stages(out, code="v1"), jobs=jobs, start=time.time())
    with pytest.raises(DemoError, match="a bad study: ValueError: no such knee"):
        pool.submit("bad", "a bad study", fake_studies.fails)   # here, it fails at once
        pool.results()
    pool.cancel()
    assert not (out / ".stages" / "bad.json").exists()


def test_code_digest_follows_the_source(tmp_path):
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "a.py").write_text("x = 1\n")
    before = code_digest([package])
    assert code_digest([package]) == before
    (package / "a.py").write_text("x = 2\n")
    assert code_digest([package]) != before

"""`skel batch`: Skel's commands over a lab's trials and subjects, resumable, on a process pool
or a Dask cluster.

Each job is one `skel` command line (``skel correct TRIAL ... --out ...``), run by
`skel.cli.main` exactly as a user would type it, so a trial's results are the ones it gets
alone. What runs comes from a manifest (TOML, below) or a folder of C3D/TRC trials; the
outputs go to ``OUT/<subject>/<trial>.<suffix>``. Stages run in order (mri, then correct and
nrsfm, then chain), the jobs of a stage in parallel.

Resuming: before a job starts, ``OUT/.skel-batch/<job>.json`` records its command and the size
and time of its inputs; after it ends, its status and report. A job whose record says done, with
the same command, unchanged inputs and its outputs on disk, is not run again; any other job of
ours is run again with --overwrite (an interrupted job left no partial file: outputs are written
to a temporary name and renamed). An output that exists with no record is someone else's file:
the batch refuses to start unless given --overwrite.

Manifest::

    out = "results"                     # relative to the manifest (or --out)

    [correct]                           # skel correct's options for every trial
    segment = ["thigh=T1,T2,T3,T4", "shank=S1,S2,S3,S4"]
    method = "pct"
    reference = "auto"
    fill-gaps = 0.2
    outputs = ["npz", "csv", "mot"]     # the files per trial (default npz)

    [[trial]]
    subject = "S01"
    markers = "S01/walk_01.c3d"
    correct = { reference = "S01/static.c3d", side = "left" }   # this trial's own options
    mri = "S01/knee"                    # with [chain]: a folder `skel mri` wrote

    [chain]                             # skel chain for every trial with an MRI
    methods = "rigid,pct"

    [[mri]]                             # skel mri; its folder OUT/S01/mri serves S01's chains
    subject = "S01"
    scan = "S01/dicom"
    template-scan = "template/scan.nii.gz"
    template-labels = "template/labels.nii.gz"

    [[nrsfm]]
    tracks = "video/tracks.npz"
    basis = "auto"

A value is an option's value; a list repeats the option; true gives a flag. Relative paths
(inputs, a static reference, an artefact model, landmarks, templates) are read from the
manifest's folder.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .errors import SkelError

STAGES = ("mri", "correct", "nrsfm", "chain")
RECORDS = ".skel-batch"
TRIAL_SUFFIXES = (".c3d", ".trc")
# Options whose value is a file or folder: read relative to the manifest.
PATH_OPTIONS = {"reference", "artefact-model", "landmarks", "template-scan", "template-labels",
                "mri"}
# Options the batch sets itself.
OWN_OPTIONS = {"out", "overwrite", "json", "quiet", "debug", "shapes"}


@dataclass
class Job:
    """One `skel` command line of the batch."""

    stage: str
    subject: str
    source: Path                 # the trial, tracks or scan it reads (the table's "input")
    argv: list[str]              # skel's arguments, outputs included, without --overwrite
    outputs: list[Path]
    inputs: list[Path] = field(default_factory=list)   # what makes a finished job stale
    after: str | None = None     # the id of the job it needs (a chain's mri)
    where: str = ""              # where it was asked for (the manifest's entry)

    @property
    def id(self) -> str:
        return f"{self.stage}:{self.outputs[0]}"


# --- what to run ------------------------------------------------------------------------------

def _option_argv(options: dict, where: str, base: Path) -> list[str]:
    """``{"fill-gaps": 0.2, "segment": [...], "debug": true}`` -> skel's arguments."""
    argv = []
    for key, value in options.items():
        name = key.replace("_", "-")
        if name in OWN_OPTIONS:
            raise SkelError(f"'{key}' is set by skel batch (outputs go to OUT/<subject>/)",
                            source=where, field=key)
        values = value if isinstance(value, list) else [value]
        for v in values:
            if isinstance(v, bool):
                if v:
                    argv.append(f"--{name}")
                continue
            if not isinstance(v, (str, int, float)):
                raise SkelError(f"expected a text, a number, true or a list of them, got "
                                f"{type(v).__name__}", source=where, field=key)
            text = str(v)
            if name in PATH_OPTIONS and not _frame_like(text):
                text = str(_resolve(base, text))
            argv += [f"--{name}", text]
    return argv


def _frame_like(text: str) -> bool:
    return text == "auto" or re.fullmatch(r"-?\d+", text) is not None


def _option_paths(argv: list[str], options) -> list[Path]:
    """The files named by ``options`` in a command line (a frame number is not a file)."""
    return [Path(value) for option, value in zip(argv, argv[1:])
            if option in options and not _frame_like(value)]


def _resolve(base: Path, path: str | Path) -> Path:
    path = Path(path).expanduser()
    return (path if path.is_absolute() else base / path).resolve()


def _require(table: dict, key: str, where: str, kind=str):
    if key not in table:
        raise SkelError(f"missing '{key}'", source=where, field=key)
    if not isinstance(table[key], kind):
        raise SkelError(f"expected {kind.__name__}, got {type(table[key]).__name__}",
                        source=where, field=key)
    return table[key]


def _table(data: dict, key: str, where: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise SkelError("expected a table of options", source=where, field=key)
    return value


def _correct_job(trial: Path, subject: str, stem: str, options: dict, out: Path, base: Path,
                where: str) -> Job:
    options = dict(options)
    suffixes = options.pop("outputs", ["npz"])
    if isinstance(suffixes, str):
        suffixes = [s for s in suffixes.split(",") if s]
    if "segment" not in options:
        raise SkelError("skel correct needs --segment NAME=M1,M2,M3 per segment", source=where,
                        field="segment")
    folder = out / subject if subject else out
    outputs = [folder / f"{stem}.{str(s).lstrip('.').lower()}" for s in suffixes]
    argv = ["correct", str(trial), *_option_argv(options, where, base)]
    for path in outputs:
        argv += ["--out", str(path)]
    inputs = [trial] + _option_paths(argv, ("--reference", "--artefact-model"))
    return Job("correct", subject, trial, argv, outputs, inputs, where=where)


def read_manifest(path: Path, out: Path | None = None) -> tuple[Path, list[Job]]:
    """The output folder and the jobs of a manifest (module docstring)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise SkelError(f"cannot read: {exc}", source=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise SkelError(f"not valid TOML: {exc}", source=path) from None
    base = path.resolve().parent
    unknown = sorted(set(data) - {"out", "correct", "chain", "trial", "mri", "nrsfm"})
    if unknown:
        raise SkelError("unknown key(s) " + ", ".join(map(repr, unknown)) + "; expected out, "
                        "correct, chain, [[trial]], [[mri]], [[nrsfm]]", source=path,
                        field=unknown[0])
    if out is None:
        if "out" not in data:
            raise SkelError("missing 'out' (the output folder), or give --out", source=path,
                            field="out")
        out = _resolve(base, _require(data, "out", str(path)))
    out = Path(out).resolve()
    correct = _table(data, "correct", str(path))
    chain = data.get("chain")
    jobs: list[Job] = []
    mri_of: dict[str, Job] = {}
    for i, entry in enumerate(data.get("mri", [])):
        where = f"{path} [[mri]] {i + 1}"
        entry = dict(entry)
        subject = _require(entry, "subject", where)
        scan = _resolve(base, _require(entry, "scan", where))
        entry.pop("subject"), entry.pop("scan")
        if subject in mri_of:
            raise SkelError(f"subject {subject!r} has two [[mri]] entries", source=where,
                            field="subject")
        folder = out / subject / "mri"
        argv = ["mri", str(scan), *_option_argv(entry, where, base), "--out", str(folder)]
        inputs = [scan] + _option_paths(argv, ("--template-scan", "--template-labels"))
        mri_of[subject] = Job("mri", subject, scan, argv, [folder], inputs, where=where)
        jobs.append(mri_of[subject])
    for i, entry in enumerate(data.get("trial", [])):
        where = f"{path} [[trial]] {i + 1}"
        unknown = sorted(set(entry) - {"subject", "markers", "name", "correct", "chain", "mri"})
        if unknown:
            raise SkelError("unknown key(s) " + ", ".join(map(repr, unknown)) + "; expected "
                            "subject, markers, name, correct, chain, mri", source=where,
                            field=unknown[0])
        trial = _resolve(base, _require(entry, "markers", where))
        subject = str(entry.get("subject", ""))
        stem = str(entry.get("name", trial.stem))
        options = {**correct, **_table(entry, "correct", where)}
        job = _correct_job(trial, subject, stem, options, out, base, where)
        jobs.append(job)
        if chain is None and "chain" not in entry:
            continue
        chain_options = {"segment": options["segment"],
                         **({"side": options["side"]} if "side" in options else {}),
                         **(chain or {}), **_table(entry, "chain", where)}
        after = None
        if "mri" in entry:
            mri = _resolve(base, entry["mri"])
        elif subject in mri_of:
            mri, after = mri_of[subject].outputs[0], mri_of[subject].id
        else:
            raise SkelError("skel chain needs the subject's MRI: 'mri' (a folder `skel mri` "
                            "wrote) or an [[mri]] entry of this subject", source=where,
                            field="mri")
        folder = out / subject if subject else out
        target = folder / f"{stem}.chains.npz"
        argv = ["chain", str(trial), "--mri", str(mri),
                *_option_argv(chain_options, where, base), "--out", str(target)]
        jobs.append(Job("chain", subject, trial, argv, [target], [trial, mri], after=after,
                        where=where))
    for i, entry in enumerate(data.get("nrsfm", [])):
        where = f"{path} [[nrsfm]] {i + 1}"
        entry = dict(entry)
        tracks = _resolve(base, _require(entry, "tracks", where))
        subject = str(entry.pop("subject", ""))
        stem = str(entry.pop("name", tracks.stem))
        entry.pop("tracks")
        folder = out / subject if subject else out
        target = folder / f"{stem}.shapes.npz"
        argv = ["nrsfm", str(tracks), *_option_argv(entry, where, base), "--out", str(target)]
        jobs.append(Job("nrsfm", subject, tracks, argv, [target], [tracks], where=where))
    if not jobs:
        raise SkelError("no [[trial]], [[mri]] or [[nrsfm]] entries: nothing to run",
                        source=path)
    _check_unique(jobs, path)
    return out, jobs


def folder_jobs(folder: Path, out: Path, options: list[str], suffixes: list[str]) -> list[Job]:
    """A `skel correct` job per C3D/TRC file under ``folder`` (its sub-folders too), with the
    command line's ``options``; the first sub-folder is the subject."""
    folder, out = Path(folder).resolve(), Path(out).resolve()
    trials = sorted(p for p in folder.rglob("*") if p.suffix.lower() in TRIAL_SUFFIXES
                    and p.is_file() and not p.is_relative_to(out)
                    and not any(part.startswith(".") for part in p.relative_to(folder).parts))
    if not trials:
        raise SkelError("no .c3d or .trc trial in this folder or under it", source=folder)
    if not any(o == "--segment" or o.startswith("--segment=") for o in options):
        raise SkelError("give skel correct's options after the folder, --segment "
                        "NAME=M1,M2,M3 per segment at least", source=folder, field="--segment")
    for own in ("--out", "--overwrite", "--json", "--quiet"):
        if any(o == own or o.startswith(own + "=") for o in options):
            raise SkelError("set by skel batch (outputs go to OUT/<subject>/)", field=own)
    jobs = []
    for trial in trials:
        rel = trial.relative_to(folder)
        subject = rel.parts[0] if len(rel.parts) > 1 else ""
        target = out / rel.parent
        outputs = [target / f"{trial.stem}.{s.lstrip('.').lower()}" for s in suffixes]
        argv = ["correct", str(trial), *options]
        for path in outputs:
            argv += ["--out", str(path)]
        jobs.append(Job("correct", subject, trial, argv, outputs, [trial]))
    _check_unique(jobs, folder)
    return jobs


def _check_unique(jobs: list[Job], source) -> None:
    seen = {}
    for job in jobs:
        for path in job.outputs:
            if path in seen:
                raise SkelError(f"two jobs write {path} ({seen[path]} and {job.source}); give "
                                "the trials a 'name' or a 'subject' each", source=source)
            seen[path] = job.source


# --- resuming ---------------------------------------------------------------------------------

def _fingerprint(path: Path) -> list:
    """Size and modification time of a file, or of every file under a folder (hashed)."""
    path = Path(path)
    if path.is_file():
        st = path.stat()
        return [st.st_size, st.st_mtime_ns]
    if path.is_dir():
        digest = hashlib.sha256()
        for item in sorted(path.rglob("*")):
            if item.is_file() and not item.name.startswith("."):
                st = item.stat()
                digest.update(f"{item.relative_to(path)}\0{st.st_size}\0{st.st_mtime_ns}\n"
                              .encode())
        return [digest.hexdigest()]
    return [None]


def _record_path(out: Path, job: Job) -> Path:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", f"{job.stage}__{job.outputs[0].relative_to(out)}")
    return out / RECORDS / f"{name}.json"


def _read_record(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _write_record(path: Path, record: dict) -> None:
    from .io.atomic import atomic_path

    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_text(json.dumps(record, indent=1), encoding="utf-8")


def _foreign(out: Path, job: Job) -> Path | None:
    """An output of ``job`` that exists with no record of ours: someone else's file."""
    if _record_path(out, job).exists():
        return None
    return next((p for p in job.outputs if p.exists()), None)


def _state(out: Path, job: Job) -> tuple[str, dict | None, dict]:
    """``(state, record, inputs)``: state 'done' (finished earlier, up to date), 'ours' (an
    earlier batch's job: run again with --overwrite), 'foreign' (an output exists that no batch
    of ours wrote) or 'new'; the record on disk; the inputs' fingerprints now."""
    inputs = {str(p): _fingerprint(p) for p in job.inputs}
    record = _read_record(_record_path(out, job))
    if record is None:
        return ("foreign" if _foreign(out, job) else "new"), None, inputs
    if (record.get("status") == "done" and record.get("argv") == job.argv
            and record.get("inputs") == inputs and all(p.exists() for p in job.outputs)):
        return "done", record, inputs
    return "ours", record, inputs


# --- running ----------------------------------------------------------------------------------

def run_job(argv: list[str]) -> dict:
    """Run one skel command line in this process, as `skel ... --json`: its JSON report, with
    ``seconds`` and the last lines it wrote on stderr. Runs in the pool's or Dask's workers."""
    import contextlib
    import traceback

    from .cli import main

    stdout, stderr = io.StringIO(), io.StringIO()
    start = time.perf_counter()
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            code = main([*argv, "--json"])
        report = json.loads(stdout.getvalue())
    except Exception as exc:   # a defect of Skel's, not bad input: the job fails, the batch goes on
        code, report = 1, {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        stderr.write(traceback.format_exc())
    report.update(exit_code=code, ok=code == 0, seconds=time.perf_counter() - start,
                  stderr="\n".join(stderr.getvalue().strip().splitlines()[-20:]))
    return report


def _lost(exc: BaseException) -> dict:
    """The report of a job whose worker died under it (killed, out of memory)."""
    return {"ok": False, "exit_code": 1, "seconds": 0.0,
            "error": f"its worker process died ({type(exc).__name__}: {exc})"}


def _one_thread() -> None:
    # Each pool worker is one of the cores: numerical libraries must not start threads of
    # their own (numpy is not imported yet in a fresh worker, so this takes effect).
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = "1"


class _Serial:
    """The jobs one after the other in this process (--workers 1)."""

    def run(self, argvs):
        for key, argv in argvs:
            yield key, run_job(argv)

    def close(self):
        pass


class _Pool:
    """A local pool of fresh Python processes."""

    def __init__(self, workers: int):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.executor = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(
            "spawn"), initializer=_one_thread)

    def run(self, argvs):
        from concurrent.futures import as_completed

        from concurrent.futures.process import BrokenProcessPool

        futures = {self.executor.submit(run_job, argv): key for key, argv in argvs}
        for future in as_completed(futures):
            try:
                report = future.result()
            except BrokenProcessPool as exc:
                report = _lost(exc)
            yield futures[future], report

    def close(self):
        self.executor.shutdown(wait=True, cancel_futures=True)


class _Dask:
    """An existing Dask cluster (dask.distributed): the workers need Skel installed and the
    files at the same paths (a shared file system)."""

    def __init__(self, address: str):
        try:
            from distributed import Client
        except ImportError:
            raise SkelError("needs dask.distributed: pip install 'skel[dask]'",
                            field="--scheduler") from None
        try:
            # How long to wait: dask's config, distributed.comm.timeouts.connect (30 s).
            self.client = Client(address)
        except (OSError, TimeoutError) as exc:
            raise SkelError(f"no Dask scheduler answered: {exc}", source=address,
                            field="--scheduler") from None

    def run(self, argvs):
        from distributed import as_completed

        futures = {}
        for key, argv in argvs:
            futures[self.client.submit(run_job, argv, pure=False)] = key
        for future in as_completed(futures):
            try:
                report = future.result()
            except Exception as exc:     # KilledWorker, CommClosedError: the job is lost
                report = _lost(exc)
            yield futures[future], report

    def close(self):
        self.client.close()


def run(jobs: list[Job], out: Path, *, workers: int = 0, scheduler: str | None = None,
        overwrite: bool = False, say=print) -> list[dict]:
    """Run the jobs stage by stage; one row per job (module docstring). ``workers`` 0: one
    per core; 1: in this process."""
    out = Path(out)
    for job in jobs:   # someone else's files: refuse before any work
        theirs = _foreign(out, job)
        if theirs is not None and not overwrite:
            raise SkelError("exists already and no earlier skel batch wrote it; pass "
                            "--overwrite to replace it", source=theirs)
    (out / RECORDS).mkdir(parents=True, exist_ok=True)
    if scheduler is not None:
        runner = _Dask(scheduler)
    elif (workers or os.cpu_count() or 1) == 1:
        runner = _Serial()
    else:
        runner = _Pool(workers or os.cpu_count())
    rows: dict[str, dict] = {}
    failed: set[str] = set()
    total, finished = len(jobs), 0
    try:
        for stage in STAGES:
            todo = []
            for job in (j for j in jobs if j.stage == stage):
                state, record, inputs = _state(out, job)
                if state == "done":
                    rows[job.id] = _row(job, "done earlier", record.get("report", {}))
                    finished += 1
                    continue
                if job.after in failed:
                    rows[job.id] = _row(job, "not run", {"error": "its MRI job failed"})
                    failed.add(job.id)
                    finished += 1
                    say(f"[{finished:>{len(str(total))}}/{total}] not run  {job.stage} "
                        f"{job.source.name}: its MRI job failed")
                    continue
                argv = job.argv + (["--overwrite"] if state in ("ours", "foreign") else [])
                for path in job.outputs:
                    path.parent.mkdir(parents=True, exist_ok=True)
                _write_record(_record_path(out, job), {
                    "status": "started", "argv": job.argv, "inputs": inputs})
                todo.append((job, argv, inputs))
            by_id = {job.id: (job, inputs) for job, _, inputs in todo}
            for key, report in runner.run([(job.id, argv) for job, argv, _ in todo]):
                job, inputs = by_id[key]
                status = "done" if report["ok"] else "failed"
                if status == "failed":
                    failed.add(job.id)
                record = {"status": status, "argv": job.argv, "inputs": inputs,
                          "report": report}
                _write_record(_record_path(out, job), record)
                rows[job.id] = _row(job, status, report)
                finished += 1
                what = f"{report['seconds']:.1f} s" if status == "done" else \
                    report.get("error", f"exit code {report['exit_code']}")
                say(f"[{finished:>{len(str(total))}}/{total}] {status:<8} {job.stage} "
                    f"{_shown(job.source)}: {what}")
    finally:
        runner.close()
    return [rows[job.id] for job in jobs if job.id in rows]


def _shown(path: Path) -> str:
    return os.path.join(path.parent.name, path.name)


def _row(job: Job, status: str, report: dict) -> dict:
    figures = []
    if report.get("frames") is not None:
        figures.append(f"{report['frames']} frames")
    for seg, n in (report.get("frames_without_pose") or {}).items():
        if n:
            figures.append(f"{seg} {n} frames without pose")
    if report.get("filled_rigid") is not None:
        figures.append(f"filled {report['filled_rigid']} rigid + {report['filled_spline']} "
                       f"spline, {report['still_missing']} missing")
    for seg, rms in (report.get("registration_rms_mm") or {}).items():
        figures.append(f"{seg} registration {rms:.2f} mm")
    if report.get("basis") is not None and job.stage == "nrsfm":
        figures.append(f"K = {report['basis']}, residual {report['residual_px']:.3g} px")
    if report.get("structures") is not None:
        figures.append(f"{len(report['structures'])} structures, {report['markers']} markers")
    message = report.get("error") or "; ".join(figures)
    warnings = report.get("warnings") or []
    if warnings and status != "failed":
        message += ("; " if message else "") + f"{len(warnings)} warning(s): {warnings[0]}"
    return {"stage": job.stage, "subject": job.subject, "input": str(job.source),
            "status": status, "seconds": round(float(report.get("seconds", 0.0)), 3),
            "outputs": " ".join(str(p) for p in job.outputs), "message": message}


def write_summary(out: Path, rows: list[dict]) -> Path:
    """OUT/summary.csv: one row per job (stage, subject, input, status, seconds, outputs,
    message)."""
    from .io.atomic import atomic_path

    path = Path(out) / "summary.csv"
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else
                            ["stage", "subject", "input", "status", "seconds", "outputs",
                             "message"], lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    with atomic_path(path, overwrite=True) as tmp:
        tmp.write_text(buffer.getvalue(), encoding="utf-8")
    return path


def summary_table(rows: list[dict]) -> str:
    """Jobs per stage and status, with their time, as a Markdown table."""
    lines = ["| stage | jobs | done | done earlier | failed | seconds (sum) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for stage in STAGES:
        mine = [r for r in rows if r["stage"] == stage]
        if not mine:
            continue
        count = {s: sum(r["status"] == s for r in mine) for s in ("done", "done earlier")}
        bad = sum(r["status"] in ("failed", "not run") for r in mine)
        seconds = sum(r["seconds"] for r in mine if r["status"] == "done")
        lines.append(f"| {stage} | {len(mine)} | {count['done']} | {count['done earlier']} | "
                     f"{bad} | {seconds:.1f} |")
    return "\n".join(lines)


# --- the command --------------------------------------------------------------------------------

def _batch(args) -> int:
    source = Path(args.source)
    suffixes = [s.strip() for s in args.outputs.split(",") if s.strip()]
    if args.workers < 0:
        raise SkelError(f"expected 0 (one per core) or more, got {args.workers}",
                        field="--workers")
    if source.is_dir():
        if args.out is None:
            raise SkelError("give the output folder for a folder of trials", field="--out")
        out = Path(args.out).resolve()
        jobs = folder_jobs(source, out, args.extra, suffixes)
    elif source.is_file():
        if args.extra:
            raise SkelError("a manifest holds the options ([correct] ...); got "
                            + " ".join(args.extra), source=source)
        out, jobs = read_manifest(source, None if args.out is None else Path(args.out))
    else:
        raise SkelError("not found: expected a manifest (.toml) or a folder of trials",
                        source=source)
    _check_commands(jobs)
    print(f"skel batch: {len(jobs)} jobs, outputs in {out}")
    rows = run(jobs, out, workers=args.workers, scheduler=args.scheduler,
               overwrite=args.overwrite)
    path = write_summary(out, rows)
    print(summary_table(rows))
    bad = [r for r in rows if r["status"] in ("failed", "not run")]
    for row in bad:
        print(f"failed: {row['stage']} {row['input']}: {row['message']}")
    print(f"wrote {path}: {len(rows)} jobs, {len(bad)} failed")
    args.report.update(outputs=[str(path)], jobs=len(rows), failed=len(bad), rows=rows)
    return 1 if bad else 0


def _check_commands(jobs: list[Job]) -> None:
    """Every job's command line parses, before any work (a misspelt option is found now)."""
    import contextlib

    from .cli import build_parser

    parser = build_parser()
    for job in jobs:
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                parser.parse_args(job.argv)
        except SystemExit:
            message = err.getvalue().strip().splitlines()[-1] if err.getvalue() else ""
            raise SkelError(f"skel {job.stage} would refuse its options: "
                            f"{message.split('error: ')[-1]}",
                            source=job.where or job.source) from None


def add_command(commands) -> None:
    """`skel batch`: an entry point of group "skel.commands" (pyproject.toml)."""
    batch = commands.add_parser(
        "batch", allow_abbrev=False,
        help="run skel correct (and chain, mri, nrsfm) over many trials, resumably",
        description="Run Skel's commands over a lab's trials and subjects: from a manifest "
                    "(TOML: [correct] options, [[trial]] entries, optional [chain], [[mri]], "
                    "[[nrsfm]]) or over every C3D/TRC file under a folder, with skel correct's "
                    "options after it (skel batch trials/ --out results --segment "
                    "thigh=A,B,C --method pct). Outputs go to OUT/<subject>/<trial>.<suffix>;"
                    " a run that was interrupted resumes without redoing finished jobs. Writes "
                    "OUT/summary.csv. On a local process pool, or on a Dask cluster.")
    batch.add_argument("source", type=Path, metavar="MANIFEST.toml|FOLDER")
    batch.add_argument("--out", type=Path, default=None, metavar="DIR",
                       help="output folder (a manifest's own 'out' by default)")
    batch.add_argument("--outputs", default="npz", metavar="npz,csv,mot,trc",
                       help="for a folder: the files per trial (default npz)")
    batch.add_argument("--workers", type=int, default=0, metavar="N",
                       help="local processes (default 0: one per core; 1: in this process)")
    batch.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run on this Dask cluster (tcp://host:8786) instead of locally")
    batch.add_argument("--overwrite", action="store_true",
                       help="replace outputs that no earlier skel batch wrote")
    batch.set_defaults(func=_batch, passes_options=True)

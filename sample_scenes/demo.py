"""The whole study end to end: sample scenes, the real data, Blender videos and the report.

    skel demo --out out        (or: make demo; python -m skel_study.demo --out out)

Stages, in order, each with a progress line or bar:
- the knee MRI phantom (sample_scenes/knee_mri) segmented by the installed add-on's *Segment
  Knee MRI* operator, scored against the phantom's labels; the real DESS knee of ../shared/data;
- Table 3 (20 gait data sets with skin artefact), the real skin artefact with bone pins, knee
  angles over the gait cycle through the Table 1 chain;
- Table 2 (the face, two uncalibrated cameras), error against K, Table 4 (the shoe, calibrated
  cameras), video -> tracks -> 3D shapes;
- the marker scenes imported by the add-on and rendered; the figures' videos
  out/videos/{knee_flexion,shoe,torso,face}.mp4, each with its .blend and one frame as PNG; the
  knee's from a subject's files (out/knee_flexion: MRI, C3D) through `skel mri` and `skel chain`;
- out/report.md and out/report.html (self-contained) with every table and figure and the time of
  each stage.

The studies (everything but the Blender stages) run in ``--jobs`` spawned worker processes, one
core each, longest first, while this process, the one that imported bpy, runs the Blender stages
in the order above; ``--jobs 0`` runs everything here, one stage after another. A stage whose
parameters, inputs and code are unchanged since an earlier run into the same folder is reused
(`skel_study.stages`); the report is always rewritten. The extension is built and
installed exactly as a user gets it (build.py zip -> Blender's own installer), into
out/.blender_user so the user's own Blender set-up is never touched, and only when a Blender stage
has to run. Real data are read from SKEL_DATA or ../shared/data; a section whose data is absent
says so.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

from tqdm import tqdm

from skel_study.workers import one_thread

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
ADDON = "bl_ext.user_default.skel"
# The scenes this demo knows how to make, in order: a marker recipe each.
SCENES = ("knee_markers", "pyomeca_box")
# The figures' videos (skel render's sample scenes), in order.
VIDEOS = ("knee_flexion", "shoe", "torso", "face")
# The report's sections in the order of the paper's section 3 (MRI; tracking; uncalibrated,
# Table 2; calibrated, Tables 3 and 4), then the real pins, knee angles, videos and times.
REPORT_ORDER = ("mri_phantom", "mri_dess", "video", "table2", "k_curves", "table3", "table4",
                "table4_rendered", "sta_pins", "knee_angles", "videos", "stages")


class DemoError(Exception):
    """A stage failed; the message is one line for the user."""


BAR_FORMAT = "  [{bar}] {n_fmt}/{total_fmt}  {elapsed} (left {remaining})"


class Bar:
    """A progress bar for one stage: ``bar(done, total)``; a tqdm bar redrawn in place on a
    terminal, tqdm's line at every quarter otherwise (a log)."""

    def __init__(self, title: str, stream=None):
        self.title, self.start, self.shown = title, time.perf_counter(), -1
        self.stream = stream            # default: sys.stdout at each call
        self.tty = (stream or sys.stdout).isatty()
        self.bar = None

    def __call__(self, done, total) -> None:
        total = max(int(total), 1)
        done = min(max(int(done), 0), total)
        stream = self.stream or sys.stdout
        if self.tty:
            if self.bar is None or self.bar.total != total:
                self.bar = tqdm(total=total, file=stream, ncols=70, ascii=" #",
                                bar_format=BAR_FORMAT)
            self.bar.update(done - self.bar.n)
            if done == total:
                self.bar.close()
                self.bar = None
        elif 4 * done // total > self.shown:
            self.shown = 4 * done // total
            line = tqdm.format_meter(done, total, time.perf_counter() - self.start, ncols=70,
                                     ascii=" #", bar_format=BAR_FORMAT)
            print(self.line(line), flush=True, file=stream)

    def line(self, meter: str) -> str:
        """The line printed at a quarter (not on a terminal)."""
        return meter


class LineBar(Bar):
    """A `Bar` that prints a line at every quarter even on a terminal, naming its stage: the
    bars of stages running side by side would overwrite each other."""

    def __init__(self, title: str, stream=None):
        super().__init__(title, stream)
        self.tty = False

    def line(self, meter: str) -> str:
        return f"{meter}  {self.title}"


def data_root() -> Path:
    return Path(os.environ.get("SKEL_DATA", ROOT.parent / "shared" / "data"))


def build_extension(out: Path) -> Path:
    dist = out / "dist"
    run = subprocess.run([sys.executable, str(ROOT / "build.py"), "--out", str(dist),
                          "--platforms", "linux-x64"], capture_output=True, text=True)
    if run.returncode != 0:
        lines = (run.stderr or run.stdout or f"exit status {run.returncode}").strip().splitlines()
        raise DemoError(lines[-1])
    zips = sorted(dist.glob("skel-*-linux_x64.zip"))
    if not zips:
        raise DemoError(f"build.py wrote no linux-x64 zip into {dist}")
    return zips[-1]


def install_extension(bpy, zip_path: Path):
    bpy.ops.extensions.package_install_files(filepath=str(zip_path), repo="user_default",
                                             enable_on_install=True)
    if ADDON not in bpy.context.preferences.addons or not hasattr(bpy.types.Scene, "skel"):
        raise DemoError(f"{zip_path.name} installed but {ADDON} is not enabled")
    return importlib.import_module(f"{ADDON}.skel_addon.render")


def fresh_scene(bpy) -> None:
    # An empty file (no default cube, camera or light); the extension stays enabled.
    bpy.ops.wm.read_homefile(use_empty=True, app_template="")
    if not hasattr(bpy.types.Scene, "skel"):
        bpy.ops.preferences.addon_enable(module=ADDON)


def generate_trial(recipe: dict, path: Path) -> Path:
    """Run the recipe's skel.synth generator and write its markers to ``path`` (C3D)."""
    from skel.io import write_markers

    dotted = recipe["generator"]
    module_name, _, func_name = dotted.rpartition(".")
    if not module_name.startswith("skel.synth."):
        raise DemoError(f"generator {dotted!r}: only skel.synth generators are allowed")
    generator = getattr(importlib.import_module(module_name), func_name)
    markers = generator(seed=recipe.get("seed", 0), duration_s=recipe["duration_s"],
                        rate_hz=recipe["rate_hz"])
    write_markers(path, markers, overwrite=True)
    return path


def import_markers(bpy, path: Path, marker_size: float):
    scene = bpy.context.scene
    scene.skel.marker_size = marker_size
    before = set(scene.collection.children.keys())
    try:
        bpy.ops.skel.import_markers(filepath=str(path))
    except RuntimeError as exc:  # the operator's error report
        raise DemoError(str(exc).strip()) from None
    (new,) = set(scene.collection.children.keys()) - before
    return scene.collection.children[new]


def save_blend(bpy, path: Path) -> None:
    bpy.context.preferences.filepaths.save_version = 0  # no scene.blend1 on a second run
    bpy.ops.wm.save_as_mainfile(filepath=str(path))


@contextlib.contextmanager
def output_to(log: Path):
    """Send this process's stdout and stderr (Blender's C code too) to ``log`` for a while;
    yields the terminal's stdout as a text stream (for a progress bar)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(log, "w") as fh, open(saved[0], "w", closefd=False) as terminal:
        os.dup2(fh.fileno(), 1)
        os.dup2(fh.fileno(), 2)
        try:
            yield terminal
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


def render_video(render, scene_obj, video: Path, first: int, last: int) -> None:
    log = video.with_suffix(".log")
    try:
        # A line per frame from Blender would drown the progress lines; keep them in a log.
        with output_to(log):
            render.render_video(scene_obj, frame_start=first, frame_end=last)
    except RuntimeError as exc:
        raise DemoError(f"rendering {video.name} failed ({exc}); see {log}") from None


def check_video(video: Path, still: Path | None = None) -> str:
    """Decode the first and last frames: the video exists and shows something."""
    import cv2
    import numpy as np

    cap = cv2.VideoCapture(str(video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    frames = []
    for index in (0, max(n - 1, 0)):
        cap.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, frame = cap.read()
        if not ok:
            raise DemoError(f"{video}: frame {index} cannot be decoded")
        frames.append(frame)
    if still is not None:
        cap.set(cv2.CAP_PROP_POS_FRAMES, n // 2)
        ok, frame = cap.read()
        if ok:
            cv2.imwrite(str(still), frame)
    cap.release()
    # Pixels that differ from the background colour (the corner pixel) are markers.
    shown = [float(np.mean(np.abs(f.astype(int) - f[0, 0]).sum(-1) > 30)) for f in frames]
    if min(shown) < 1e-4:
        raise DemoError(f"{video}: a frame is blank (markers cover {min(shown):.4%})")
    h, w = frames[0].shape[:2]
    return f"{n} frames {w}x{h}, markers cover {100 * min(shown):.2f}-{100 * max(shown):.2f}%"



class Blender:
    """Blender (the bpy module) with the extension installed, started on first use only: a
    second run whose Blender stages are all up to date never starts it."""

    def __init__(self, out: Path, say):
        self.out, self.say = out, say
        self._bpy = self._render = None

    def start(self):
        if self._bpy is None:
            if "bpy" in sys.modules:
                raise DemoError("bpy was imported before BLENDER_USER_RESOURCES could be set")
            # Before the first `import bpy`: Blender reads its user folders once, at start-up.
            os.environ["BLENDER_USER_RESOURCES"] = str(self.out / ".blender_user")
            self.say("build the extension (linux-x64)")
            zip_path = build_extension(self.out)
            self.say("start Blender (import bpy)")
            bpy = importlib.import_module("bpy")
            self.say(f"install {zip_path.name}")
            self._render = install_extension(bpy, zip_path)
            self._bpy = bpy
        return self._bpy, self._render


class Studies:
    """The study stages, run by ``jobs`` spawned worker processes while this process runs the
    Blender stages (``jobs=0``: each study here, at once, in the order submitted). A study's
    result and time come back in the order submitted (`results`)."""

    def __init__(self, out: Path, stages, *, jobs: int, start: float):
        self.out, self.stages, self.start = out, stages, start
        self.jobs = max(0, int(jobs))
        # per study: [its future, or (result, timing) once known; a section?; time counted?]
        self.pending = []
        self.executor = None
        if self.jobs:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self.executor = ProcessPoolExecutor(
                max_workers=self.jobs, mp_context=multiprocessing.get_context("spawn"),
                initializer=one_thread)

    def submit(self, name: str, title: str, fn, *, inputs=(), params=None,
               section: bool = True) -> int:
        """Queue a study; returns its handle for `result`. ``section``: its result is one of
        the report's sections (returned by `results`); else an input of a Blender stage."""
        from skel_study.stages import run_stage

        args = (self.out, self.stages.code, self.start, name, title, fn)
        kwargs = dict(params=dict(params or {}), inputs=list(inputs), bar=LineBar)
        if self.executor is None:
            kwargs["bar"] = Bar
            try:
                item = run_stage(*args, **kwargs)
            except RuntimeError as exc:
                raise DemoError(str(exc)) from None
        else:
            item = self.executor.submit(run_stage, *args, **kwargs)
        self.pending.append([item, section, False])
        return len(self.pending) - 1

    def result(self, handle: int):
        """One study's result, waiting for it; its time joins the stages' once."""
        entry = self.pending[handle]
        item, _, counted = entry
        if self.executor is not None and not isinstance(item, tuple):
            try:
                item = entry[0] = item.result()
            except RuntimeError as exc:
                raise DemoError(str(exc)) from None
        result, timing = item
        if not counted:
            self.stages.timings.append(tuple(timing))
            entry[2] = True
        return result

    def results(self) -> list:
        """The sections' results, in the order submitted (every study waited for)."""
        done = [(self.result(handle), section)
                for handle, (_, section, _) in enumerate(self.pending)]
        self.cancel()
        return [result for result, section in done if section]

    def cancel(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)
            self.executor = None


def relative(out: Path, *paths: Path) -> list[str]:
    return [str(Path(p).relative_to(out)) for p in paths]


def skel_command(say, log: Path, *args) -> None:
    """Run ``skel ARGS`` as a user does (this Python's skel), its output into ``log``."""
    say("skel " + " ".join(str(a) for a in args))
    with open(log, "a", encoding="utf-8") as handle:
        run = subprocess.run([sys.executable, "-c", "import sys; from skel.cli import main; "
                              "sys.exit(main())", *map(str, args)], stdout=handle,
                             stderr=subprocess.STDOUT)
    if run.returncode != 0:
        raise DemoError(f"skel {args[0]} failed (exit {run.returncode}); see {log}")


def knee_files(out: Path, progress=None) -> dict:
    """The knee flexion video's input made the way a user makes it: the sample's own files
    (a knee MRI with gadolinium markers and a C3D whose labels are in another order), then
    `skel mri` and `skel chain` on them, into out/knee_flexion. A study (it needs no Blender),
    so it runs in a worker while the Blender stages before its video run here."""
    import shutil

    from skel.synth.samples import KNEE_SAMPLE_SEGMENTS, write_knee_sample

    folder = out / "knee_flexion"
    if folder.exists():                    # the demo's own output of an earlier run
        shutil.rmtree(folder)

    def say(text: str) -> None:
        print(f"           knee_flexion: {text}", flush=True)

    say("write the subject's files: subject.nii.gz (16 gadolinium markers), template, "
        "trial.c3d (skel.synth.samples.write_knee_sample)")
    paths = write_knee_sample(folder)
    log = folder / "commands.log"
    skel_command(say, log, "mri", paths["subject"], "--template-scan", paths["template"],
                 "--template-labels", paths["template_labels"], "--out", folder / "mri")
    if progress is not None:
        progress(1, 2)
    chains = folder / "CHAINS.npz"
    segments = [a for seg, names in KNEE_SAMPLE_SEGMENTS.items()
                for a in ("--segment", f"{seg}={','.join(names)}")]
    skel_command(say, log, "chain", paths["trial"], "--mri", folder / "mri", *segments,
                 "--out", chains)
    if progress is not None:
        progress(2, 2)
    return {"outputs": relative(out, folder, chains), "chains": relative(out, chains)[0]}


def make_figure_video(blender: Blender, say, name: str, out: Path, knee=None) -> dict:
    """One of the figures' videos through the installed add-on's batch renderer (the code
    `skel render` runs); ``knee()`` gives `knee_files`' result (the knee flexion video's)."""
    from types import SimpleNamespace

    bpy, _ = blender.start()
    batch = importlib.import_module(f"{ADDON}.skel_addon.batch")
    folder = out / "videos"
    folder.mkdir(parents=True, exist_ok=True)
    video = folder / f"{name}.mp4"
    cache = out / "cache"
    if name == "knee_flexion":
        source, truth = out / knee()["chains"], None
    else:
        # The sample data come from the checkout's core (the generators the extension ships).
        from skel.synth.samples import sample_files

        say("reconstruct from tracks (skel.pipeline.shapes)")
        source, truth = sample_files(name, cache, overwrite=True)
    args = SimpleNamespace(scene=str(source), out=video, engine="workbench",
                           views="anterior,lateral", frames=None, size="640x480", method=None,
                           truth=truth, cache=cache, no_blend=False, overwrite=True)
    log = video.with_suffix(".log")
    say(f"build, save {video.stem}.blend, render {video.name}")
    try:
        with output_to(log):
            batch.run(args, bpy)
    except RuntimeError as exc:
        raise DemoError(f"rendering {video.name} failed ({exc}); see {log}") from None
    except Exception as exc:
        if type(exc).__name__ != "SkelError":   # the extension's own copy of the class
            raise
        raise DemoError(" ".join(str(exc).split())) from None
    still = video.with_suffix(".png")
    report = check_video(video, still)
    say(f"{video.name}: {report}")
    outputs = [video, video.with_suffix(".blend"), still, source]
    return {"outputs": relative(out, *outputs + ([truth] if truth else [])),
            "still": relative(out, still)[0], "check": report}


def make_rig_render(blender: Blender, say, out: Path) -> dict:
    """The shoe and the checkerboard rendered by the installed add-on's rig renderer from the
    calibrated cameras of `skel_study.study.rig.scene` (one PNG folder per camera and pass,
    and the .blend); the report's section works on the images alone."""
    import shutil

    from skel_study.study import rig as study_rig

    say("make the scene (skel.synth.rig_video)")
    rig = study_rig.scene()
    folder = out / "rig"
    if folder.exists():                    # the demo's own output of an earlier run
        shutil.rmtree(folder)
    bpy, _ = blender.start()
    fresh_scene(bpy)
    rig_render = importlib.import_module(f"{ADDON}.skel_addon.rig_render")
    scene = rig_render.build(rig)
    n = len(rig.cameras)
    say(f"render {len(rig.T_lab_board)} board images and {len(rig.coeffs)} shoe frames from "
        f"each of {n} cameras (Workbench)")
    with output_to(out / "rig.log") as terminal:
        rig_render.render(scene, folder, n_board=len(rig.T_lab_board),
                          n_frames=len(rig.coeffs), progress=Bar("render", terminal))
    save_blend(bpy, folder / "rig.blend")
    return {"outputs": relative(out, folder)}


def knee_mri_recipe() -> dict:
    recipe = tomllib.loads((HERE / "knee_mri" / "scene.toml").read_text(encoding="utf-8"))
    if recipe["generator"] != "skel.synth.mri.knee_phantom":
        raise DemoError(f"knee_mri: unknown generator {recipe['generator']!r}")
    return recipe


def make_knee_mri(blender: Blender, say, out: Path) -> dict:
    """The MRI stage: the phantom subject and template made by the recipe, segmented through
    the installed add-on's *Segment Knee MRI* operator (core's pipeline), and the .blend with
    the meshes. The report's section scores it (`skel_study.study.mri.phantom`)."""
    import shutil

    from skel.io import write_volume
    from skel.synth.mri import knee_phantom

    recipe = knee_mri_recipe()
    folder = out / "knee_mri"
    folder.mkdir(parents=True, exist_ok=True)
    say("generate the phantom subject and template (skel.synth.mri)")
    subject = knee_phantom(seed=recipe["subject_seed"], variant="subject", scale=recipe["scale"])
    template = knee_phantom(seed=recipe["template_seed"], variant="template",
                            scale=recipe["scale"])
    for name, volume in (("subject.nii.gz", subject.volume),
                         ("truth_labels.nii.gz", subject.labels),
                         ("template.nii.gz", template.volume),
                         ("template_labels.nii.gz", template.labels)):
        write_volume(folder / name, volume, overwrite=True)
    segmentation = folder / "segmentation"
    if segmentation.exists():              # the demo's own output of an earlier run
        shutil.rmtree(segmentation)
    bpy, _ = blender.start()
    fresh_scene(bpy)
    settings = bpy.context.scene.skel
    settings.mri_subject = str(folder / "subject.nii.gz")
    settings.mri_template_scan = str(folder / "template.nii.gz")
    settings.mri_template_labels = str(folder / "template_labels.nii.gz")
    settings.mri_out = str(segmentation)
    say("segment with skel.run_mri (registration, bones, cartilage)")
    try:
        bpy.ops.skel.run_mri()
    except RuntimeError as exc:       # the operator's error report
        raise DemoError(str(exc).strip()) from None
    blend = folder / "scene.blend"
    save_blend(bpy, blend)
    return {"outputs": relative(out, segmentation, blend, folder / "subject.nii.gz",
                                folder / "truth_labels.nii.gz")}


def scene_recipe(name: str) -> dict:
    return tomllib.loads((HERE / name / "scene.toml").read_text(encoding="utf-8"))


def make_scene(blender: Blender, say, name: str, out: Path) -> dict:
    """A marker scene: its trial (generated, or the real file), imported with the add-on's
    operator, a .blend and a short Workbench MP4 with one frame as PNG."""
    recipe = scene_recipe(name)
    spec = recipe.get("render", {})
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    outputs = []
    if "data" in recipe:
        source = data_root() / recipe["data"]
    else:
        say(f"generate the trial ({recipe['generator']})")
        source = generate_trial(recipe, folder / "trial.c3d")
        outputs.append(source)
    bpy, render = blender.start()
    fresh_scene(bpy)
    scene_obj = bpy.context.scene
    say(f"import {source.name} with skel.import_markers")
    collection = import_markers(bpy, source, spec.get("marker_size_m", 0.01))
    rate = scene_obj.render.fps / scene_obj.render.fps_base
    first = scene_obj.frame_start
    last = min(scene_obj.frame_end, first + round(spec.get("seconds", 2.0) * rate) - 1)
    video = folder / "markers.mp4"
    render.add_marker_spheres(collection, radius=spec.get("marker_size_m", 0.01))
    # Framed for the frames of the video (a whole trial may wander far wider).
    frames = list(range(first, last + 1, max(1, (last - first) // 40))) + [last]
    points = render.marker_points(scene_obj, collection, frames)
    render.frame_camera(scene_obj, points, direction=spec.get("view", (0.35, -1.0, 0.3)))
    scene_obj.frame_set(first)
    # Before saving: whoever opens the .blend and renders gets this same video.
    render.setup_workbench_video(scene_obj, str(video))
    blend = folder / "scene.blend"
    save_blend(bpy, blend)
    say(f"render frames {first}-{last} ({spec.get('seconds', 2.0):g} s) to MP4")
    render_video(render, scene_obj, video, first, last)
    still = video.with_suffix(".png")
    report = check_video(video, still)
    say(f"{video.name}: {report}")
    return {"outputs": relative(out, *outputs, blend, video, still),
            "still": relative(out, still)[0], "check": report}


def videos_section(out: Path, stills: dict) -> dict:
    from skel_study.study import section

    text = ("One frame (the middle one) of each video the demo rendered headless with the "
            "add-on's Workbench settings, 640x480: the knee flexing in the tibia's frame, from "
            "an anterior and a lateral view side by side (the paper's Figure 3), made from a "
            "subject's files on disk (a knee MRI with 16 gadolinium markers and a C3D trial "
            "whose labels are in another order) by `skel mri` and `skel chain` (commands in "
            "`knee_flexion/commands.log`); the shoe, torso "
            "and face reconstructions in blue over their ground truth in red (Figures 5-8); the "
            "two marker scenes. Each video has its .blend beside it.")
    figures = [{"path": path, "caption": f"{name}: a frame of `{Path(path).with_suffix('.mp4')}`"}
               for name, path in stills.items()]
    return section("videos", "Videos rendered by Blender", text, figures=figures)


def preface(out: Path, root: Path) -> str:
    import platform

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip() or "unknown"
    return (f"Made by `make demo` on {time.strftime('%Y-%m-%d %H:%M %Z')}, Skel at commit "
            f"`{commit}`, Python {platform.python_version()} on {platform.machine()} with "
            f"{os.cpu_count()} CPUs; real data from `{root}`"
            f"{'' if root.is_dir() else ' (not found: the real-data sections say so)'}. "
            "The paper's numbers are those of Alexander, Bregler and Andriacchi, *Non-rigid "
            "modelling of body segments for improved skeletal motion estimation* (CMES 2003). "
            f"Every output is under `{out}`.")


DESCRIPTION = ("Run every stage on the sample scenes and on the real data in ../shared/data (or "
               "SKEL_DATA): MRI -> meshes, markers -> corrected bone motion and knee angles, "
               "video -> tracks -> 3D shapes, Blender videos; write OUT/report.html and "
               "OUT/report.md with the paper's Tables 2-4. Stages that are up to date in OUT "
               "are reused. Needs a Skel checkout (it builds the extension with build.py) and "
               "the bpy module.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("out"), metavar="DIR",
                        help="output folder (default: out)")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), metavar="N",
                        help="worker processes that run the studies while this one runs the "
                        "Blender stages (default: up to 2, one per core; 0 runs everything "
                        "here, one stage after another)")


def add_command(commands) -> None:
    """`skel demo`: the entry point of group "skel.commands" (pyproject.toml). The demo runs
    in a Python of its own, which imports bpy only after choosing Blender's user folder."""
    demo = commands.add_parser("demo", help="the whole study on the sample scenes and real "
                               "data, with a report", description=DESCRIPTION)
    add_arguments(demo)
    demo.set_defaults(func=_run_demo)


def _run_demo(args) -> int:
    # The demo prints from a Python of its own: --quiet and --json silence it there.
    code = subprocess.run([sys.executable, "-m", "skel_study.demo", "--out", str(args.out),
                           "--jobs", str(args.jobs)],
                          stdout=subprocess.DEVNULL if args.quiet or args.json else None).returncode
    args.report.update(outputs=[str(args.out / "report.html"), str(args.out / "report.md")])
    return code


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="skel demo", description=DESCRIPTION)
    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.jobs < 0:
        parser.error(f"--jobs: expected 0 or more worker processes, got {args.jobs}")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    import skel
    from skel.errors import SkelError
    from skel_study.report import stage_table, write_report
    from skel_study.stages import Stages, code_digest
    from skel_study.study import markers as study_markers
    from skel_study.study import mri as study_mri
    from skel_study.study import video as study_video

    if not (ROOT / "build.py").is_file() or not (ROOT / "skel_addon").is_dir():
        print(f"skel demo: error: needs a Skel checkout: {ROOT / 'build.py'} builds the Blender "
              "extension it installs, and it is not there", file=sys.stderr)
        return 2
    clock, start_epoch = time.perf_counter(), time.time()

    def say(text: str) -> None:
        print(f"[{time.perf_counter() - clock:6.1f}s] {text}", flush=True)

    def sub(text: str) -> None:
        print(f"           {text}", flush=True)

    # A stage is up to date when its parameters, inputs and Skel's code are unchanged.
    stages = Stages(out, code=code_digest([Path(skel.__file__).parent, ROOT / "skel_addon", HERE]))
    blender = Blender(out, sub)
    root = data_root()
    sections, stills, produced = [], {}, []

    # The studies run in worker processes beside the Blender stages (which need this one, the
    # process that imported bpy), longest first; each study is one core's work.
    pool = Studies(out, stages, jobs=args.jobs, start=start_epoch)

    def study(name, title, fn, inputs=(), **params):
        pool.submit(name, title, fn, inputs=inputs, params=params)

    try:
        # first, as a Blender stage waits for it
        knee = pool.submit("knee_files", "knee flexion video's input: the subject's files, "
                           "skel mri, skel chain", knee_files, section=False)
        study("mri_dess", "real knee MRI (DESS): segment, contours, thickness maps",
              study_mri.real_dess, inputs=[root / "knee_mri_dess", root / "knee_labels_oai"],
              data_root=root)
        study("k_curves", "error against K: shoe, torso, face and the standard sequences",
              study_video.k_curves, inputs=[root / "nrsfm"], data_root=root)
        study("table3", "Table 3: 20 gait data sets with skin artefact, every method",
              study_markers.table3)
        study("video", "video -> tracks -> 3D shapes (the shoe)", study_video.video_to_shapes)
        study("sta_pins", "real skin artefact with bone pins (ISB STA): every method",
              study_markers.sta_pins, inputs=[root / "sta_isb"], data_root=root)
        study("table4", "Table 4: the shoe from calibrated cameras", study_video.table4)
        study("table2", "Table 2: the face from two uncalibrated cameras", study_video.table2)
        study("knee_angles", "knee angles over the gait cycle through the Table 1 chain",
              study_markers.knee_angles)
        produced += stages.run(
            "knee_mri", "knee MRI phantom: segment with the add-on's Segment Knee MRI",
            lambda: make_knee_mri(blender, sub, out), params=knee_mri_recipe(),
            announce=say)["outputs"]
        study("mri_phantom", "knee MRI phantom: score, contours, thickness maps",
              study_mri.phantom, inputs=[out / "knee_mri"], folder=out / "knee_mri")
        # the rig next, so that its Table 4 runs in a worker beside the remaining Blender stages
        from skel_study.study import rig as study_rig

        produced += stages.run("rig_render", "shoe and board rendered by Blender from "
                               f"{study_rig.RIG['cameras']} calibrated cameras",
                               lambda: make_rig_render(blender, sub, out),
                               params=study_rig.RIG, announce=say)["outputs"]
        study("table4_rendered", "Table 4 end to end on the rendered rig: calibrate, track, "
              "match, triangulate, factorise", study_rig.table4_rendered,
              inputs=[out / "rig"], folder=out / "rig", **study_rig.RIG)
        for name in SCENES:
            recipe = scene_recipe(name)
            if "data" in recipe and not (root / recipe["data"]).is_file():
                say(f"{name}: skipped, {root / recipe['data']} not found (set SKEL_DATA)")
                continue
            inputs = [root / recipe["data"]] if "data" in recipe else []
            result = stages.run(name, f"{name}: import with the add-on, render markers.mp4",
                                lambda: make_scene(blender, sub, name, out), params=recipe,
                                inputs=inputs, announce=say)
            stills[name] = result["still"]
            produced += result["outputs"]
        for name in VIDEOS:
            result = stages.run(f"video_{name}", f"{name}: build the scene, render {name}.mp4",
                                lambda: make_figure_video(
                                    blender, sub, name, out, knee=lambda: pool.result(knee)),
                                announce=say)
            stills[name] = result["still"]
            produced += result["outputs"]
        sections += pool.results()
    except (DemoError, SkelError) as exc:
        pool.cancel()
        print(f"skel demo: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except BaseException:
        pool.cancel()
        raise
    sections.append(videos_section(out, {n: stills[n] for n in VIDEOS + SCENES if n in stills}))
    from skel_study.study import section

    side = (f" The studies ran in {pool.jobs} worker process(es) while this one ran the "
            "Blender stages, so the stages' times add up to more than the run's wall clock."
            if pool.jobs else "")
    sections.append(section("stages", "Time of each stage",
                            "Wall-clock seconds on this machine. A stage whose parameters, "
                            "inputs and code had not changed since an earlier run was reused."
                            + side, tables=[stage_table(stages.timings,
                                                        wall=time.perf_counter() - clock)]))
    sections.sort(key=lambda s: REPORT_ORDER.index(s["id"]) if s["id"] in REPORT_ORDER
                  else len(REPORT_ORDER))
    md, html = write_report(out, sections, title="Skel: the paper's study on Skel's scenes",
                            preface=preface(out, root))
    total = time.perf_counter() - clock
    print(f"\nstages ({pool.jobs} worker process(es) beside Blender's):")
    for title, seconds, reused in stages.timings:
        print(f"  {seconds:7.1f} s  {'(reused) ' if reused else ''}{title}")
    print(f"  {total:7.1f} s  this run\noutputs:")
    for path in produced + [p for s in sections for p in s.get("outputs", [])]:
        print(f"  {out / path}")
    for path in (md, html):
        print(f"  {path}  ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

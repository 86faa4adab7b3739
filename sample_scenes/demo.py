"""The sample scenes end to end, through the installed Blender extension, headless.

    .venv/bin/python sample_scenes/demo.py --out out

First the knee MRI: a phantom subject and template (sample_scenes/knee_mri), segmented by the
add-on's Segment Knee MRI operator, scored against the phantom's labels, with a contours PNG.
For each marker scene: make (or find) the marker file, import it with the add-on's operator,
save a .blend, and render a short Workbench MP4. Then the figures' videos, with the add-on's
`skel render` code: out/videos/knee_flexion.mp4 (the Table 1 chains of a flexing knee in the
tibia's frame, anterior and lateral views side by side, Figure 3) and shoe.mp4, torso.mp4,
face.mp4 (reconstructions in blue over their ground truth in red, Figures 5-8), each with its
.blend and one frame as PNG; their sample data are cached in out/cache. The extension is built
and installed exactly as a user gets it (build.py zip -> Blender's own installer), into
out/.blender_user so the user's own Blender set-up is never touched. Running it again rebuilds
and overwrites the outputs.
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

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
ADDON = "bl_ext.user_default.skel"
# The scenes this demo knows how to make, in order: a marker recipe each.
SCENES = ("knee_markers", "pyomeca_box")
# The figures' videos (skel render's sample scenes), in order.
VIDEOS = ("knee_flexion", "shoe", "torso", "face")


class DemoError(Exception):
    """A stage failed; the message is one line for the user."""


class Stages:
    """Progress lines per stage, and their timings for the summary."""

    def __init__(self):
        self.timings: list[tuple[str, float]] = []
        self.outputs: list[Path] = []
        self.start = time.perf_counter()

    def run(self, title: str, fn, *args, **kwargs):
        print(f"[{time.perf_counter() - self.start:6.1f}s] {title} ...", flush=True)
        t0 = time.perf_counter()
        result = fn(*args, **kwargs)
        self.timings.append((title, time.perf_counter() - t0))
        return result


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
    """Run the recipe's core.synth generator and write its markers to ``path`` (C3D)."""
    from core.io import write_markers

    dotted = recipe["generator"]
    module_name, _, func_name = dotted.rpartition(".")
    if not module_name.startswith("core.synth."):
        raise DemoError(f"generator {dotted!r}: only core.synth generators are allowed")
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
    """Send this process's stdout and stderr (Blender's C code too) to ``log`` for a while."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(log, "w") as fh:
        os.dup2(fh.fileno(), 1)
        os.dup2(fh.fileno(), 2)
        try:
            yield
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


def make_figure_video(bpy, stages: Stages, name: str, out: Path) -> None:
    """One of the figures' videos through the installed add-on's batch renderer."""
    from types import SimpleNamespace

    batch = importlib.import_module(f"{ADDON}.skel_addon.batch")
    folder = out / "videos"
    folder.mkdir(parents=True, exist_ok=True)
    video = folder / f"{name}.mp4"
    cache = out / "cache"
    # The sample data come from the checkout's core (core.synth is not in the extension).
    from core.pipeline.samples import sample_files

    what = "chains of every correction method (core.pipeline.chains)" if name == "knee_flexion" \
        else "reconstruct from tracks (core.pipeline.shapes)"
    source, truth = stages.run(f"{name}: {what}", sample_files, name, cache)
    args = SimpleNamespace(scene=str(source), out=video, engine="workbench",
                           views="anterior,lateral", frames=None, size="640x480", method=None,
                           truth=truth, cache=cache, no_blend=False, overwrite=True)
    log = video.with_suffix(".log")

    def render():
        try:
            with output_to(log):
                batch.run(args, bpy)
        except Exception as exc:
            if type(exc).__name__ != "SkelError":   # the extension's own copy of the class
                raise
            raise DemoError(" ".join(str(exc).split())) from None

    try:
        stages.run(f"{name}: build, save {video.stem}.blend, render {video.name}", render)
    except RuntimeError as exc:
        raise DemoError(f"rendering {video.name} failed ({exc}); see {log}") from None
    report = stages.run(f"{name}: check {video.name}", check_video, video,
                        video.with_suffix(".png"))
    print(f"  {video}: {report}", flush=True)
    stages.outputs += [video, video.with_suffix(".blend"), video.with_suffix(".png")]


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


def make_knee_mri(bpy, stages: Stages, out: Path) -> None:
    """The MRI stage: the phantom subject and template made by the recipe, segmented through
    the installed add-on's *Segment Knee MRI* operator (core's pipeline), scored against the
    phantom's own labels, a contours figure and the .blend with the meshes."""
    import shutil

    import numpy as np

    from core.io import read_volume, write_volume
    from core.pipeline.figures import contours

    recipe = tomllib.loads((HERE / "knee_mri" / "scene.toml").read_text(encoding="utf-8"))
    if recipe["generator"] != "core.synth.mri.knee_phantom":
        raise DemoError(f"knee_mri: unknown generator {recipe['generator']!r}")
    folder = out / "knee_mri"
    folder.mkdir(parents=True, exist_ok=True)

    def generate():
        from core.synth.mri import knee_phantom

        subject = knee_phantom(seed=recipe["subject_seed"], variant="subject",
                               scale=recipe["scale"])
        template = knee_phantom(seed=recipe["template_seed"], variant="template",
                                scale=recipe["scale"])
        for name, volume in (("subject.nii.gz", subject.volume),
                             ("truth_labels.nii.gz", subject.labels),
                             ("template.nii.gz", template.volume),
                             ("template_labels.nii.gz", template.labels)):
            write_volume(folder / name, volume, overwrite=True)

    stages.run("knee_mri: generate the phantom subject and template (core.synth.mri)", generate)
    segmentation = folder / "segmentation"
    if segmentation.exists():              # the demo's own output of an earlier run
        shutil.rmtree(segmentation)
    fresh_scene(bpy)
    settings = bpy.context.scene.skel
    settings.mri_subject = str(folder / "subject.nii.gz")
    settings.mri_template_scan = str(folder / "template.nii.gz")
    settings.mri_template_labels = str(folder / "template_labels.nii.gz")
    settings.mri_out = str(segmentation)

    def segment():
        try:
            bpy.ops.skel.run_mri()
        except RuntimeError as exc:       # the operator's error report
            raise DemoError(str(exc).strip()) from None

    stages.run("knee_mri: segment with skel.run_mri (registration, bones, cartilage)", segment)
    labels = read_volume(segmentation / "labels.nii.gz")
    truth = read_volume(folder / "truth_labels.nii.gz")
    found, true = np.asarray(labels.data), np.asarray(truth.data)
    dice = {code: 2 * np.sum((found == code) & (true == code))
            / max(np.sum(found == code) + np.sum(true == code), 1) for code in range(1, 7)}
    print("  knee_mri: Dice " + ", ".join(f"{code} {d:.3f}" for code, d in dice.items()),
          flush=True)
    figure = folder / "contours.png"
    stages.run("knee_mri: contours over sagittal slices", contours,
               read_volume(folder / "subject.nii.gz"), labels, figure)
    blend = folder / "scene.blend"
    stages.run(f"knee_mri: save {blend.name}", save_blend, bpy, blend)
    stages.outputs += [segmentation / "labels.nii.gz", segmentation / "thickness.csv",
                       figure, blend]


def make_scene(bpy, render, stages: Stages, name: str, out: Path) -> None:
    recipe = tomllib.loads((HERE / name / "scene.toml").read_text(encoding="utf-8"))
    spec = recipe.get("render", {})
    folder = out / name
    if "data" in recipe:
        source = data_root() / recipe["data"]
        if not source.is_file():
            print(f"  {name}: skipped, {source} not found (set SKEL_DATA)", flush=True)
            return
    else:
        folder.mkdir(parents=True, exist_ok=True)
        source = stages.run(f"{name}: generate trial ({recipe['generator']})",
                            generate_trial, recipe, folder / "trial.c3d")
        stages.outputs.append(source)
    folder.mkdir(parents=True, exist_ok=True)
    fresh_scene(bpy)
    scene_obj = bpy.context.scene
    collection = stages.run(f"{name}: import {source.name} with skel.import_markers",
                            import_markers, bpy, source, spec.get("marker_size_m", 0.01))
    rate = scene_obj.render.fps / scene_obj.render.fps_base
    first = scene_obj.frame_start
    last = min(scene_obj.frame_end, first + round(spec.get("seconds", 2.0) * rate) - 1)

    video = folder / "markers.mp4"

    def set_up():
        render.add_marker_spheres(collection, radius=spec.get("marker_size_m", 0.01))
        # Framed for the frames of the video (a whole trial may wander far wider).
        frames = list(range(first, last + 1, max(1, (last - first) // 40))) + [last]
        points = render.marker_points(scene_obj, collection, frames)
        render.frame_camera(scene_obj, points, direction=spec.get("view", (0.35, -1.0, 0.3)))
        scene_obj.frame_set(first)
        # Before saving: whoever opens the .blend and renders gets this same video.
        render.setup_workbench_video(scene_obj, str(video))

    stages.run(f"{name}: camera, marker spheres, Workbench settings", set_up)
    blend = folder / "scene.blend"
    stages.run(f"{name}: save {blend.name}", save_blend, bpy, blend)
    stages.outputs.append(blend)
    stages.run(f"{name}: render frames {first}-{last} ({spec.get('seconds', 2.0):g} s) to MP4",
               render_video, render, scene_obj, video, first, last)
    report = stages.run(f"{name}: check {video.name}", check_video, video)
    print(f"  {video}: {report}", flush=True)
    stages.outputs.append(video)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "out", help="output folder")
    args = parser.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages()
    try:
        from core.errors import SkelError  # the checkout's core (make venv installs it)
    except ImportError as exc:
        print(f"demo.py: error: cannot import Skel's core ({exc}); run `make venv`",
              file=sys.stderr)
        return 2
    try:
        if "bpy" in sys.modules:
            raise DemoError("bpy was imported before BLENDER_USER_RESOURCES could be set")
        # Before the first `import bpy`: Blender reads its user folders once, at start-up.
        os.environ["BLENDER_USER_RESOURCES"] = str(out / ".blender_user")
        zip_path = stages.run("build the extension (linux-x64)", build_extension, out)
        stages.outputs.append(zip_path)
        bpy = stages.run("start Blender (import bpy)", importlib.import_module, "bpy")
        render = stages.run(f"install {zip_path.name}", install_extension, bpy, zip_path)
        make_knee_mri(bpy, stages, out)
        for name in SCENES:
            make_scene(bpy, render, stages, name, out)
        for name in VIDEOS:
            make_figure_video(bpy, stages, name, out)
    except (DemoError, SkelError) as exc:
        print(f"demo.py: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    total = time.perf_counter() - stages.start
    print("\nstages:")
    for title, seconds in stages.timings:
        print(f"  {seconds:7.1f} s  {title}")
    print(f"  {total:7.1f} s  total\noutputs:")
    for path in stages.outputs:
        print(f"  {path}  ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

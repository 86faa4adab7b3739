"""Headless videos: `skel render` with the bpy module, or a full Blender in the background.

    skel render SCENE --out VIDEO.mp4 [--engine workbench|eevee|cycles]
                [--views anterior,lateral] [--frames A-B] [--size 640x480] [--overwrite]
    blender -b -P skel_addon/batch.py -- SCENE --out VIDEO.mp4 [...]

SCENE is a sample scene (``knee_flexion``, ``shoe``, ``torso``, ``face``), a CHAINS.npz (a chain
study: knee flexion in the fixed segment's frame, one view per camera side by side) or a
SHAPES.npz (a reconstruction; ``--truth SHAPES.npz`` adds its ground truth in red and aligns the
estimate onto it). The scene is built with the add-on's own scene code, saved next to the video
(VIDEO.blend) and rendered. Sample data are made by core (`skel.pipeline.chains`,
`skel.pipeline.shapes`) and cached in ``--cache`` (default: the video's folder).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

def build_parser(prog: str = "skel render") -> argparse.ArgumentParser:
    from ..core.pipeline.render_args import add_render_arguments

    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    add_render_arguments(parser)
    return parser


def _frames(text: str | None, start: int, end: int) -> tuple[int, int]:
    from ..core.errors import SkelError

    if text is None:
        return start, end
    try:
        a, _, b = text.partition("-")
        first, last = int(a), int(b or a)
    except ValueError:
        raise SkelError(f"expected A-B, got {text!r}", field="--frames") from None
    if not (start <= first <= last <= end):
        raise SkelError(f"expected frames within {start}-{end}, got {text!r}", field="--frames")
    return first, last


def _size(text: str) -> tuple[int, int]:
    from ..core.errors import SkelError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SkelError(f"expected WxH, got {text!r}", field="--size") from None
    if w < 16 or h < 16 or w % 2 or h % 2:
        raise SkelError(f"expected even sizes of at least 16 pixels, got {text!r}",
                        field="--size")
    return w, h


def sample_chains(cache: Path, *, overwrite: bool = False) -> Path:
    """CHAINS.npz of the knee flexion sample, made once into ``cache`` (needs skel.synth)."""
    from ..core.synth.samples import sample_files

    return sample_files("knee_flexion", cache, overwrite=overwrite)[0]


def build_scene(bpy, args) -> tuple[object, str]:
    """Build SCENE into a fresh file; returns ``(scene to render, kind)``."""
    from ..core.errors import SkelError
    from ..core.pipeline.render_args import SAMPLES

    cache = args.cache or args.out.parent
    source = args.scene
    truth = args.truth
    if source in SAMPLES:
        from ..core.synth.samples import sample_files

        source, truth = sample_files(source, cache)
    source = Path(source)
    if not source.is_file():
        raise SkelError(f"not a sample scene ({', '.join(SAMPLES)}) nor a file", source=source)
    bpy.ops.wm.read_homefile(use_empty=True, app_template="")
    scene = bpy.context.scene
    width, height = _size(args.size)
    from ..core.io.chains import is_study

    if source.name.endswith("CHAINS.npz") or is_study(source):
        from ..core.pipeline.chains import read_study
        from .chains import build_chain_study, chain_roots
        from .render import setup_knee_video

        study = read_study(source)
        build_chain_study(scene, study, method=args.method)
        root = chain_roots(scene)[0]
        views = [v.strip() for v in args.views.split(",") if v.strip()]
        first, last = _frames(args.frames, scene.frame_start, scene.frame_end)
        scene.frame_start, scene.frame_end = first, last
        video = setup_knee_video(scene, root, str(args.out), views=views,
                                 resolution=(width, height), engine=args.engine)
        video.frame_start, video.frame_end = first, last
        return video, "chains"
    from ..core.pipeline.shapes import align_to, read_shapes
    from .render import setup_shapes_video
    from .shapes import build_shapes

    estimate, method = read_shapes(source)
    objects = []
    collection = bpy.data.collections.new(source.stem)
    scene.collection.children.link(collection)
    if truth is not None:
        truth_shapes, _ = read_shapes(truth)
        if method != "truth":
            estimate = align_to(estimate, truth_shapes)
        objects.append(build_shapes(scene, truth_shapes, name=f"{source.stem} truth",
                                    truth=True, collection=collection).object_name)
    objects.append(build_shapes(scene, estimate, name=f"{source.stem} estimate",
                                collection=collection).object_name)
    first, last = _frames(args.frames, scene.frame_start, scene.frame_end)
    scene.frame_start, scene.frame_end = first, last
    video = setup_shapes_video(scene, [bpy.data.objects[n] for n in objects], str(args.out),
                               resolution=(width, height), engine=args.engine)
    return video, "shapes"


def run(args, bpy=None) -> int:
    """Build, save and render; the video is written under a temporary name and renamed."""
    import os
    import time

    from ..core.errors import SkelError
    from ..core.io.atomic import atomic_path

    if bpy is None:
        import bpy
    out = Path(args.out)
    if out.suffix.lower() != ".mp4":
        raise SkelError(f"expected a .mp4 output, got {out.suffix or '(none)'!r}", source=out)
    blend = out.with_suffix(".blend")
    for path in (out,) + (() if args.no_blend else (blend,)):
        if path.exists() and not args.overwrite:
            raise SkelError("exists already; pass --overwrite to replace it", source=path)
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with atomic_path(out, overwrite=args.overwrite) as tmp:
        args.out = Path(tmp)
        video, kind = build_scene(bpy, args)
        built = time.perf_counter() - t0
        video.render.filepath = str(tmp)
        if not args.no_blend:
            video.render.filepath = str(out)   # whoever renders the .blend writes the video
            with atomic_path(blend, overwrite=args.overwrite) as tmp_blend:
                bpy.context.preferences.filepaths.save_version = 0
                bpy.ops.wm.save_as_mainfile(filepath=str(tmp_blend), copy=True)
            video.render.filepath = str(tmp)
        t1 = time.perf_counter()
        bpy.ops.render.render(animation=True, scene=video.name)
        rendered = time.perf_counter() - t1
        if not os.path.isfile(tmp) or os.path.getsize(tmp) == 0:
            raise SkelError("the render wrote no video", source=out)
    n = video.frame_end - video.frame_start + 1
    print(f"wrote {out}: {n} frames, {video.render.resolution_x}x{video.render.resolution_y}, "
          f"{args.engine}; built in {built:.1f} s, rendered in {rendered:.1f} s "
          f"({n / rendered:.2g} frames/s)" + ("" if args.no_blend else f"; saved {blend}"))
    return 0


def main(argv=None) -> int:
    """``blender -b -P batch.py -- ARGS``: everything after ``--`` is ours."""
    from ..core.errors import SkelError

    argv = sys.argv[sys.argv.index("--") + 1:] if argv is None and "--" in sys.argv else argv
    args = build_parser("blender -b -P skel_addon/batch.py --").parse_args(argv)
    try:
        return run(args)
    except SkelError as exc:
        print(f"skel render: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


def _as_script() -> int:
    # Run by `blender -P`: no package, so load the folder above as one (this file's own copy
    # of Skel, whichever Blender runs it) and call main() there.
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location(
        "skel_batch", root / "__init__.py", submodule_search_locations=[str(root)])
    package = importlib.util.module_from_spec(spec)
    sys.modules["skel_batch"] = package
    spec.loader.exec_module(package)
    from importlib import import_module

    return import_module("skel_batch.skel_addon.batch").main()


if __name__ == "__main__" and not __package__:
    code = _as_script()
    if code:
        sys.exit(code)

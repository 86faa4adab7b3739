"""The arguments of `skel render` (core/cli.py) and of skel_addon/batch.py, defined once.

No bpy here: the command line lists its options without Blender.
"""

from __future__ import annotations

import argparse
from pathlib import Path

SAMPLES = ("knee_flexion", "shoe", "torso", "face")


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", metavar="SCENE",
                        help=f"a sample ({', '.join(SAMPLES)}), a CHAINS.npz or a SHAPES.npz")
    parser.add_argument("--out", type=Path, required=True, metavar="VIDEO.mp4")
    parser.add_argument("--engine", default="workbench",
                        choices=["workbench", "eevee", "cycles"])
    parser.add_argument("--views", default="anterior,lateral", metavar="V1,V2",
                        help="cameras of a chain video, side by side (anterior, lateral, "
                             "medial, posterior)")
    parser.add_argument("--frames", default=None, metavar="A-B",
                        help="frames to render (default: all), counted from 1")
    parser.add_argument("--size", default="640x480", metavar="WxH",
                        help="size of each view in pixels (default 640x480)")
    parser.add_argument("--method", default=None,
                        help="correction method shown by a chain video (default: the first)")
    parser.add_argument("--truth", type=Path, default=None, metavar="SHAPES.npz",
                        help="ground truth of a SHAPES.npz scene")
    parser.add_argument("--cache", type=Path, default=None, metavar="DIR",
                        help="where sample data are kept (default: the video's folder)")
    parser.add_argument("--no-blend", action="store_true", help="do not save VIDEO.blend")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")

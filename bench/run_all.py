"""Run every bench/bench_*.py in turn; each prints a table and writes bench/results/*.json.

Includes bench_mocap_global (thigh + shank with a knee model against the STA pins; it reuses
bench_mocap_sta's methods and error definitions). `python bench/run_all.py mocap_global` runs it
alone. bench_track (video tracking on rendered scenes, plain LK against the rank-constrained
tracker, end to end through nrsfm, speed) takes 10-20 minutes a seed on the shared machine (three
seeds by default): `python bench/run_all.py track`.
bench_speed (the demo, the test suite, the tracker, `skel mri` and `skel nrsfm --basis auto`,
each in a Python of its own; `--before CHECKOUT` measures another checkout too) takes about 20
minutes: `python bench/run_all.py speed`, or `python bench/bench_speed.py --parts mri,track`.
bench_track_render (the torso and face rendered by Blender Cycles, tracked beside the rasterised
videos) takes 15-18 minutes on the shared machine: `python bench/run_all.py track_render`.
"""

from __future__ import annotations

import runpy
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    sys.path.insert(0, str(HERE))  # so that each benchmark can `import common`
    only = sys.argv[1:]
    for script in sorted(HERE.glob("bench_*.py")):
        if only and script.stem.removeprefix("bench_") not in only:
            continue
        start = time.perf_counter()
        print(f"## {script.stem}", flush=True)
        runpy.run_path(str(script), run_name="__main__")
        print(f"({script.stem}: {time.perf_counter() - start:.1f} s)\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

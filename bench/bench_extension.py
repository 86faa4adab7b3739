"""The extension zips: what each platform's download weighs, and what makes it up.

Builds every platform with build.py (its wheel cache in build/wheels; the first build
downloads them) into a temporary folder and validates each zip with Blender's own tool.
"""

from __future__ import annotations

import importlib.util
import tempfile
import time
import zipfile
from pathlib import Path

from common import report

ROOT = Path(__file__).resolve().parents[1]


def _build_module():
    spec = importlib.util.spec_from_file_location("skel_build", ROOT / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    build = _build_module()
    platforms = list(build.PLATFORM_TAGS)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        zips = build.build(Path(tmp), platforms)
        seconds = time.perf_counter() - start
        rows = []
        for platform, path in zip(platforms, zips):
            with zipfile.ZipFile(path) as archive:
                infos = archive.infolist()
            wheels = [i for i in infos if i.filename.startswith("wheels/")]
            biggest = max(wheels, key=lambda i: i.compress_size)
            rows.append({
                "platform": platform,
                "zip MB": path.stat().st_size / 1e6,
                "wheels": len(wheels),
                "wheels MB": sum(i.compress_size for i in wheels) / 1e6,
                "add-on code MB": sum(i.compress_size for i in infos if i not in wheels) / 1e6,
                "largest wheel": f"{biggest.filename.split('/')[1].split('-')[0]} "
                                 f"{biggest.compress_size / 1e6:.1f} MB",
            })
    report("extension", f"Extension zips, built and validated ({seconds:.0f} s)", rows,
           wheels=list(build.ADDON_WHEELS), build_seconds=seconds)


if __name__ == "__main__":
    main()

"""Build the Skel Blender extension: one zip per platform, each with its own wheels.

    .venv/bin/python build.py --out dist [--platforms linux-x64,macos-arm64,windows-x64]

Stages the add-on into build/extension/, downloads the wheels it needs into build/wheels/ (a
cache: a second build downloads nothing), writes `wheels` and `platforms` into the staged
manifest only, then builds and validates with Blender's own extension tool (the `blender_ext.py`
shipped inside the bpy wheel), so the zips are exactly what `blender --command extension build`
would make.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

# The third-party distributions the add-on's operators import inside Blender, and nothing else
# (tests/blender/test_isolated_operators.py runs every operator where only these and what
# Blender ships can be imported). Versions come from pyproject.toml, or from constraints.txt
# for those the project does not name itself, and must agree with both. numpy is never
# bundled: Blender ships its own, and a second numpy in the extension breaks other add-ons.
# Of scikit-image's own dependencies only lazy-loader is reached (core uses its exposure,
# filters, transform and measure); imageio, tifffile, pillow and networkx serve skimage.io and
# skimage.graph, which no operator calls, and trimesh only tries them. What only the CLI runs
# (OpenCV, matplotlib) stays out, with the modules that import it (blender_manifest.toml).
# packaging and typing-extensions are nibabel's. SimpleITK reads MetaImage and NRRD scans and
# registers the MRI with `--registration library`.
ADDON_WHEELS = ("ezc3d", "scipy", "scikit-image", "lazy-loader", "trimesh", "nibabel", "packaging", "typing-extensions", "pydicom", "simpleitk")  # noqa: E501

# Blender's platform names -> the pip platform tags whose wheels run there, best first.
# macOS arm64 takes the macOS 12 wheels (scipy 1.15 has none for 11); Intel Macs are supported
# by Blender 4.2-4.5.
PLATFORM_TAGS = {
    "linux-x64": ("manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"),
    "macos-arm64": ("macosx_12_0_arm64",),
    "macos-x64": ("macosx_10_13_x86_64",),
    "windows-x64": ("win_amd64",),
}
PYTHON_VERSION = "3.11"  # the Python of Blender 4.2-5.0

ROOT = Path(__file__).resolve().parent
# What the extension is made of; everything else in the checkout stays out of the zip.
PACKAGE_FILES = ("__init__.py", "blender_manifest.toml")
PACKAGE_DIRS = ("core", "skel_addon")


class BuildError(Exception):
    """A build step failed; the message is one line for the user."""


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def pinned_versions(root: Path = ROOT) -> dict[str, str]:
    """``{distribution: version}`` for ADDON_WHEELS, from the project's exact pins (pyproject.toml
    first, constraints.txt for dependencies of dependencies)."""
    if any(_canonical(n) == "numpy" for n in ADDON_WHEELS):
        raise BuildError("numpy must not be bundled: Blender ships it")
    with open(root / "pyproject.toml", "rb") as fh:
        deps = tomllib.load(fh)["project"]["dependencies"]
    pins = {}
    for spec in deps:
        m = re.fullmatch(r"\s*([A-Za-z0-9_.\-]+)\s*==\s*([^\s;,]+)\s*", spec)
        if m:
            pins[_canonical(m[1])] = m[2]
    constraints = {}
    cpath = root / "constraints.txt"
    if cpath.is_file():
        for line in cpath.read_text().splitlines():
            m = re.fullmatch(r"\s*([A-Za-z0-9_.\-]+)\s*==\s*(\S+)\s*", line.split("#")[0])
            if m:
                constraints[_canonical(m[1])] = m[2]
    versions = {}
    for name in ADDON_WHEELS:
        key = _canonical(name)
        if key not in pins and key not in constraints:
            raise BuildError(f"neither pyproject.toml nor constraints.txt pins an exact version "
                             f"of {name} ({name}==X.Y.Z)")
        if key in constraints and key in pins and constraints[key] != pins[key]:
            raise BuildError(f"{name}: pyproject.toml pins {pins[key]} but constraints.txt "
                             f"pins {constraints[key]}")
        versions[name] = pins.get(key, constraints.get(key))
    return versions


def blender_ext_tool() -> tuple[Path, Path]:
    """(blender_ext.py, Blender's tags.py), found beside the bpy module without importing it."""
    spec = importlib.util.find_spec("bpy")
    if spec is None:
        raise BuildError(f"the bpy module is not installed for {sys.executable} "
                         "(it ships Blender's extension tool); run `make venv`")
    locations = list(spec.submodule_search_locations or []) or [str(Path(spec.origin).parent)]
    for loc in locations:
        for scripts in sorted(Path(loc).glob("*/scripts")):
            tool = scripts / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
            tags = scripts / "modules" / "_bpy_internal" / "extensions" / "tags.py"
            if tool.is_file() and tags.is_file():
                return tool, tags
    raise BuildError(f"blender_ext.py not found under the bpy module at {locations}")


def stage(root: Path, dest: Path) -> None:
    """Copy the add-on's own files into ``dest`` (emptied first)."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for name in PACKAGE_FILES:
        if not (root / name).is_file():
            raise BuildError(f"{root / name} is missing")
        shutil.copy2(root / name, dest / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".*")
    for name in PACKAGE_DIRS:
        if not (root / name).is_dir():
            raise BuildError(f"{root / name}/ is missing")
        shutil.copytree(root / name, dest / name, ignore=ignore)


def _cached_wheel(folder: Path, name: str, version: str) -> Path | None:
    # Wheel file names use the distribution name with "-" as "_" (PEP 427).
    stem = re.sub(r"[-_.]+", "_", name)
    hits = sorted(p for p in folder.glob("*.whl")
                  if p.name.lower().startswith(f"{stem}-{version}-".lower()))
    return hits[0] if hits else None


def fetch_wheels(versions: dict[str, str], platforms: list[str], cache: Path) -> list[Path]:
    """One wheel per distribution and platform, from the cache or PyPI (unmodified)."""
    wheels = []
    for platform in platforms:
        folder = cache / platform
        folder.mkdir(parents=True, exist_ok=True)
        for name, version in versions.items():
            wheel = _cached_wheel(folder, name, version)
            if wheel is None:
                print(f"  downloading {name}=={version} for {platform}", flush=True)
                tags = [arg for tag in PLATFORM_TAGS[platform] for arg in ("--platform", tag)]
                cmd = [sys.executable, "-m", "pip", "download", "--quiet",
                       "--disable-pip-version-check", "--only-binary=:all:", "--no-deps",
                       "--python-version", PYTHON_VERSION, *tags, "--dest", str(folder),
                       f"{name}=={version}"]
                run = subprocess.run(cmd, capture_output=True, text=True)
                wheel = _cached_wheel(folder, name, version)
                if run.returncode != 0 or wheel is None:
                    reason = _last_line(run.stderr or run.stdout) or "no wheel was saved"
                    raise BuildError(f"pip download {name}=={version} for {platform} "
                                     f"({', '.join(PLATFORM_TAGS[platform])}) failed: {reason}")
            else:
                print(f"  cached {wheel.name}", flush=True)
            wheels.append(wheel)
    return wheels


def write_staged_manifest(manifest: Path, wheels: list[str], platforms: list[str]) -> None:
    """Add ``wheels`` and ``platforms`` as top-level keys of the staged manifest."""
    lines = manifest.read_text(encoding="utf-8").splitlines(keepends=True)
    # Top-level keys must come before the first [table] header, or TOML files them under it.
    first_table = next((i for i, line in enumerate(lines) if line.lstrip().startswith("[")),
                       len(lines))
    quoted = lambda items: "[" + ", ".join(f'"{s}"' for s in items) + "]"  # noqa: E731
    added = ["# Written by build.py for this build only.\n",
             f"platforms = {quoted(platforms)}\n", f"wheels = {quoted(wheels)}\n", "\n"]
    manifest.write_text("".join(lines[:first_table] + added + lines[first_table:]),
                        encoding="utf-8")
    data = tomllib.loads(manifest.read_text(encoding="utf-8"))
    if data.get("wheels") != wheels or data.get("platforms") != platforms:
        raise BuildError(f"could not write wheels/platforms into {manifest}")


def _last_line(text: str) -> str:
    lines = [line.strip() for line in (text or "").splitlines() if line.strip()]
    return lines[-1] if lines else ""


def _run_tool(tool: Path, args: list[str], what: str) -> str:
    run = subprocess.run([sys.executable, str(tool), *args], capture_output=True, text=True)
    # The tool reports errors on stdout and sometimes still exits 0; trust neither alone.
    out = (run.stdout or "") + (run.stderr or "")
    lines = [line.strip() for line in out.splitlines() if line.strip()]
    first = next((i for i, line in enumerate(lines) if re.match(r"(error|fatal)", line, re.I)),
                 None)
    if run.returncode != 0 or first is not None:
        # The tool spreads one error over several lines; the user gets them as one.
        reason = " ".join(lines[first:]) if first is not None else _last_line(out)
        raise BuildError(f"{what} failed: {reason or f'exit status {run.returncode}'}")
    return out


def build(out: Path, platforms: list[str], *, root: Path = ROOT,
          work: Path | None = None) -> list[Path]:
    """Build and validate one zip per platform into ``out``; returns the zip paths."""
    work = root / "build" if work is None else work
    tool, tags = blender_ext_tool()
    versions = pinned_versions(root)
    work.mkdir(parents=True, exist_ok=True)
    with _exclusive(work / ".lock"):
        return _build(out, platforms, root=root, work=work, versions=versions, tool=tool,
                      tags=tags)


@contextlib.contextmanager
def _exclusive(lock: Path):
    """One build at a time per build/ folder: the demo and the Blender tests both build, and
    two builds staging into build/extension/ at once would zip each other's half-copies."""
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks; builds there are run by hand
        yield
        return
    with open(lock, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _build(out: Path, platforms: list[str], *, root: Path, work: Path, versions: dict,
           tool: Path, tags: Path) -> list[Path]:
    staged = work / "extension"
    print(f"staging the add-on in {staged}", flush=True)
    stage(root, staged)
    print("wheels: " + ", ".join(f"{n}=={v}" for n, v in versions.items()), flush=True)
    # A pure-Python wheel is the same file for every platform: listed and zipped once.
    wheels = list({w.name: w for w in fetch_wheels(versions, platforms, work / "wheels")}.values())
    (staged / "wheels").mkdir()
    for wheel in wheels:
        shutil.copy2(wheel, staged / "wheels" / wheel.name)
    write_staged_manifest(staged / "blender_manifest.toml",
                          [f"./wheels/{w.name}" for w in wheels], platforms)

    out.mkdir(parents=True, exist_ok=True)
    with open(staged / "blender_manifest.toml", "rb") as fh:
        manifest = tomllib.load(fh)
    expected = [out / f"{manifest['id']}-{manifest['version']}-{p.replace('-', '_')}.zip"
                for p in platforms]
    for path in expected:
        path.unlink(missing_ok=True)  # a stale zip must not pass for a fresh one
    print("building with Blender's extension tool", flush=True)
    # --valid-tags points at Blender's own list, as `blender --command extension build` does.
    _run_tool(tool, ["build", "--source-dir", str(staged), "--output-dir", str(out),
                     "--split-platforms", "--valid-tags", str(tags)], "blender_ext build")
    for path in expected:
        if not path.is_file():
            raise BuildError(f"blender_ext build did not write {path}")
        _run_tool(tool, ["validate", "--valid-tags", str(tags), str(path)],
                  f"blender_ext validate {path.name}")
    return expected


def _parse_platforms(text: str) -> list[str]:
    platforms = [p.strip() for p in text.split(",") if p.strip()]
    unknown = [p for p in platforms if p not in PLATFORM_TAGS]
    if unknown or not platforms:
        raise BuildError(f"unknown platform(s) {unknown or text!r}; choose from "
                         f"{', '.join(PLATFORM_TAGS)}")
    return list(dict.fromkeys(platforms))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "dist", help="folder for the zips")
    parser.add_argument("--platforms", default=",".join(PLATFORM_TAGS),
                        help="comma-separated Blender platforms (default: all of "
                             f"{', '.join(PLATFORM_TAGS)})")
    args = parser.parse_args(argv)
    try:
        zips = build(args.out.resolve(), _parse_platforms(args.platforms))
    except BuildError as exc:
        print(f"build.py: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"build.py: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    for path in zips:
        print(f"{path}  {path.stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

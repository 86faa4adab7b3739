"""The sample scenes of `skel render` as files: CHAINS.npz for knee flexion, SHAPES.npz (and its
ground truth) for the shoe, torso and face, made once into a cache folder.

They come from `core.synth`, which a Skel checkout has and the Blender extension does not ship;
without it the request fails with a SkelError that says so.
"""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import SkelError
from .render_args import SAMPLES

# The sample reconstructions' method: the one that recovers each best on its sample scene
# (normalised 3D error at 120 frames: shoe 0.39 with Bregler against 1.15 with BMM).
SAMPLE_NRSFM = {"shoe": "bregler", "torso": "bregler", "face": "bmm"}


def _synth_available() -> bool:
    import importlib.util

    return importlib.util.find_spec(f"{__package__.rpartition('.')[0]}.synth") is not None


def sample_files(name: str, cache, *, overwrite: bool = False) -> tuple[Path, Path | None]:
    """``(file to render, ground truth or None)`` of sample ``name``, made into ``cache`` unless
    it is there already."""
    if name not in SAMPLES:
        raise SkelError(f"unknown sample {name!r}; expected one of {', '.join(SAMPLES)}",
                        field="scene")
    cache = Path(cache)
    if name == "knee_flexion":
        path, truth = cache / "knee_flexion_CHAINS.npz", None
        todo = overwrite or not path.is_file()
    else:
        path, truth = cache / f"{name}_SHAPES.npz", cache / f"{name}_TRUTH.npz"
        todo = overwrite or not (path.is_file() and truth.is_file())
    if not todo:
        return path, truth
    if not _synth_available():
        raise SkelError("the sample scenes are made by core.synth, which the Blender extension "
                        "does not ship; make them with `skel render` from a Skel checkout, or "
                        "render a CHAINS.npz or SHAPES.npz file", field="scene")
    cache.mkdir(parents=True, exist_ok=True)
    if name == "knee_flexion":
        from .chains import knee_flexion_study, write_study

        write_study(path, knee_flexion_study(), overwrite=True)
        return path, None
    from .shapes import sample_reconstruction, write_shapes_npz

    method = SAMPLE_NRSFM[name]
    estimate, true_shapes, error = sample_reconstruction(name, method=method)
    write_shapes_npz(path, estimate, method=method, overwrite=True)
    write_shapes_npz(truth, true_shapes, method="truth", overwrite=True)
    print(f"{name}: reconstructed with {method}, normalised 3D error {error:.3f}",
          file=sys.stderr)
    return path, truth


__all__ = ["sample_files", "SAMPLE_NRSFM"]

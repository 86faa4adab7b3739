"""Skel: algorithms, data containers and file formats, with no Blender import.

The folder is core/; the installed package is `skel`. Imports inside are relative, so the same
files work as `skel` in a venv and as a sub-package of the installed Blender extension.
"""

from .errors import SkelError

__all__ = ["SkelError"]
__version__ = "0.1.0"

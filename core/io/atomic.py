"""Writing without loss: every output goes to a temporary file in the same folder, then is renamed.

A reader never sees a half-written file, and an interrupted write (an exception, SIGINT, SIGTERM)
leaves whatever was there before intact.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from ..errors import SkelError


@contextlib.contextmanager
def atomic_path(path, *, overwrite: bool = False):
    """Yield a temporary path beside ``path``; on success rename it to ``path``.

    Parameters
    ----------
    path : str or os.PathLike
        The final file. Its folder must exist.
    overwrite : bool
        Replace an existing file. Without it an existing file is an error, and is kept.

    The temporary name keeps the suffix of ``path`` (some libraries choose the format by it).
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise SkelError("exists already; pass overwrite=True (--overwrite) to replace it",
                        source=path)
    if not path.parent.is_dir():
        raise SkelError(f"folder {path.parent} does not exist", source=path)
    # Everything after mkstemp is inside the try: a signal raised as an exception (SIGINT,
    # SIGTERM in the CLI) at any point after the file exists still removes it.
    name = None
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                                    dir=path.parent)
        os.close(fd)
        tmp = Path(name)
        # mkstemp creates the file 0600; an output should get the permissions of any new file.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        yield tmp
        os.replace(tmp, path)
    finally:
        # On success the file was renamed away; on any failure (KeyboardInterrupt included) the
        # partial file is removed and the old output stays.
        if name is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(name)

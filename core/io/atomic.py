"""Writing without loss: every output goes to a temporary file in the same folder, then is renamed.

A reader never sees a half-written file, and an interrupted write (an exception, SIGINT, SIGTERM)
leaves whatever was there before intact.
"""

from __future__ import annotations

import contextlib
import os
import secrets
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
    # Everything is inside the try: a signal raised as an exception (SIGINT, SIGTERM in the
    # CLI) at any point after the file exists still removes it.
    name = None
    try:
        # The name is chosen before the file is made (not by mkstemp, which makes it first):
        # a signal that lands just after the file exists finds the name set, and the finally
        # below removes the file.
        while True:
            name = str(path.parent / f".{path.stem}.{secrets.token_hex(4)}.tmp{path.suffix}")
            try:
                os.close(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
                break
            except FileExistsError:     # not ours: never removed below
                name = None
        tmp = Path(name)
        # The file was made 0600; an output should get the permissions of any new file.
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

"""Stages that are not run again when their result is up to date (the demo's second run).

A stage is a function returning a JSON-able result whose ``"outputs"`` (paths relative to the
output folder) are the files it wrote. Its record, ``OUT/.stages/NAME.json``, keeps the result,
the time it took and a *key*: a SHA-256 over the stage's name, its parameters, the content of
its input files and the content of the code it runs (every ``.py`` file of the folders given).
The stage is reused when the key is the same and every output is still there; otherwise it
runs and its record is replaced (written through a temporary file, after the stage succeeded).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from skel.io.atomic import atomic_path


def _digest_file(h, path: Path) -> None:
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)


def code_digest(folders) -> str:
    """SHA-256 of every ``.py`` file under ``folders`` (names and content, in sorted order)."""
    h = hashlib.sha256()
    for folder in folders:
        folder = Path(folder)
        for path in sorted(folder.rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            h.update(str(path.relative_to(folder.parent)).encode())
            _digest_file(h, path)
    return h.hexdigest()


def stage_key(name: str, params: dict, inputs, code: str) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"name": name, "params": params, "code": code}, sort_keys=True,
                        default=str).encode())
    for path in inputs:
        path = Path(path)
        h.update(str(path).encode())
        if path.is_dir():
            for child in sorted(p for p in path.rglob("*") if p.is_file()):
                h.update(str(child.relative_to(path)).encode())
                _digest_file(h, child)
        elif path.is_file():
            _digest_file(h, path)
        else:
            h.update(b"<absent>")
    return h.hexdigest()


@dataclass
class Stages:
    """Runs stages into ``out``, reusing up-to-date ones; keeps ``(title, seconds, reused)``."""

    out: Path
    code: str = ""
    timings: list = field(default_factory=list)

    @property
    def records(self) -> Path:
        return Path(self.out) / ".stages"

    def _record(self, name: str) -> Path:
        return self.records / f"{name}.json"

    def cached(self, name: str, key: str):
        """The stored record of ``name`` if its key is ``key`` and its outputs exist."""
        path = self._record(name)
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if record.get("key") != key:
            return None
        result = record.get("result")
        outputs = result.get("outputs", []) if isinstance(result, dict) else []
        if not all((Path(self.out) / p).exists() for p in outputs):
            return None
        return record

    def run(self, name: str, title: str, fn, *, params: dict | None = None, inputs=(),
            announce=print):
        """``fn()``'s result, or the stored one when the stage is up to date."""
        key = stage_key(name, params or {}, inputs, self.code)
        record = self.cached(name, key)
        if record is not None:
            announce(f"{title}: up to date, reused ({record['seconds']:.1f} s when it ran)")
            self.timings.append((title, record["seconds"], True))
            return record["result"]
        announce(f"{title} ...")
        start = time.perf_counter()
        result = fn()
        seconds = time.perf_counter() - start
        self.timings.append((title, seconds, False))
        self.records.mkdir(parents=True, exist_ok=True)
        with atomic_path(self._record(name), overwrite=True) as tmp:
            Path(tmp).write_text(json.dumps({"key": key, "seconds": seconds, "result": result},
                                            indent=1, default=str), encoding="utf-8")
        return result


def run_stage(out, code: str, start: float, name: str, title: str, fn, *, params: dict,
              inputs=(), bar=None):
    """One stage in a worker process (`skel demo` runs its studies beside the Blender stages).

    ``fn(out, progress=bar(title), **params)`` runs through `Stages.run`, so its record is
    written and an up-to-date one reused, as in the parent; ``start`` is the parent's
    ``time.time()`` at its start, for the time stamps of the announcements. Returns
    ``(result, (title, seconds, reused))``; a failure comes back as an exception of one line
    (an exception of the worker's own type may not survive the return to the parent).
    """

    def announce(text: str) -> None:
        print(f"[{time.time() - start:6.1f}s] {text}", flush=True)

    stages = Stages(Path(out), code=code)
    progress = bar(title) if bar is not None else None
    try:
        result = stages.run(name, title, lambda: fn(out, progress=progress, **params),
                            params=params, inputs=inputs, announce=announce)
    except Exception as exc:  # noqa: BLE001 - handed to the parent as one line
        raise RuntimeError(f"{title}: {type(exc).__name__}: {' '.join(str(exc).split())}") \
            from None
    return result, stages.timings[-1]


__all__ = ["Stages", "code_digest", "stage_key", "run_stage"]

"""Shared by the benchmarks: a timer, a table printer and the JSON writer."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def best_of(fn, repeat: int = 3) -> float:
    """The shortest wall time of ``repeat`` calls, seconds (the least disturbed run)."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def table(rows: list[dict], title: str) -> str:
    """A Markdown table of ``rows`` (dicts with the same keys)."""
    keys = list(rows[0])
    fmt = [[f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys] for r in rows]
    widths = [max(len(k), *(len(row[i]) for row in fmt)) for i, k in enumerate(keys)]
    lines = [f"### {title}", "",
             "| " + " | ".join(k.ljust(w) for k, w in zip(keys, widths)) + " |",
             "| " + " | ".join("-" * w for w in widths) + " |"]
    lines += ["| " + " | ".join(c.ljust(w) for c, w in zip(row, widths)) + " |" for row in fmt]
    return "\n".join(lines)


class quiet:
    """Blender prints a line per frame from C; keep them out of the table (stdout's file
    descriptor goes to /dev/null for a while)."""

    def __enter__(self):
        sys.stdout.flush()
        self.saved = os.dup(1)
        self.null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self.null, 1)

    def __exit__(self, *exc):
        sys.stdout.flush()
        os.dup2(self.saved, 1)
        os.close(self.saved)
        os.close(self.null)


def report(name: str, title: str, rows: list[dict], **extra) -> None:
    """Print the table and write bench/results/<name>.json."""
    print(table(rows, title), end="\n\n", flush=True)
    RESULTS.mkdir(exist_ok=True)
    payload = {"benchmark": name, "title": title, "machine": platform.platform(),
               "python": platform.python_version(), "rows": rows, **extra}
    tmp = RESULTS / f".{name}.json.tmp"
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(RESULTS / f"{name}.json")

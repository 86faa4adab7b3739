"""The study that `make demo` (and `skel demo`) runs and the report shows: the paper's section 3
recomputed on Skel's scenes and on the real data in ../shared/data, one function per section.

Every section function has the form ``fn(out: Path, *, progress=None, **sizes) -> dict`` and
returns a *section*, a plain JSON-able dict that `skel_study.report` turns into Markdown and
HTML and that the demo's stage cache stores:

    {"id": "table3",                          # unique, a file-name stem
     "title": "Table 3: ...",                 # a heading of the report
     "text": "one or two paragraphs of Markdown: what was run, how it is scored, what it shows",
     "tables": [{"caption": "...", "header": ["method", "error (mm)", "paper (mm)"],
                 "rows": [["rigid (Spoor & Veldpaus)", 4.22, 6.8], ...]}],
     "figures": [{"path": "report/table3.png", "caption": "..."}],   # relative to ``out``
     "outputs": ["report/table3.png", ...]}                          # every file written

``progress(done, total)`` is called as the work advances (the demo draws a bar from it).
Numbers in rows stay numbers (float or int; ``None`` for an undefined value); the report
formats them. Figures are PNGs made with matplotlib (Agg), written with `save_figure`.
"""

from __future__ import annotations

import math
from pathlib import Path

from skel.io.atomic import atomic_path

#: Where, under the demo's output folder, the report's figures go.
FIGURES = "report"


def figure_path(out, stem: str) -> tuple[Path, str]:
    """``(absolute path, path relative to out)`` of the report figure ``stem``.png."""
    relative = f"{FIGURES}/{stem}.png"
    path = Path(out) / relative
    path.parent.mkdir(parents=True, exist_ok=True)
    return path, relative


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path) -> None:
    """A matplotlib figure to PNG through a temporary name (an existing file is replaced: the
    report's figures are the demo's own outputs); the figure is closed."""
    import matplotlib.pyplot as plt

    with atomic_path(Path(path), overwrite=True) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def plain(value):
    """NaN and infinities as None (strict JSON), numpy scalars as Python numbers."""
    if hasattr(value, "item") and not isinstance(value, (list, tuple, dict)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def section(id: str, title: str, text: str, *, tables=(), figures=(), outputs=()) -> dict:
    """A section dict (see the module's docstring), checked for the fields the report needs;
    numbers in rows become plain Python numbers, NaN becomes None."""
    tables = [{**table, "rows": [[plain(v) for v in row] for row in table["rows"]]}
              for table in tables]
    for table in tables:
        width = len(table["header"])
        bad = [row for row in table["rows"] if len(row) != width]
        if bad:
            raise ValueError(f"section {id!r}: table {table['caption']!r}: a row has "
                             f"{len(bad[0])} cells, the header {width}")
    return {"id": id, "title": title, "text": text, "tables": list(tables),
            "figures": list(figures), "outputs": sorted(set(outputs) |
                                                         {f["path"] for f in figures})}


__all__ = ["FIGURES", "figure_path", "plain", "pyplot", "save_figure", "section"]

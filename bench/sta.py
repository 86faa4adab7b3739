"""Loader of the ISB soft-tissue-artefact samples (../shared/data/sta_isb; Cereatti et al. 2017).

The loader itself lives in skel_study.study.sta_data (the report's ``sta_pins`` section uses
it too); this module only says where the benchmarks find the data.
"""

from __future__ import annotations

import os
from pathlib import Path

from skel_study.study.sta_data import StaSegment, load as _load

DATA = Path(os.environ.get("SKEL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def load(folder: Path = DATA / "sta_isb") -> list[StaSegment]:
    """Every thigh and shank segment with markers in every file, subject and trial."""
    return _load(folder)


__all__ = ["DATA", "StaSegment", "load"]

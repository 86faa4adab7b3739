"""The ISB soft-tissue-artefact samples (``<data>/sta_isb``; Cereatti et al. 2017).

The reader is `skel.io.sta`; this module names it for the study's ``sta_pins`` section and for
bench/sta.py (one loader for both).
"""

from __future__ import annotations

from skel.io.sta import StaSegment, read_sta_folder as load

__all__ = ["StaSegment", "load"]

"""Learn the packaged artefact model (core/mocap/artefact_model.json) from every pin trial.

    python bench/learn_artefact_model.py [--overwrite]

The same as ``skel learn-artefact ../shared/data/sta_isb --out core/mocap/artefact_model.json``,
with the data's source written into the file. Uses the pins of ../shared/data/sta_isb (or
SKEL_DATA) only. The benchmark's figures never use this file: bench_mocap_model learns a model
per left-out subject.
"""

from __future__ import annotations

import sys

import sta

from skel.mocap.artefact import DEFAULT_MODEL, learn_from_pins

SOURCE = {
    "data": "ISB soft tissue artefact samples (Cereatti et al. 2017, J Biomech, "
            "doi:10.1016/j.jbiomech.2017.02.004), github.com/STAOpenData/Data commit "
            "33dd5a4e6c0fe9ff0a0a5c32063f2cb518a3ba84",
    "reference": "each trial's first frame with every marker and both bones known",
    "learned_by": "bench/learn_artefact_model.py",
}


def main() -> None:
    model = learn_from_pins(sta.load(), SOURCE)
    model.save(DEFAULT_MODEL, overwrite="--overwrite" in sys.argv[1:])
    print(f"wrote {DEFAULT_MODEL} from {len(model.provenance['trials'])} trials of "
          f"{len(model.provenance['subjects'])} subjects (data: {sta.DATA})")


if __name__ == "__main__":
    main()

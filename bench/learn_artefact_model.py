"""Learn the packaged artefact model (core/mocap/artefact_model.json) from every pin trial.

    python bench/learn_artefact_model.py [--overwrite]

Uses the pins of ../shared/data/sta_isb (or SKEL_DATA) only; the file records the trials, the
subjects and the data's source. The benchmark's figures never use this file: bench_mocap_model
learns a model per left-out subject.
"""

from __future__ import annotations

import sys

import sta
from bench_mocap_global import pairs
from bench_mocap_model import side, subject

from skel.mocap.artefact import DEFAULT_MODEL, learn, slopes_from_pins


def main() -> None:
    slopes = []
    for trial, thigh, shank in pairs():
        ref = max(thigh.reference_frame(), shank.reference_frame())
        slopes.append(slopes_from_pins(thigh.xyz, shank.xyz, thigh.T_world_anat,
                                       shank.T_world_anat, ref=ref, side=side(thigh),
                                       trial=trial, subject=subject(trial)))
    model = learn(slopes, {
        "data": "ISB soft tissue artefact samples (Cereatti et al. 2017, J Biomech, "
                "doi:10.1016/j.jbiomech.2017.02.004), github.com/STAOpenData/Data commit "
                "33dd5a4e6c0fe9ff0a0a5c32063f2cb518a3ba84",
        "reference": "each trial's first frame with every marker and both pins known",
        "learned_by": "bench/learn_artefact_model.py"})
    model.save(DEFAULT_MODEL, overwrite="--overwrite" in sys.argv[1:])
    print(f"wrote {DEFAULT_MODEL} from {len(slopes)} trials of "
          f"{len(model.provenance['subjects'])} subjects (data: {sta.DATA})")


if __name__ == "__main__":
    main()

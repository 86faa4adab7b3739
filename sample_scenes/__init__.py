"""skel_study: the paper's study on Skel's sample scenes and the real data, and its report.

The demo (`skel demo`, `demo.py`), the report's sections (`study/`), the report writer, its
figures and the cache of stages. With the tests and benches, the only code besides the add-on's
sample operators that imports `skel.synth`. The scene recipes are the `*/scene.toml` folders.
"""

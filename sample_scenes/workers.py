"""Start-up of the demo's worker processes; imports nothing, so that it runs before numpy."""

import os


def one_thread() -> None:
    """Pool initializer: a worker is one core, so numerical libraries start no threads of
    their own (set before numpy is first imported in the spawned worker, so it takes effect)."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                 "ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS"):
        os.environ[name] = "1"

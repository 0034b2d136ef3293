"""The allocator: pure algorithms (``allocation``), the public API, the deadline monitor and the daemon."""
import os

# One BLAS thread. Our matrices are at most 60×60: a pool is no faster, and on a 2-core machine shared with the
# simulator its spinning threads stalled a 3 ms step (a reconfiguration: pinv and the Riccati equation) to 30 ms
# (measured in the daemon at a failure). Set before numpy loads; an explicit environment setting wins.
# Rerun's worker pool (rayon, loaded only with --rerun) likewise gets one thread.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

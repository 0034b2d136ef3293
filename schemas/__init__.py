"""The contract between the processes (``docs/design.md`` §2, §5): ``contract`` (types, enums, units, sizes),
``vehicle`` (vehicle files), ``wire`` (the one MAVLink 2 parser and encoder, over the generated codec
``mavlink_mpca`` of ``mpca.xml``) and ``keys`` (Zenoh key expressions).

Importing this package sets the numerical libraries to one thread (before numpy loads; an explicit environment
setting wins). Our matrices are at most 60×60: a pool is no faster, and on a 2-core machine shared by the
simulator and the allocator its spinning threads stalled a 3 ms step (a reconfiguration: pinv and the Riccati
equation) to 30 ms, measured in the daemon at a failure. Rerun's worker pool (rayon), left at one thread per core,
starved the allocator daemon for ~35 ms once per demo run; with one thread, never. ``mpca.service`` and
``mpca.sim_client`` import this package first.
"""
import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

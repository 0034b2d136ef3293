"""The simulator side (DESIGN.md §2-§3): truth models, flight controller, predictor, scenarios and closed loop.

Modules: ``command`` (rate command), ``actuators`` (truth actuators, Fig. 3), ``aero`` (truth aerodynamics and
identification, eq. 1-4), ``rigid_body`` (eq. 1 with α, β kinematics, RK4), ``fdm`` (the truth vehicle's
interface; the analytic one), ``jsbsim_fdm`` and ``jsbsim_model`` (a JSBSim aircraft as the truth, its FCS
bypassed), ``controller`` (model-reference dynamic inversion and predictor, §II and §III.C), ``scenarios``
(Tables 1-2, custom files), ``loop`` (closed loop and metrics). The models are pure and deterministic; only
``loop`` reads a clock (to time the allocator).
"""
import os

# One BLAS thread. Our matrices are at most 60×60: a pool is no faster, and on a 2-core machine shared with the
# simulator its spinning threads stalled a 3 ms step (a reconfiguration: pinv and the Riccati equation) to 30 ms
# (measured in the daemon at a failure). Set before numpy loads; an explicit environment setting wins.
# The Rerun SDK's worker pool (rayon) likewise: left at one thread per core it starved the allocator daemon on
# the same 2-core machine for ~35 ms once per demo run (a deadline miss); with one thread, none (measured).
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

"""The simulator side (docs/design.md §2-§3): truth models, flight controller, predictor, scenarios and closed loop.

Modules: ``command`` (rate command), ``actuators`` (truth actuators, Fig. 3), ``aero`` (truth aerodynamics and
identification, eq. 1-4), ``rigid_body`` (eq. 1 with α, β kinematics, RK4), ``fdm`` (the truth vehicle's
interface; the analytic one), ``jsbsim_fdm`` and ``jsbsim_model`` (a JSBSim aircraft as the truth, its FCS
bypassed), ``controller`` (model-reference dynamic inversion and predictor, §II and §III.C), ``scenarios``
(Tables 1-2, custom files), ``loop`` (closed loop and metrics). The models are pure and deterministic; only
``loop`` reads a clock (to time the allocator).
"""
import mpca.schemas  # noqa: F401  (first: one BLAS thread, before numpy loads)

"""Batched closed-loop simulation in JAX (``shared/design/closed_loop_metrics.md``).

Modules: :mod:`.scenario` (the scenario pytree from a scene's ``sim_*`` keys, ``validate``), :mod:`.geometry`
(oriented boxes, SAT, point in polygon, polyline projection), :mod:`.tracker` (nuPlan LQR, §4), :mod:`.bicycle`
(kinematic bicycle with actuator lag, §5), :mod:`.idm` (CLS-R agents on logged rails, §6.2), :mod:`.observation`
(planner inputs from the simulated state), :mod:`.rollout` (one ``lax.scan`` per batch, the log-replay and
constant-velocity baselines, benchmark), :mod:`.metrics` (the nuPlan metrics and score, §8, §9).
"""

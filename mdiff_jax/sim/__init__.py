"""Batched closed-loop simulation in JAX (``shared/design/closed_loop_metrics.md``).

Modules: :mod:`.scenario` (the scenario pytree from a scene's ``sim_*`` keys, ``validate``), :mod:`.geometry`
(oriented boxes, SAT, point in polygon, polyline projection), :mod:`.tracker` (nuPlan LQR, §4), :mod:`.bicycle`
(kinematic bicycle with actuator lag, §5), :mod:`.idm` (CLS-R agents on logged rails, §6.2), :mod:`.observation`
(planner inputs from the simulated state), :mod:`.rollout` (one ``lax.scan`` per batch, planners, benchmark).
Metrics and the score: :mod:`mdiff_jax.eval.closed_loop`.
"""

"""The synthetic log's clock: step, warm-up, past and future lengths (shared by the road builders and traffic)."""

from mdiff_jax.constants import DT  # noqa: F401  (the clock's step)

WARMUP_STEPS = 40  # simulated before the log starts (4 s), so start-up transients settle first
LOG_PAST_STEPS = 21  # the log: 2 s past including the current step ...
LOG_FUTURE_STEPS = 150  # ... and 15 s future (a full closed-loop rollout; the npz future is its first 8 s)
SIM_DURATION = (WARMUP_STEPS + LOG_PAST_STEPS + LOG_FUTURE_STEPS) * DT

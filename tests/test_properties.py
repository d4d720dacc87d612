"""Property tests (hypothesis) where inputs vary widely: normalisation, angle wrapping, the freeze masks over random
parameter trees, and the DPM-Solver++ sampler at random time grids."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import jax
import jax.numpy as jnp

from mdiff_jax.data import normalization
from mdiff_jax.diffusion import dpm_solver
from mdiff_jax.diffusion.sde import VPSDE
from mdiff_jax.rl import masking
from mdiff_jax.sim import geometry

FINITE = st.floats(-1e3, 1e3, allow_nan=False, width=32)
QUICK = settings(max_examples=40, deadline=None)


@QUICK
@given(st.sampled_from(sorted(normalization.OBSERVATION_STATS)), st.data())
def test_observation_normalisation_round_trips_and_keeps_padding_zero(key, data):
    channels = len(normalization.OBSERVATION_STATS[key][0])
    rows = data.draw(hnp.arrays(np.float32, (data.draw(st.integers(1, 6)), channels), elements=FINITE))
    padded = data.draw(hnp.arrays(np.bool_, (rows.shape[0], 1)))
    x = np.where(padded, 0.0, rows).astype(np.float32)
    normalized = normalization.normalize_observation({key: x})[key]
    back = normalization.denormalize_observation({key: normalized})[key]
    real = ~np.all(x == 0, axis=-1)
    np.testing.assert_allclose(back[real], x[real], rtol=1e-5, atol=1e-3)
    # An all-zero row is padding in both spaces (validity masks are read off the normalised tensors).
    assert np.all(normalized[~real] == 0.0)


@QUICK
@given(hnp.arrays(np.float32, st.integers(1, 50), elements=FINITE))
def test_state_normalisation_is_an_exact_affine_inverse(x4):
    x = np.resize(x4, (len(x4), 4)).astype(np.float32)
    np.testing.assert_allclose(normalization.denormalize_state(normalization.normalize_state(x)), x, rtol=1e-5,
                               atol=1e-3)


@QUICK
@given(hnp.arrays(np.float64, st.integers(1, 64), elements=st.floats(-1e4, 1e4, allow_nan=False)))
def test_wrap_angle_lands_in_one_turn_and_moves_by_whole_turns(a):
    from mdiff_jax.data.synthetic import geometry as synthetic_geometry

    # The simulator's (float32 in JAX: angles of some tens of turns keep 1e-5 rad) and the generator's (float64).
    small = np.clip(a, -100.0, 100.0).astype(np.float32)
    for x, wrapped, tol in ((small, np.asarray(geometry.wrap_angle(jnp.asarray(small))), 1e-4),
                            (a, synthetic_geometry.wrap_angle(a), 1e-9)):
        assert np.all(wrapped >= -np.pi - tol) and np.all(wrapped <= np.pi + tol)
        turns = (x.astype(np.float64) - wrapped) / (2 * np.pi)
        np.testing.assert_allclose(turns, np.round(turns), atol=tol)


NAMES = st.text("abcdefgh", min_size=1, max_size=4)


@st.composite
def parameter_trees(draw):
    """Nested dicts of small arrays with 1-4 heads under decoder/heads, other subtrees of random depth."""
    leaf = st.integers(1, 3).map(lambda n: np.zeros((n,), np.float32))
    subtree = st.recursive(leaf, lambda children: st.dictionaries(NAMES, children, min_size=1, max_size=3),
                           max_leaves=6)
    heads = draw(st.dictionaries(NAMES, st.dictionaries(NAMES, subtree, min_size=1, max_size=2), min_size=1,
                                 max_size=4))
    trunk = draw(st.dictionaries(NAMES, subtree, min_size=1, max_size=3))
    extra = draw(st.dictionaries(NAMES.filter(lambda k: k != "decoder"), subtree, max_size=2))
    return {"decoder": {"heads": heads, "trunk": trunk}, **extra}, sorted(heads)


@QUICK
@given(parameter_trees(), st.data())
def test_freeze_masks_mark_exactly_the_chosen_head(tree_and_heads, data):
    params, heads = tree_and_heads
    strategy = data.draw(st.sampled_from(heads))
    train, frozen = masking.freeze_masks(params, strategy)
    assert jax.tree.structure(train) == jax.tree.structure(frozen) == jax.tree.structure(params)
    chosen = len(jax.tree.leaves(params["decoder"]["heads"][strategy]))
    assert sum(jax.tree.leaves(train)) == chosen
    assert all(t != f for t, f in zip(jax.tree.leaves(train), jax.tree.leaves(frozen)))
    paths = jax.tree_util.tree_flatten_with_path(train)[0]
    for path, flag in paths:
        keys = tuple(p.key for p in path)
        assert flag == (keys[:3] == ("decoder", "heads", strategy))


@settings(max_examples=15, deadline=None)
@given(st.integers(1, 12), st.floats(1e-4, 1e-2), st.floats(0.5, 1.0), st.integers(0, 2**31 - 1))
def test_solver_is_exact_for_a_point_mass(num_steps, t_0, t_T, seed):
    """A denoiser that always answers x0* (the data is that one trajectory) makes the probability-flow ODE's
    solution x_t = alpha_t x0* + sigma_t eps, and DPM-Solver++ integrates it exactly on any grid: every network
    input lies on that path and the sample is x0* itself (index 0 held at the current state throughout)."""
    sde = VPSDE()
    key_x0, key_eps = jax.random.split(jax.random.key(seed))
    x0 = jax.random.normal(key_x0, (2, 3, 9, 4))
    eps = jax.random.normal(key_eps, x0.shape)
    current = x0[:, :, 0]
    alpha_T, sigma_T = sde.alpha_sigma(jnp.float32(t_T))
    x_T = dpm_solver.apply_current_state(alpha_T * x0 + sigma_T * eps, current)
    sample, trace = dpm_solver.sample(lambda x, t: x0, x_T, current, sde, num_steps=num_steps, t_T=t_T, t_0=t_0,
                                      return_trajectory=True)
    np.testing.assert_allclose(sample, x0, atol=1e-5)
    for x_in, t in zip(trace["x_in"][:-1], trace["t"][:-1]):
        alpha, sigma = sde.alpha_sigma(t)
        on_path = dpm_solver.apply_current_state(alpha * x0 + sigma * eps, current)
        np.testing.assert_allclose(x_in, on_path, atol=2e-4 * (1 + float(sigma)))
        np.testing.assert_array_equal(x_in[:, :, 0], current)

"""Classifier guidance for the planner's sampler: collision and drivable-area energies (Diffusion Planner App. C.3).

Off by default, as in the reference (``guidance_fn: null``). When on, every network evaluation inside the time
window is corrected along the energy's gradient, taken at the x0 estimate:

    eps' = eps_hat + w sigma_t grad E   <=>   x0' = x0_hat - w (sigma_t^2 / alpha_t) grad_x0 E(x0_hat),

the reference's ``eps - 0.5 sigma_t grad(-E)`` written for an x0-predicting network (w = ``guidance_scale``).
The energies are functions of the plan in metres; the gradient is taken in the solver's normalised units.

* **collision**: the ego's box, inflated by ``INFLATION`` m, against each valid neighbour's predicted box (held
  fixed) at every future step; signed distance d by separating axes; E = sum relu(COLLISION_RANGE - d)^2.
* **drivable**: each future ego position's distance to the nearest lane centre-line segment beyond what the lane's
  half width leaves for the ego's half width; E = sum relu(excess)^2.

The reference ships only the collision energy and its hinge is its own; these squared hinges are ours.
"""

from __future__ import annotations

from typing import Callable, Mapping

import jax
import jax.numpy as jnp

from mdiff_jax.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from mdiff_jax.data.normalization import denormalize_state
from mdiff_jax.diffusion.sde import VPSDE, expand_time

Array = jnp.ndarray
ENERGIES = ("collision", "drivable")
INFLATION = 1.0  # m added to the ego box's length and width (the reference's value)
COLLISION_RANGE = 1.0  # m of signed box distance below which the collision energy acts
# The reference's window and weight (0.005 < t < 0.1, w = 0.5).
GUIDANCE_SCALE, GUIDANCE_T_MIN, GUIDANCE_T_MAX = 0.5, 0.005, 0.1


def box_corners(xy: Array, heading_cs: Array, width: Array, length: Array) -> Array:
    """Corners [..., 4, 2] of boxes centred at ``xy`` [..., 2] with (cos, sin) ``heading_cs`` [..., 2]."""
    u = heading_cs / jnp.maximum(jnp.linalg.norm(heading_cs, axis=-1, keepdims=True), 1e-6)
    n = jnp.stack([-u[..., 1], u[..., 0]], -1)
    signs = jnp.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    half_l, half_w = (length / 2)[..., None, None], (width / 2)[..., None, None]
    return xy[..., None, :] + signs[:, :1] * half_l * u[..., None, :] + signs[:, 1:] * half_w * n[..., None, :]


def signed_box_distance(a: Array, b: Array) -> Array:
    """Signed distance of convex quadrilaterals a, b [..., 4, 2] by separating axes: the largest gap between their
    projections on the four edge normals (negative: the smallest penetration, when they overlap)."""
    a, b = jnp.broadcast_arrays(a, b)
    axes = jnp.stack([a[..., 0, :] - a[..., 1, :], a[..., 1, :] - a[..., 2, :],
                      b[..., 0, :] - b[..., 1, :], b[..., 1, :] - b[..., 2, :]], -2)
    axes = axes / jnp.maximum(jnp.linalg.norm(axes, axis=-1, keepdims=True), 1e-6)
    pa, pb = jnp.einsum("...kd,...cd->...kc", axes, a), jnp.einsum("...kd,...cd->...kc", axes, b)
    gaps = jnp.maximum(pa.min(-1) - pb.max(-1), pb.min(-1) - pa.max(-1))
    return gaps.max(-1)


def collision_energy(plan: Array, scene: Mapping[str, Array]) -> Array:
    """[B] energy of the ego's plan against the neighbours' predictions (plan: [B, P, F, 4] metres, no index 0)."""
    ego = plan[:, 0]
    centre = ego[..., :2] + EGO_REAR_AXLE_TO_CENTER * ego[..., 2:4] / jnp.maximum(
        jnp.linalg.norm(ego[..., 2:4], axis=-1, keepdims=True), 1e-6)
    ego_box = box_corners(centre, ego[..., 2:4], jnp.full(ego.shape[:-1], EGO_WIDTH + INFLATION),
                          jnp.full(ego.shape[:-1], EGO_LENGTH + INFLATION))  # [B, F, 4, 2]
    others = jax.lax.stop_gradient(plan[:, 1:])  # [B, N, F, 4]
    current = scene["neighbor_agents_past"][:, :others.shape[1], -1]  # [B, N, 11]
    size = jnp.broadcast_to(current[:, :, None, 6:8], others.shape[:-1] + (2,))
    other_box = box_corners(others[..., :2], others[..., 2:4], size[..., 0], size[..., 1])
    distance = signed_box_distance(ego_box[:, None], other_box)  # [B, N, F]
    valid = jnp.any(current[..., :4] != 0, -1)[..., None]
    return jnp.sum(jnp.where(valid, jax.nn.relu(COLLISION_RANGE - distance) ** 2, 0.0), (1, 2))


def drivable_energy(plan: Array, scene: Mapping[str, Array]) -> Array:
    """[B] energy of the ego's positions outside every lane (distance to the nearest centre-line segment beyond
    the room the lane's half width leaves for the ego's half width)."""
    lanes = scene["lanes"]  # [B, L, S, 12]: x, y, dx, dy, left - centre, right - centre, ...
    a, b = lanes[:, :, :-1, :2], lanes[:, :, 1:, :2]
    seg_valid = jnp.any(lanes[:, :, :-1, :2] != 0, -1) & jnp.any(lanes[:, :, 1:, :2] != 0, -1)  # [B, L, S-1]
    half_width = 0.5 * jnp.linalg.norm(lanes[:, :, :-1, 4:6] - lanes[:, :, :-1, 6:8], axis=-1)
    p = plan[:, 0, :, None, None, :2]  # [B, F, 1, 1, 2]
    ab = (b - a)[:, None]
    s = jnp.clip(jnp.sum((p - a[:, None]) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9), 0.0, 1.0)
    gap = jnp.linalg.norm(p - (a[:, None] + s[..., None] * ab), axis=-1) - (half_width[:, None] - EGO_WIDTH / 2)
    gap = jnp.where(seg_valid[:, None], gap, jnp.inf).min((-1, -2))  # [B, F]
    any_lane = jnp.any(seg_valid, (1, 2))[:, None]
    return jnp.sum(jnp.where(any_lane & jnp.isfinite(gap), jax.nn.relu(gap) ** 2, 0.0), -1)


ENERGY_FNS: dict[str, Callable[[Array, Mapping[str, Array]], Array]] = {
    "collision": collision_energy, "drivable": drivable_energy}


def parse_energies(spec: str) -> tuple[str, ...]:
    """'collision+drivable' -> ('collision', 'drivable'); '' -> (); an unknown name raises naming the known ones."""
    names = tuple(n for n in spec.replace(",", "+").split("+") if n)
    for name in names:
        if name not in ENERGY_FNS:
            raise ValueError(f"diffusion.guidance: unknown energy {name!r}; known: {', '.join(ENERGIES)}")
    return names


def total_energy(x0: Array, scene: Mapping[str, Array], names: tuple[str, ...], plans_per_scene: int = 1) -> Array:
    """Summed energy of a normalised solver state x0 [B, K x P, F + 1, 4] (index 0, the current state, excluded):
    [B x K], the K plans of a scene (``planner.plan_all_strategies``) each scored against that scene."""
    plan = denormalize_state(x0)[:, :, 1:]
    b, k = plan.shape[0], plans_per_scene
    plan = plan.reshape((b * k, plan.shape[1] // k) + plan.shape[2:])
    scene = {key: jnp.repeat(jnp.asarray(scene[key]), k, axis=0) for key in ("neighbor_agents_past", "lanes")}
    return sum(ENERGY_FNS[name](plan, scene) for name in names)


def guided_denoise(denoise_fn: Callable[[Array, Array], Array], scene: Mapping[str, Array], diffusion_config,
                   plans_per_scene: int = 1) -> Callable[[Array, Array], Array]:
    """``denoise_fn`` with classifier guidance (``diffusion_config.guidance``; unchanged when it is empty).

    Inside ``guidance_t_min < t < guidance_t_max`` the x0 estimate moves by -w (sigma_t^2 / alpha_t) grad E; the
    current state (index 0) is never moved.
    """
    names = parse_energies(str(diffusion_config.get("guidance", "")))
    if not names:
        return denoise_fn
    sde = VPSDE.from_config(diffusion_config)
    scale = float(diffusion_config.get("guidance_scale", GUIDANCE_SCALE))
    t_min = float(diffusion_config.get("guidance_t_min", GUIDANCE_T_MIN))
    t_max = float(diffusion_config.get("guidance_t_max", GUIDANCE_T_MAX))

    def correction(x0: Array, t: Array) -> Array:
        grad = jax.grad(lambda x: jnp.sum(total_energy(x, scene, names, plans_per_scene)))(jax.lax.stop_gradient(x0))
        alpha, sigma = sde.alpha_sigma(t)
        step = expand_time(jnp.broadcast_to(scale * sigma**2 / alpha, x0.shape[:1]), x0)
        return (step * grad).at[:, :, 0].set(0.0)

    def guided(x_t: Array, t: Array) -> Array:
        x0 = denoise_fn(x_t, t)
        # The solver calls with one time for the whole batch: outside the window the energies are not evaluated.
        now = jnp.max(t)
        inside = (now > t_min) & (now < t_max)
        return x0 - jax.lax.cond(inside, correction, lambda x, _: jnp.zeros_like(x), x0, t)

    return guided

"""The pre-training objective on a raw batch: augment, normalise, encode, noise the target, x0 loss (paper Eq. 1).

The order is the reference ``train_epoch.py``'s: state perturbation on the raw scene, futures' headings to
(cos, sin) and neighbour-future masking, observation normalisation, then the diffusion loss with the first
``predicted_neighbor_num`` neighbours diffused jointly with the ego.
"""

from __future__ import annotations

import jax

from mdiff_jax.data.augmentation import perturb_current_state
from mdiff_jax.diffusion.loss import diffusion_loss, ego_step_weights, prepare_targets, sample_t_and_noise
from mdiff_jax.diffusion.sde import VPSDE
from mdiff_jax.model import network
from mdiff_jax.planner import normalized_inputs


def make_pretrain_loss(config, strategy_id: int = 0):
    """Returns ``loss_fn(params, batch, rng, train) -> (loss, {'ego_loss', 'neighbor_loss'})``.

    Args:
      config: the experiment config (``model``, ``data``, ``diffusion``, ``train`` blocks).
      strategy_id: the head trained (pre-training has one).

    ``train`` switches the augmentation (if ``config.train.augment``) and dropout (if ``config.train.dropout``).
    """
    sde = VPSDE.from_config(config.diffusion)
    future_shape = (1 + config.data.predicted_neighbor_num, config.data.future_len, 4)
    near = float(config.diffusion.get("ego_near_weight", 0.0))
    ego_weights = (ego_step_weights(config.data.future_len, near, float(config.diffusion.get("ego_near_seconds", 1.0)))
                   if near else None)

    def loss_fn(params, batch, rng, train: bool = True):
        augment_rng, encoder_rng, decoder_rng, noise_rng = jax.random.split(rng, 4)
        if train and config.train.augment:
            batch = perturb_current_state(augment_rng, batch, prob=config.train.augment_prob)
        dropout = bool(train and config.train.dropout)
        enc = network.encode(params, config, normalized_inputs(batch), train=dropout,
                             rng=encoder_rng if dropout else None)
        targets = prepare_targets(batch["ego_agent_future"], batch["neighbor_agents_future"], enc.current_states,
                                  config.data.predicted_neighbor_num)
        t, z = sample_t_and_noise(noise_rng, targets.all_gt.shape[0], future_shape, config.diffusion.t_eps,
                                  config.train.time_sampling, sde)

        def denoise_fn(x_t, t):
            return network.denoise(params, config, enc, x_t, t, strategy_id, train=dropout,
                                   rng=decoder_rng if dropout else None)

        return diffusion_loss(denoise_fn, targets.all_gt, targets.neighbor_future_mask, t, z,
                              config.diffusion.alpha_planning_loss, sde, ego_weights)

    return loss_fn

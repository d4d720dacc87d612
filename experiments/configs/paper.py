"""The paper / reference setting: hidden 192, depth 3 + 3, 6 heads; AdamW 5e-4, batch 2048, EMA 0.999.

Usage: ``python -m experiments.pretrain --config=experiments/configs/paper.py --workdir=DIR
--config.data.dir=NUPLAN_NPZ_DIR``. 244k steps is 500 epochs of the reference's 1M scenes.
"""

from experiments.configs.common import pretrain_config


def get_config():
    c = pretrain_config()
    c.model.strategies = ("base",)  # pre-training trains one head; experiments.transfer_heads makes K of it
    return c

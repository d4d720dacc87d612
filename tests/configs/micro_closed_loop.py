"""The micro model (``tests/configs/micro.py``) with plans long enough for the closed-loop LQR (future_len > 10)."""

from tests.configs.micro import get_config as micro_config


def get_config():
    c = micro_config()
    c.data.future_len = 12
    return c

"""Reusing a jitted function across calls that build it from equal configs.

A run that trains or evaluates in several passes (a GRPO run extended epoch by epoch, a head evaluated before and
after each extension) builds its jitted step from a fresh but equal ``ConfigDict`` each time. ``jax.jit`` caches per
function object, so each rebuild would trace and lower the same program again (seconds for a sampler of 11 denoiser
calls; the persistent compilation cache only saves the XLA compile after that). :func:`by_config` keys the builder's
result on the config's contents instead.
"""

from __future__ import annotations

import collections
import functools
import json

MAX_ENTRIES = 16  # jitted functions kept per builder (each holds its compiled executables)


def config_key(config, ignore=()) -> str:
    """A canonical string of ``config``'s contents without the top-level fields ``ignore``."""
    contents = {k: v for k, v in config.to_dict().items() if k not in ignore}
    return json.dumps(contents, sort_keys=True, default=repr)


def by_config(*ignore: str):
    """Decorator for ``builder(config, *args, **kwargs)``: one result per distinct config contents (less the
    top-level fields ``ignore``, which the built function must not read) and arguments (hashable); least recently
    used ones beyond :data:`MAX_ENTRIES` are dropped."""

    def decorate(builder):
        cache: collections.OrderedDict = collections.OrderedDict()

        @functools.wraps(builder)
        def cached(config, *args, **kwargs):
            key = (config_key(config, ignore), args, tuple(sorted(kwargs.items())))
            if key in cache:
                cache.move_to_end(key)
            else:
                cache[key] = builder(config, *args, **kwargs)
                while len(cache) > MAX_ENTRIES:
                    cache.popitem(last=False)
            return cache[key]

        cached.cache = cache
        return cached

    return decorate

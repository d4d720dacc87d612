"""The run directory layout that every training experiment writes and every evaluation reads.

``<workdir>/config.json`` (the ConfigDict as JSON) and ``<workdir>/checkpoints/<step>/state`` (orbax, see
:mod:`mdiff_jax.training.checkpoint`) holding ``params``, ``ema_params``, ``opt_state``, ``step``, ``rng`` and
``data_position``. Pre-training, reference conversion, head transfer and GRPO all produce this layout, so any of
them can feed the next stage or an evaluation. A run initialised from another one (head transfer, GRPO) records
it in ``<workdir>/init.json``; :func:`init_chain` follows these records (e.g. to the pre-training run's scenes).
"""

from __future__ import annotations

import importlib.util
import json
import logging
from pathlib import Path

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from mdiff_jax.config import get_base_config
from mdiff_jax.training.checkpoint import CHECKPOINT_DIR, STATE_ITEM, Checkpointer, state_metadata

CONFIG_FILE = "config.json"
# Config fields the library no longer has, with the saved value that means what the code does now; ANY_VALUE: every
# value does. A saved config drops them at such a value and is refused at any other.
ANY_VALUE = object()
REMOVED_FIELDS = {
    "model": {
        "x0_skip_sigma_data": 0.0,  # x0 preconditioning; 0 = the plain x0-prediction network
        "cpu_kernels": ANY_VALUE,  # opt-in XLA:CPU layer twins; they never changed the parameters
    },
}
_logged_removed_fields: set[tuple[str, str]] = set()
INIT_FILE = "init.json"  # {"init": the run directory this run's parameters came from, ...}


def drop_removed_fields(data: dict, path) -> dict:
    """``data`` (a saved config as JSON) without the :data:`REMOVED_FIELDS` it holds at their current-behaviour
    value, each dropped field logged once per file.

    Raises:
        ValueError: a removed field at another value (a run this code cannot reproduce), naming file, field, value.
    """
    for block, fields in REMOVED_FIELDS.items():
        saved = data.get(block)
        if not isinstance(saved, dict):
            continue
        for field in sorted(fields.keys() & saved.keys()):
            name, value, current_behaviour = f"{block}.{field}", saved.pop(field), fields[field]
            if current_behaviour is not ANY_VALUE and value != current_behaviour:
                raise ValueError(f"{path}: {name} = {value!r}, a setting this code no longer has (it computes what "
                                 f"{name} = {current_behaviour!r} did); this run cannot be loaded")
            if (str(path), name) not in _logged_removed_fields:
                _logged_removed_fields.add((str(path), name))
                logging.info("%s: ignoring the removed field %s = %r (the code does what this value did)",
                             path, name, value)
    return data


def _read_saved_config(path: Path) -> dict:
    """A ``config.json`` as JSON, less :data:`REMOVED_FIELDS`."""
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    return drop_removed_fields(data, path)


def read_config(workdir) -> ml_collections.ConfigDict:
    """The config a run was made with, less :data:`REMOVED_FIELDS` (tuples come back as lists, which every consumer
    accepts)."""
    path = Path(workdir) / CONFIG_FILE
    try:
        data = _read_saved_config(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file; is {workdir} a run directory?") from None
    data.setdefault("model", {})
    if "strategies" in data["model"]:
        data["model"]["strategies"] = tuple(data["model"]["strategies"])
    return ml_collections.ConfigDict(data)


def write_config(workdir, config) -> None:
    Path(workdir).mkdir(parents=True, exist_ok=True)
    (Path(workdir) / CONFIG_FILE).write_text(config.to_json(indent=2) + "\n")


def check_workdir(config, workdir, keys=("model", "data", "diffusion"), allowed=("data", "checkpoints")) -> None:
    """Refuses to write into a workdir that holds anything but a run of this config.

    A workdir with our ``config.json`` is ours: it must match in ``keys`` (config blocks or top-level fields;
    the error names every differing field). A workdir without one may hold only ``allowed`` entries (what a run
    writes before that file).

    Raises:
        ValueError: the saved config differs. FileExistsError: the workdir holds foreign files.
    """
    workdir = Path(workdir)
    saved = workdir / CONFIG_FILE
    if saved.exists():
        before = _read_saved_config(saved)
        now = json.loads(config.to_json())
        defaults = json.loads(get_base_config().to_json())
        for key in keys:
            old, new = before.get(key), now.get(key)
            if isinstance(old, dict) and isinstance(defaults.get(key), dict):
                # A field added to the library after the run was made holds its default there: a default that
                # reproduces the earlier behaviour, so the run is the same run.
                old = {**{k: v for k, v in defaults[key].items() if k not in old}, **old}
            if old == new:
                continue
            if isinstance(old, dict) and isinstance(new, dict):
                fields = sorted(f"{key}.{k}" for k in set(old) | set(new) if old.get(k) != new.get(k))
            else:
                fields = [f"{key} ({old!r} -> {new!r})"]
            raise ValueError(f"{saved}: the run in this workdir has a different {key} config "
                             f"({', '.join(fields)}); use a new --workdir")
        return
    foreign = sorted(p.name for p in workdir.iterdir() if p.name not in allowed)
    if foreign:
        raise FileExistsError(f"{workdir} already holds {', '.join(foreign)} but no run of ours: "
                              "refusing to overwrite; choose another --workdir")


def write_init_record(workdir, init_workdir, **info) -> None:
    """Records (``init.json``) which run directory ``workdir``'s parameters were initialised from."""
    record = {"init": str(Path(init_workdir).absolute()), **info}
    (Path(workdir) / INIT_FILE).write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")


def init_chain(workdir, max_depth: int = 16) -> list[Path]:
    """``workdir``, the run it was initialised from, that run's init, ... (following ``init.json`` records)."""
    chain = [Path(workdir).absolute()]
    while len(chain) < max_depth:
        try:
            parent = Path(json.loads((chain[-1] / INIT_FILE).read_text())["init"])
        except (OSError, ValueError, KeyError, TypeError):
            break
        if parent in chain:
            break
        chain.append(parent)
    return chain


def load_state_tree(workdir, step: int | None = None) -> tuple[dict, int]:
    """The latest (or ``step``) checkpoint's state as saved: plain dicts of host (numpy) arrays.

    Restored into a target of host arrays built from the checkpoint's own metadata: without one, orbax would put
    every array back on the device it was saved from, which another process of a multi-process run does not have.
    Enough for parameters (plain dicts already); optimizer states come back as containers, not optax types, so a
    resuming trainer restores with its own abstract state instead (:meth:`Checkpointer.restore`).
    """
    directory = Path(workdir).absolute() / CHECKPOINT_DIR
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no checkpoints")
    steps = sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit())
    if step is None:
        if not steps:
            raise FileNotFoundError(f"{directory}: no checkpoints")
        step = steps[-1]
    checkpointer = ocp.StandardCheckpointer()
    path = directory / str(step) / STATE_ITEM
    try:
        saved = state_metadata(checkpointer, path)
        if not saved:
            raise ValueError("no state metadata")
        state = checkpointer.restore(path, jax.tree.map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), saved))
    except Exception as e:
        raise ValueError(f"{directory / str(step)}: unreadable checkpoint ({type(e).__name__}: {e})") from e
    finally:
        checkpointer.close()
    return state, step


def load_params(workdir, ema: bool = True, step: int | None = None):
    """``(config, params)`` of a run: the EMA parameters by default (what the reference plans with)."""
    config = read_config(workdir)
    state, _ = load_state_tree(workdir, step)
    params = state["ema_params" if ema else "params"]
    return config, jax.tree.map(np.asarray, params)


def load_config_file(path) -> ml_collections.ConfigDict:
    """``get_config()`` of an experiment config file (what ``--config=FILE`` flags load, for programs that take a
    config path as a plain flag).

    Raises:
        FileNotFoundError: no such file. AttributeError: the file defines no ``get_config``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such config file: {path}")
    spec = importlib.util.spec_from_file_location(f"config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise AttributeError(f"{path}: defines no get_config()")
    return module.get_config()


def data_layout(config_file=None) -> ml_collections.ConfigDict:
    """The ``data`` block of an experiment config file, or the reference layout (``mdiff_jax.config.data_config``)
    without one: what programs that write scene files size them by."""
    from mdiff_jax.config import data_config

    return data_config() if config_file is None else load_config_file(config_file).data


def load_model(workdir=None, random_init_config=None, strategies=None, step: int | None = None):
    """``(config, params)`` for the evaluation programs: a run directory's EMA parameters, or random weights for a
    config file (``--random_init_config``: a smoke test without a trained model).

    The random weights are ``network.random_params`` (every layer non-zero, every head different, built without
    compiling), not the adaLN-Zero ``init_params``, whose heads all plan the same trajectory.

    Args:
        workdir: a run directory.
        random_init_config: a config file with ``get_config()``.
        strategies: head names replacing the config's (random weights only), e.g. to compare heads of a
            single-head pre-training config.
        step: the workdir's checkpoint at this step (default: the latest).

    Raises:
        ValueError: unless exactly one source is given, or ``strategies`` with a workdir.
        FileNotFoundError: a workdir without ``config.json`` or a missing config file.
    """
    if (workdir is None) == (random_init_config is None):
        raise ValueError("give exactly one of --workdir and --random_init_config")
    if workdir is not None:
        if strategies:
            raise ValueError("head names can only be chosen for random weights (--random_init_config)")
        if not Path(workdir, CONFIG_FILE).is_file():
            raise FileNotFoundError(f"{workdir}: not a run directory (no {CONFIG_FILE})")
        return load_params(workdir, step=step)
    from mdiff_jax.model import network

    config = load_config_file(random_init_config)
    if strategies:
        config.model.strategies = tuple(strategies)
    return config, network.random_params(config, seed=0)


def write_params_run(workdir, config, params, ema_params=None, step: int = 0, seed: int = 0) -> Path:
    """Writes a run directory whose checkpoint holds ``params``, ``ema_params`` (default: a copy of ``params``) and
    a fresh optimizer state.

    Used by the reference conversion and the head transfer: the result loads everywhere a pre-trained run does,
    and ``experiments.pretrain`` can continue training from it.
    """
    from mdiff_jax.training.optim import make_optimizer

    workdir = Path(workdir)
    if (workdir / "checkpoints").exists() and any((workdir / "checkpoints").iterdir()):
        raise FileExistsError(f"{workdir / 'checkpoints'} already holds checkpoints: refusing to overwrite")
    write_config(workdir, config)
    params = jax.tree.map(np.asarray, params)
    opt_state = (make_optimizer(config.train, steps_per_epoch=1)[0].init(params)
                 if "train" in config else {})
    state = {
        "params": params,
        "ema_params": jax.tree.map(np.array, params if ema_params is None else ema_params),
        "opt_state": opt_state,
        "step": np.int32(step),
        "rng": np.asarray(jax.random.key_data(jax.random.key(seed))),
        "data_position": {"epoch": np.int32(0), "index": np.int32(0)},
    }
    checkpointer = Checkpointer(workdir, async_save=False)
    checkpointer.save(step, state)
    checkpointer.close()
    return workdir


def transfer_heads(init_workdir, workdir, strategies) -> dict:
    """M-Diffusion's weight-sharing initialisation (paper §3.3): a run with K heads, each a copy of the trained one.

    Both the raw and the EMA parameters of ``init_workdir``'s latest checkpoint are transferred, so right after
    transfer every head plans exactly what the single head planned. Returns a small summary.
    """
    from mdiff_jax.model import network

    config = read_config(init_workdir)
    state, step = load_state_tree(init_workdir)
    source = tuple(config.model.strategies)[0]
    config.model.strategies = tuple(strategies)
    params = network.replicate_head(state["params"], config, source)
    ema_params = network.replicate_head(state["ema_params"], config, source)
    write_params_run(workdir, config, params, ema_params)
    write_init_record(workdir, init_workdir, init_step=int(step), source_head=source)
    return {"init": str(init_workdir), "init_step": step, "source_head": source, "heads": list(strategies),
            "workdir": str(workdir)}

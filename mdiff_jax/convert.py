"""Reference PyTorch state_dict <-> our parameter tree (reference_architecture.md section 7).

Our module names are the PyTorch attribute names with ``.N`` written ``_N`` (``blocks.0`` -> ``blocks_0``,
``adaLN_modulation.1`` -> ``adaLN_modulation_1``), so a key maps by rule:

===========================================  ==============================================  ======================
our path                                     PyTorch key                                     tensor
===========================================  ==============================================  ======================
``encoder/<a>/<b>/kernel``                   ``encoder.encoder.<a>.<b>.weight``              transposed
``decoder/trunk/<a>/bias``                   ``decoder.decoder.dit.<a>.bias``                as is
``decoder/heads/<name>/<a>/scale``           ``decoder.decoder.dit.final_layer.<a>.weight``  as is (LayerNorm)
``.../embedding``                            ``....weight``                                  as is (nn.Embedding)
``.../q_kernel``, ``.../kv_kernel``          ``....in_proj_weight`` rows [0:D], [D:3D]       transposed
``.../q_bias``, ``.../kv_bias``              ``....in_proj_bias`` [0:D], [D:3D]              as is
===========================================  ==============================================  ======================

The reference has one ``final_layer``; it is copied into every strategy head (M-Diffusion's weight-sharing
initialisation). Conversion is strict: a missing or unexpected key or a wrong shape raises ``ValueError`` naming it.
Only shapes are checked, so ``config.model.num_heads`` (which changes no shape) must match the checkpoint's.
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import Any, Mapping, Optional

import jax
import numpy as np
from flax import traverse_util

from mdiff_jax.model import network

# The naming rules of :func:`reference_name_table`: our top-level subtrees and the PyTorch prefixes they come from,
_PREFIXES = (
    (("encoder",), "encoder.encoder."),
    (("decoder", "trunk"), "decoder.decoder.dit."),
    (("decoder", "heads"), "decoder.decoder.dit.final_layer."),
)
# and each leaf name -> (PyTorch leaf name, transposed?, part index within a packed PyTorch tensor).
_LEAVES = {
    "kernel": ("weight", True, 0),
    "bias": ("bias", False, 0),
    "scale": ("weight", False, 0),
    "embedding": ("weight", False, 0),
    "q_kernel": ("in_proj_weight", True, 0),
    "kv_kernel": ("in_proj_weight", True, 1),
    "q_bias": ("in_proj_bias", False, 0),
    "kv_bias": ("in_proj_bias", False, 1),
}
_CHECKPOINT_NESTING = ("ema_state_dict", "model")  # planner.py loads ema_state_dict by default, else model
_DDP_PREFIX = "module."


@dataclasses.dataclass
class _Tensor:
    """One PyTorch tensor: the parts of our tree it holds, stacked along its first axis in part order."""

    transposed: bool
    parts: dict  # part index -> (our path without the head level, our shape)

    @property
    def torch_parts(self) -> list[tuple[tuple[str, ...], tuple[int, ...]]]:
        """(our path, PyTorch-layout shape of the part), in row order."""
        out = []
        for index in sorted(self.parts):
            path, shape = self.parts[index]
            out.append((path, tuple(shape[::-1]) if self.transposed else tuple(shape)))
        return out

    @property
    def shape(self) -> tuple[int, ...]:
        shapes = [shape for _, shape in self.torch_parts]
        return (sum(s[0] for s in shapes),) + shapes[0][1:]


def _torch_module_name(segment: str) -> str:
    """``blocks_0`` -> ``blocks.0`` (a trailing ``_<digits>`` is a Sequential / ModuleList index)."""
    return re.sub(r"_(\d+)$", r".\1", segment)


def _torch_key(path: tuple[str, ...]) -> tuple[str, bool, int]:
    """PyTorch key of one of our parameter paths *without* the head name, transposed?, and its part index."""
    for ours, theirs in _PREFIXES:
        if path[: len(ours)] == ours:
            leaf, transposed, part = _LEAVES[path[-1]]
            modules = [_torch_module_name(s) for s in path[len(ours) : -1]]
            return theirs + ".".join(modules + [leaf]), transposed, part
    raise ValueError(f"parameter path {'/'.join(path)} has no PyTorch counterpart")


def _one_head_tree(params: Mapping[str, Any], head: str) -> dict:
    return {
        "encoder": params["encoder"],
        "decoder": {"trunk": params["decoder"]["trunk"], "heads": params["decoder"]["heads"][head]},
    }


def reference_name_table(config) -> dict[tuple[str, ...], tuple[str, bool, int]]:
    """The one-to-one table between our parameters and the reference's state_dict, for ``config`` (one head).

    Returns:
        Our parameter path (with ``heads`` in place of ``heads/<strategy>``) -> (PyTorch key, whether the tensor
        is transposed, part index within a packed PyTorch tensor). No two paths share a (key, part).

    Raises:
        ValueError: ``config.model.ego_status`` is on (the reference has no ego-status embedding).
    """
    if network.ego_status_channels(config.model.get("ego_status", "")):
        raise ValueError(f"config.model.ego_status is {config.model.ego_status!r}, but the reference model has no "
                         "ego-status embedding; its weights convert only with ego_status ''")
    tree = _one_head_tree(network.abstract_params(config), network.strategy_names(config)[0])
    return {path: _torch_key(path) for path in traverse_util.flatten_dict(tree)}


def _reference_layout(config, shapes: Mapping[tuple[str, ...], tuple[int, ...]]) -> dict[str, _Tensor]:
    """PyTorch key -> where its values live in our tree, from :func:`reference_name_table` and our shapes."""
    layout: dict[str, _Tensor] = {}
    for path, (key, transposed, part) in reference_name_table(config).items():
        layout.setdefault(key, _Tensor(transposed, {})).parts[part] = (path, tuple(shapes[path]))
    return layout


def _abstract_shapes(config) -> dict[tuple[str, ...], tuple[int, ...]]:
    tree = _one_head_tree(network.abstract_params(config), network.strategy_names(config)[0])
    return {path: tuple(leaf.shape) for path, leaf in traverse_util.flatten_dict(tree).items()}


def _as_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch.Tensor, without importing torch
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _unwrap_checkpoint(state: Mapping[str, Any]) -> Mapping[str, Any]:
    """A training checkpoint dict -> its state_dict (EMA weights first, as the reference planner loads them)."""
    for key in _CHECKPOINT_NESTING:
        if key in state and isinstance(state[key], Mapping):
            return state[key]
    return state


def _strip_ddp_prefix(state: Mapping[str, Any]) -> dict[str, Any]:
    return {(k[len(_DDP_PREFIX) :] if k.startswith(_DDP_PREFIX) else k): v for k, v in state.items()}


def _describe(keys, limit: int = 8) -> str:
    keys = sorted(keys)
    more = f" (+{len(keys) - limit} more)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def params_from_state_dict(state_dict: Mapping[str, Any], config) -> dict:
    """Reference ``Diffusion_Planner`` weights -> our parameter tree, with the final layer in every head.

    Args:
        state_dict: PyTorch key -> array (numpy arrays or torch tensors), as ``model.state_dict()`` or the
            ``params.npz`` fixture gives; a checkpoint dict holding it under ``ema_state_dict`` (preferred) or
            ``model`` is accepted, and a DDP ``module.`` prefix is stripped.
        config: Base config whose ``config.model`` / ``config.data`` sizes the checkpoint was trained with.

    Returns:
        Parameter tree (float32 device arrays) for :mod:`mdiff_jax.model.network`.

    Raises:
        ValueError: On missing keys, unexpected keys, or a tensor whose shape differs from the one ``config``
            implies (the message names the key, the expected and the found shape, in PyTorch layout).
    """
    state = _strip_ddp_prefix(_unwrap_checkpoint(state_dict))
    layout = _reference_layout(config, _abstract_shapes(config))
    missing, unexpected = set(layout) - set(state), set(state) - set(layout)
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys: {_describe(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {_describe(unexpected)}")
        raise ValueError("state_dict does not match the config; " + "; ".join(parts))

    flat = {}
    for key, tensor in layout.items():
        value = _as_numpy(state[key])
        if tuple(value.shape) != tensor.shape:
            raise ValueError(f"{key}: expected shape {list(tensor.shape)} (PyTorch layout), found {list(value.shape)}")
        row = 0
        for path, shape in tensor.torch_parts:
            piece = value[row : row + shape[0]]
            row += shape[0]
            flat[path] = np.ascontiguousarray(piece.T if tensor.transposed else piece, dtype=np.float32)
    tree = traverse_util.unflatten_dict(flat)
    head = tree["decoder"].pop("heads")
    tree["decoder"]["heads"] = {name: head for name in network.strategy_names(config)}
    return jax.device_put(tree)


def state_dict_from_params(params: Mapping[str, Any], config, head: Optional[str] = None) -> dict[str, np.ndarray]:
    """Inverse of :func:`params_from_state_dict` for one head: our tree -> reference state_dict (numpy).

    Args:
        params: Our parameter tree.
        config: Its config.
        head: Strategy head written as ``final_layer`` (default: the first strategy).
    """
    head = network.strategy_names(config)[0] if head is None else head
    flat = traverse_util.flatten_dict(_one_head_tree(params, head))
    layout = _reference_layout(config, {path: np.shape(value) for path, value in flat.items()})
    state = {}
    for key, tensor in layout.items():
        pieces = [np.asarray(flat[path]) for path, _ in tensor.torch_parts]
        pieces = [p.T if tensor.transposed else p for p in pieces]
        state[key] = np.ascontiguousarray(np.concatenate(pieces, axis=0) if len(pieces) > 1 else pieces[0])
    return state


def load_state_dict(path: str) -> Mapping[str, Any]:
    """Reads reference weights: ``.npz`` (one array per state_dict key) or a PyTorch ``.pth`` / ``.pt`` / ``.ckpt``.

    PyTorch files need ``torch`` importable (not a project dependency); they may be a bare state_dict or a training
    checkpoint dict (``ema_state_dict`` / ``model``), which :func:`params_from_state_dict` unwraps.
    """
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npz":
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    if ext in (".pth", ".pt", ".ckpt"):
        try:
            import torch  # pylint: disable=g-import-not-at-top
        except ImportError as e:
            raise ImportError(
                f"reading {path} needs PyTorch, which is not installed; install torch, or export the state_dict to "
                "npz once (numpy.savez(out, **{k: v.numpy() for k, v in state_dict.items()}))"
            ) from e
        return torch.load(path, map_location="cpu", weights_only=True)
    raise ValueError(f"unsupported weights file {path!r}: expected .npz, .pth, .pt or .ckpt")


def load_reference_params(path: str, config) -> dict:
    """:func:`load_state_dict` then :func:`params_from_state_dict`."""
    return params_from_state_dict(load_state_dict(path), config)

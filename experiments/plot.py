"""Figures of a planner: every strategy head on a scene, speed / acceleration profiles (paper Fig. 4), rollouts.

    python -m experiments.plot --kind=strategies --workdir=runs/tiny_heads --file=DIR/scene_000000.npz --out=heads.png
    python -m experiments.plot --kind=profiles --workdir=runs/tiny_heads --data=DIR --num=64 --out=profiles.png
    python -m experiments.plot --kind=profiles --workdir=runs/tiny_heads --file=DIR/scene_000000.npz --out=p.png
    python -m experiments.plot --kind=rollout --workdir=runs/tiny_heads --file=DIR/scene_000000.npz \
        --strategy=aggressive --out=rollout.png   # filmstrip of --frames frames; --out=rollout.gif: animation
    python -m experiments.plot --curves runs/tiny [--out curves.png]   # training curves of a run's metrics.jsonl

``--random_init_config=CONFIG`` instead of ``--workdir`` plans with freshly initialised parameters (a smoke test, as
``experiments.evaluate``). The drawing lives in :mod:`mdiff_jax.eval.figures`.

``--curves=WORKDIR`` (instead of ``--kind``) draws a pre-training or GRPO run's ``metrics.jsonl`` against the step,
one panel per key family it holds (:func:`curve_panels`): the losses, the total reward, each reward term (its mean,
with a band of one standard deviation) and the clip fraction; a GRPO run's heads are separate lines. ``--out``
defaults to ``WORKDIR/curves.png``.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from absl import app, flags, logging

# A string, not an enum of figures.KINDS: --curves plots a live run's log without importing the model (and JAX).
_KIND = flags.DEFINE_string("kind", None, "which figure: strategies, profiles or rollout")
_CURVES = flags.DEFINE_string("curves", None, "a training run directory: draw its metrics.jsonl instead of a --kind")
_OUT = flags.DEFINE_string("out", None, "output image (.png; a rollout also .gif; --curves: WORKDIR/curves.png)")
_WORKDIR = flags.DEFINE_string("workdir", None, "model run directory (config.json + checkpoints/)")
_RANDOM_INIT = flags.DEFINE_string("random_init_config", None, "config file: random parameters instead of --workdir")
_FILE = flags.DEFINE_string("file", None, "scene npz file")
_DATA = flags.DEFINE_string("data", None, "profiles: a folder of scene files to average over (instead of --file)")
_NUM = flags.DEFINE_integer("num", None, "profiles with --data: number of scenes (default: all)", lower_bound=1)
_STRATEGY = flags.DEFINE_string("strategy", None, "rollout: the head (default: the first)")
_STEPS = flags.DEFINE_integer("num_steps", 149, "rollout: simulated 0.1 s steps", lower_bound=1)
_FRAMES = flags.DEFINE_integer("frames", 6, "rollout PNG: filmstrip frames", lower_bound=1)
_STRIDE = flags.DEFINE_integer("gif_stride", 2, "rollout GIF: one frame every this many steps", lower_bound=1)
_REACTIVE = flags.DEFINE_bool("reactive", False, "rollout: IDM agents instead of log replay")
_INTERVAL = flags.DEFINE_integer("plan_interval", 1, "rollout: planner call interval (0.1 s steps)", lower_bound=1)
_SEED = flags.DEFINE_integer("seed", 0, "planning noise seed")
_RADIUS = flags.DEFINE_float("radius", None, "strategies: view half-width in metres (default: fitted)")


flags.mark_flags_as_mutual_exclusive(["kind", "curves"], required=True)


def read_metrics(workdir) -> list[dict]:
    """The run's metrics.jsonl records with a step ("nan" / "inf" as floats; a line cut by a kill is skipped)."""
    path = Path(workdir) / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{workdir}: no metrics.jsonl (not a training run directory, or nothing logged yet)")
    records = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and "step" in record:
            records.append({k: float(v) if v in ("nan", "inf", "-inf") else v for k, v in record.items()})
    if not records:
        raise ValueError(f"{path}: no records with a step")
    return records


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def curve_panels(records: list[dict]) -> dict[str, list[str]]:
    """``{panel title: keys drawn}`` for the keys the records hold, in drawing order: ``loss`` (``loss`` and every
    ``*_loss``), ``reward`` (``reward_mean``), one ``reward/<term>`` per reward term (``reward/<term>_mean``, as
    GRPO logs them) and ``clip_fraction``."""
    keys = list(dict.fromkeys(k for r in records for k, v in r.items() if _number(v)))
    panels = {}
    losses = [k for k in keys if k == "loss" or k.endswith("_loss")]
    if losses:
        panels["loss"] = losses
    if "reward_mean" in keys:
        panels["reward"] = ["reward_mean"]
    panels.update({k.removesuffix("_mean"): [k] for k in keys if k.startswith("reward/") and k.endswith("_mean")})
    if "clip_fraction" in keys:
        panels["clip_fraction"] = ["clip_fraction"]
    return panels


def draw_curves(records: list[dict], title: str = ""):
    """A ``matplotlib.figure.Figure`` with one axes per :func:`curve_panels` panel; a ``*_mean`` key with a matching
    ``*_std`` gets a band of one standard deviation. Records with a ``strategy`` (GRPO) draw one line per head."""
    from matplotlib.figure import Figure

    panels = curve_panels(records)
    if not panels:
        raise ValueError("the metrics hold none of loss, *_loss, reward_mean, reward/<term>_mean, clip_fraction")
    heads = list(dict.fromkeys(r.get("strategy") for r in records))
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = Figure(figsize=(5.0 * cols, 3.4 * rows), layout="constrained")
    for ax, (panel, keys) in zip(fig.subplots(rows, cols, squeeze=False).flat, panels.items()):
        for key in keys:
            std_key = key.removesuffix("_mean") + "_std" if key.endswith("_mean") else None
            for head in heads:
                points = [(r["step"], r[key], r.get(std_key)) for r in records
                          if r.get("strategy") == head and _number(r.get(key))]
                if not points:
                    continue
                steps, values, stds = zip(*points)
                label = " ".join(str(p) for p in ((key,) if len(keys) > 1 else ()) + ((head,) if head else ()))
                line, = ax.plot(steps, values, label=label or None)
                if all(_number(s) for s in stds):
                    ax.fill_between(steps, [v - s for v, s in zip(values, stds)],
                                    [v + s for v, s in zip(values, stds)], color=line.get_color(), alpha=0.2)
        ax.set_title(panel)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[1]:
            ax.legend(fontsize="small")
    for ax in fig.axes[len(panels):]:  # the grid's unused cells
        ax.remove()
    if title:
        fig.suptitle(title)
    return fig


def plot_curves(workdir, out=None) -> Path:
    """Draws ``workdir``'s metrics.jsonl (:func:`draw_curves`) to ``out`` (default ``workdir/curves.png``)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    out = Path(out) if out else Path(workdir) / "curves.png"
    fig = draw_curves(read_metrics(workdir), title=str(workdir))
    FigureCanvasAgg(fig)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    return out


def _figure() -> Path:
    from mdiff_jax.eval import figures

    if _KIND.value not in figures.KINDS:
        raise app.UsageError(f"--kind must be one of {', '.join(figures.KINDS)}, got {_KIND.value!r}")
    if not _OUT.value:
        raise app.UsageError("--out is required with --kind")
    return figures.make_figure(
        _KIND.value, _OUT.value, workdir=_WORKDIR.value, random_init_config=_RANDOM_INIT.value, file=_FILE.value,
        data=_DATA.value, num=_NUM.value, strategy=_STRATEGY.value, num_steps=_STEPS.value, frames=_FRAMES.value,
        gif_stride=_STRIDE.value, reactive=_REACTIVE.value, plan_interval=_INTERVAL.value, seed=_SEED.value,
        radius=_RADIUS.value)


def main(argv):
    del argv
    try:
        out = plot_curves(_CURVES.value, _OUT.value) if _CURVES.value is not None else _figure()
    except (ValueError, FileNotFoundError, RuntimeError) as e:  # SceneFileError / ScenarioError are ValueErrors
        print(f"plot: error: {e}", file=sys.stderr)
        sys.exit(1)
    logging.info("wrote %s", out)
    print(out)


if __name__ == "__main__":
    app.run(main)

"""Training curves of a run's ``metrics.jsonl`` (pre-training or GRPO), one panel per key family it holds: the
losses, the total reward, each reward term (its mean with a band of one standard deviation) and the clip fraction;
a GRPO run's heads are separate lines. Program: ``python -m experiments.plot --curves WORKDIR``. No JAX: it draws a
live run's log.
"""

from __future__ import annotations

import json
import math
from pathlib import Path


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

"""Drawing a drive: ego speed over time, the strategy head in force, and where what was said switched it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from mdiff_jax.eval.plot_scene import new_figure
from mdiff_jax.intent import script

STRATEGY_COLORS = {"base": "#607d8b", "aggressive": "#d62728", "conservative": "#1f77b4", "comfortable": "#2ca02c"}


def _color(name: str) -> str:
    return STRATEGY_COLORS.get(name, "#7f7f7f")


def _short(text: str, width: int = 38) -> str:
    return text if len(text) <= width else text[: width - 1] + "\u2026"


def save_speed_plot(episode: Mapping, strategies: Sequence[str], decisions: Sequence[script.TimedDecision], path,
                    title: str = "") -> None:
    """Writes the speed-over-time figure.

    The background is shaded with the head in force; a vertical line labelled with the new head marks every
    switch; every utterance is a small tick on the time axis (also those that kept the head).

    Args:
        episode: ``{"time_s", "speed", "strategy_id"}`` (:func:`mdiff_jax.eval.drive.run_episode`).
        strategies: head names in id order.
        decisions: the timed decisions, for the utterance ticks.
        path: the image file (PNG, PDF, SVG by suffix).
        title: figure title.
    """
    time_s, speed = np.asarray(episode["time_s"]), np.asarray(episode["speed"])
    ids = np.asarray(episode["strategy_id"])
    dt = float(time_s[1] - time_s[0]) if len(time_s) > 1 else 0.1
    caption = [f"{i + 1}. t={d.utterance.time_s:g}s \u201c{_short(d.utterance.text)}\u201d \u2192 {d.decision.strategy}"
               for i, d in enumerate(decisions)]
    if len(caption) > 8:
        caption = caption[:8] + [f"\u2026 and {len(caption) - 8} more (decisions.json)"]
    caption_in = 0.14 * len(caption)  # inches of text under the axes
    height = 4.0 + caption_in
    fig, ax = new_figure(figsize=(9, height), dpi=110)
    # Shaded spans of the head in force.
    starts = [0] + [step for step, _ in script.switches(ids)]
    ends = starts[1:] + [len(ids)]
    shown = set()
    for start, end in zip(starts, ends):
        name = strategies[int(ids[start])]
        ax.axvspan(start * dt, end * dt, color=_color(name), alpha=0.10, lw=0,
                   label=None if name in shown else name)
        shown.add(name)
    ax.plot(time_s, speed, color="black", lw=1.8, label="ego speed")
    top = max(float(np.max(speed)) if len(speed) else 1.0, 1.0) * 1.25
    ax.set_ylim(0.0, top)
    ax.text(0.0, top * 0.97, f" {strategies[int(ids[0])]}", va="top", ha="left", fontsize=9,
            color=_color(strategies[int(ids[0])]), fontweight="bold")
    for step, sid in script.switches(ids):
        name = strategies[sid]
        ax.axvline(step * dt, color=_color(name), lw=1.6, ls="--")
        ax.text(step * dt, top * 0.97, f" {name}", va="top", ha="left", fontsize=9, color=_color(name),
                fontweight="bold", rotation=0)
    for index, timed in enumerate(decisions):
        at = script.first_step(timed.utterance.time_s, dt) * dt
        ax.plot([at], [0.0], marker="^", ms=8, color=_color(timed.decision.strategy), clip_on=False, zorder=5)
        ax.annotate(f"{index + 1}", (at, 0.0), xytext=(3, 4), textcoords="offset points", fontsize=7)
    ax.set_xlim(0.0, max(len(ids) * dt, dt))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ego speed (m/s)")
    ax.set_title(title or "Drive: ego speed and strategy head", fontsize=10)
    ax.legend(loc="lower right", fontsize=8, framealpha=0.9)
    if caption:
        fig.text(0.01, 0.02, "\n".join(caption), fontsize=7, va="bottom")
    fig.subplots_adjust(bottom=(0.6 + caption_in + 0.1) / height, top=1.0 - 0.4 / height, left=0.08, right=0.98)
    fig.savefig(path)

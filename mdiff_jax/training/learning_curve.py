"""Where compute leads: the closed-loop score of a pre-training run's checkpoints against its training minutes.

Each checkpoint's EMA parameters drive the same scenarios (:func:`mdiff_jax.eval.closed_loop_eval.evaluate_closed_loop`,
the first head); its minutes are the run's ``train_s`` at that step (``metrics.jsonl``, counted over interruptions).
The baselines are scored once, as reference lines.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mdiff_jax.eval import closed_loop_eval
from mdiff_jax.training.checkpoint import CHECKPOINT_DIR
from mdiff_jax.training.run_dir import load_model

CURVE_COLUMNS = ("score", "no_collision", "drivable", "progress", "comfort")


def checkpoint_steps(workdir) -> list[int]:
    """The steps of a run's saved checkpoints, ascending."""
    directory = Path(workdir) / CHECKPOINT_DIR
    return sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit()) if directory.is_dir() else []


def training_minutes(workdir, steps) -> list[float]:
    """Training minutes at each step, interpolated in the run's ``metrics.jsonl`` (``train_s`` per log step).

    Raises:
        ValueError: the log has no ``train_s`` (a run logged before it was recorded).
    """
    records = [json.loads(line) for line in (Path(workdir) / "metrics.jsonl").read_text().splitlines() if line]
    logged = [(r["step"], r["train_s"]) for r in records if "train_s" in r]
    if not logged:
        raise ValueError(f"{workdir}/metrics.jsonl records no train_s: its training minutes are unknown")
    at, seconds = (np.asarray(v, np.float64) for v in zip(*logged))
    return [float(np.interp(s, np.concatenate([[0.0], at]), np.concatenate([[0.0], seconds]))) / 60.0
            for s in steps]


def learning_curve(workdir, scenarios, paths, *, steps=None, reactive=False, num_steps=None, batch=16, seed=0,
                   log=None) -> dict:
    """``{"points": [{"step", "minutes", <CURVE_COLUMNS>}], "baselines": {name: row}, "num_scenarios", "agents"}``
    for the checkpoints at ``steps`` (default: every one saved)."""
    steps = list(steps) if steps else checkpoint_steps(workdir)
    if not steps:
        raise ValueError(f"{workdir}: no checkpoints")
    minutes = training_minutes(workdir, steps)
    common = dict(reactive=reactive, num_steps=num_steps, batch=batch, seed=seed, paths=paths)
    points = []
    for step, minute in zip(steps, minutes):
        config, params = load_model(workdir, step=step)
        result = closed_loop_eval.evaluate_closed_loop(config, params, scenarios, baselines=False, **common)
        row = next(iter(result["strategies"].values()))
        points.append({"step": step, "minutes": round(minute, 2), **{k: row[k] for k in CURVE_COLUMNS}})
        if log is not None:
            log(points[-1])
    baseline = closed_loop_eval.evaluate_closed_loop(config, None, scenarios, strategies=(), **common)
    return {"points": points, "agents": baseline["agents"], "num_scenarios": baseline["num_scenarios"],
            "baselines": {name: baseline[name] for name, _ in closed_loop_eval.BASELINES}}


def markdown(curve: dict) -> str:
    lines = [f"Closed-loop score ({curve['agents']}, {curve['num_scenarios']} scenarios) against pre-training time",
             "", "| step | minutes | " + " | ".join(CURVE_COLUMNS) + " |", "|---|---|" + "---|" * len(CURVE_COLUMNS)]
    for p in curve["points"]:
        lines.append(f"| {p['step']} | {p['minutes']:.1f} | " + " | ".join(f"{p[k]:.2f}" for k in CURVE_COLUMNS) + " |")
    lines.append("")
    lines += [f"- {name}: {row['score']:.2f}" for name, row in curve["baselines"].items()]
    return "\n".join(lines) + "\n"


def save_figure(curve: dict, path, title: str = "") -> None:
    from mdiff_jax.eval.plot_scene import new_figure

    fig, ax = new_figure(figsize=(6, 4), dpi=110)
    minutes = [p["minutes"] for p in curve["points"]]
    ax.plot(minutes, [p["score"] for p in curve["points"]], "o-", color="#d62728", label="model (base head)")
    for (name, row), style in zip(curve["baselines"].items(), (":", "--", "-.")):
        ax.axhline(row["score"], ls=style, color="0.4", lw=1, label=f"{name} {row['score']:.1f}")
    ax.set_xlabel("pre-training minutes (2 CPU cores)")
    ax.set_ylabel(f"closed-loop score ({curve['agents']})")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(title or f"{curve['num_scenarios']} scenarios", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)

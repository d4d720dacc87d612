"""The paper's Tables 1-3 from this port's evaluations, beside the paper's numbers, and the orderings they show.

* Table 1 (open loop, motion statistics per head): :func:`table1_rows` from
  :func:`mdiff_jax.eval.open_loop.evaluate_open_loop`.
* Table 2 (closed-loop score, non-reactive and reactive): :func:`table2_rows` from
  :func:`mdiff_jax.eval.closed_loop_eval.evaluate_closed_loop` (heads plus ``log_replay`` and ``constant_velocity``).
* Table 3 (explicit vs implicit rewards over GRPO epochs): ``{design: {"<epoch>": {"avg_speed", "score"}}}``.

:func:`orderings` computes, from a results dict, whether each ordering the paper reports holds (the same function
on :data:`PAPER` shows that the paper's numbers have them); :func:`results_markdown` renders the tables next to
:data:`PAPER` and the orderings. ``experiments.reproduce`` (:mod:`mdiff_jax.training.reproduce_run`) writes them.
"""

from __future__ import annotations

import math

from mdiff_jax.eval.closed_loop_eval import BASELINES, COLUMNS as TABLE2_COLUMNS

TABLE1_COLUMNS = ("velocity", "acceleration", "jerk", "low_speed_pct", "mid_speed_pct", "high_speed_pct")
MODES = ("nonreactive", "reactive")
DESIGNS = ("explicit", "implicit")

# The paper's numbers (seed text /work/shared/seed/000_4b92acd638f4a144.txt): Table 1 lines 391-394 (2,000
# open-loop scenarios), Table 2 lines 450-453, M-Diffusion rows, Val14 NR / R columns (nuPlan val14), Table 3
# lines 726-731 (explicit) and 735-740 (implicit): the conservative-style head, average speed on 500 open-loop
# scenarios and the nuPlan score on 100 closed-loop ones.
PAPER = {
    "table1": {
        "base": dict(zip(TABLE1_COLUMNS, (10.59, 1.97, 2.66, 49.61, 33.85, 16.54))),
        "aggressive": dict(zip(TABLE1_COLUMNS, (12.50, 2.31, 2.43, 43.49, 29.95, 26.56))),
        "conservative": dict(zip(TABLE1_COLUMNS, (9.57, 1.80, 2.58, 56.51, 35.81, 7.68))),
        "comfortable": dict(zip(TABLE1_COLUMNS, (11.03, 1.72, 1.85, 47.1, 35.2, 17.7))),
    },
    "table2": {
        "nonreactive": {"base": {"score": 88.73}, "aggressive": {"score": 82.63}, "conservative": {"score": 85.51},
                        "comfortable": {"score": 88.72}},
        "reactive": {"base": {"score": 81.65}, "aggressive": {"score": 75.11}, "conservative": {"score": 78.69},
                     "comfortable": {"score": 83.31}},
    },
    "table3": {
        "explicit": {"0": {"avg_speed": 5.0160, "score": 93.31}, "3": {"avg_speed": 4.6827, "score": 91.37},
                     "5": {"avg_speed": 4.4628, "score": 86.21}, "10": {"avg_speed": 4.2101, "score": 78.11},
                     "15": {"avg_speed": 4.1023, "score": 72.21}, "20": {"avg_speed": 4.0622, "score": 62.13}},
        "implicit": {"0": {"avg_speed": 5.0160, "score": 93.31}, "3": {"avg_speed": 4.9621, "score": 92.67},
                     "5": {"avg_speed": 4.9613, "score": 88.21}, "10": {"avg_speed": 4.9526, "score": 83.91},
                     "15": {"avg_speed": 4.9447, "score": 80.21}, "20": {"avg_speed": 4.9386, "score": 78.61}},
    },
}
PAPER_SOURCES = {
    "table1": "Table 1, open loop on 2,000 nuPlan scenarios (seed text lines 391-394)",
    "table2": "Table 2, M-Diffusion rows, Val14 NR / R (seed text lines 450-453)",
    "table3": "Table 3, explicit lines 726-731, implicit lines 735-740 (500 open-loop / 100 closed-loop scenarios)",
}


def table1_rows(open_loop_result: dict) -> dict:
    """``{head: {Table 1 column: value}}`` of :func:`mdiff_jax.eval.open_loop.evaluate_open_loop`'s result."""
    return {name: {c: float(row[c]) for c in TABLE1_COLUMNS} for name, row in open_loop_result["strategies"].items()}


def table2_rows(closed_loop_result: dict) -> dict:
    """``{head or baseline: {"score", component: value}}`` of one mode's
    :func:`mdiff_jax.eval.closed_loop_eval.evaluate_closed_loop` result."""
    rows = dict(closed_loop_result["strategies"])
    rows.update({name: closed_loop_result[name] for name, _ in BASELINES if name in closed_loop_result})
    return {name: {c: float(row[c]) for c in TABLE2_COLUMNS} for name, row in rows.items()}


def table3_point(avg_speed: float, score: float) -> dict:
    """One Table 3 cell pair: open-loop average speed (m/s) and closed-loop score (x100)."""
    return {"avg_speed": float(avg_speed), "score": float(score)}


def _epochs(design_rows: dict) -> list[str]:
    return sorted(design_rows, key=int)


def table3_shift(design_rows: dict) -> tuple[float, float]:
    """(speed decrease, score decrease) from the first to the last epoch of one design's Table 3 rows."""
    epochs = _epochs(design_rows)
    first, last = design_rows[epochs[0]], design_rows[epochs[-1]]
    return first["avg_speed"] - last["avg_speed"], first["score"] - last["score"]


def orderings(results: dict) -> list[dict]:
    """The orderings the paper reports, evaluated on ``results`` (``table1`` and ``table3``; missing ones skipped).

    Returns ``[{"claim", "holds", "detail"}]``: aggressive speed > base > conservative (Table 1); comfortable jerk
    the lowest (Table 1); with explicit rewards the Table 3 head's speed falls more, and its score falls more, than
    with implicit ones (first to last epoch). A Table 3 claim needs the explicit fall to be a fall (> 0): when
    neither design costs any score, "explicit costs more" does not hold, whatever the noise between two gains.
    """
    out = []
    t1 = results.get("table1", {})
    if all(h in t1 for h in ("aggressive", "base", "conservative")):
        v = {h: t1[h]["velocity"] for h in ("aggressive", "base", "conservative")}
        out.append({"claim": "Table 1: velocity aggressive > base > conservative",
                    "holds": v["aggressive"] > v["base"] > v["conservative"],
                    "detail": ", ".join(f"{h} {x:.3f}" for h, x in v.items()) + " m/s"})
    if "comfortable" in t1 and len(t1) > 1:
        jerk = {h: row["jerk"] for h, row in t1.items()}
        lowest = min(jerk, key=jerk.get)
        out.append({"claim": "Table 1: comfortable has the lowest jerk", "holds": lowest == "comfortable",
                    "detail": ", ".join(f"{h} {x:.3f}" for h, x in jerk.items()) + f" m/s^3 (lowest: {lowest})"})
    t3 = results.get("table3", {})
    if all(d in t3 and len(t3[d]) > 1 for d in DESIGNS):
        shifts = {d: table3_shift(t3[d]) for d in DESIGNS}
        (ev, es), (iv, is_) = shifts["explicit"], shifts["implicit"]
        span = f"epoch {_epochs(t3['explicit'])[0]} -> {_epochs(t3['explicit'])[-1]}"
        out.append({"claim": "Table 3: explicit rewards lower the average speed more than implicit ones",
                    "holds": ev > max(iv, 0.0), "detail": f"speed decrease {span}: explicit {ev:.4f}, implicit {iv:.4f} m/s"})
        out.append({"claim": "Table 3: explicit rewards cost more closed-loop score than implicit ones",
                    "holds": es > max(is_, 0.0), "detail": f"score decrease {span}: explicit {es:.2f}, implicit {is_:.2f}"})
    return out


def _cell(value, digits: int = 2) -> str:
    """A number to ``digits`` decimals; ``-`` for none or NaN (results.json writes NaN as the string "nan")."""
    if value is None or math.isnan(float(value)):
        return "-"
    return f"{float(value):.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def table1_markdown(table1: dict) -> list[str]:
    """Table 1 lines: for each head our row and the paper's."""
    rows = []
    for head, row in table1.items():
        rows.append([head, "ours"] + [_cell(row[c]) for c in TABLE1_COLUMNS])
        paper = PAPER["table1"].get(head)
        if paper:
            rows.append([head, "paper"] + [_cell(paper[c]) for c in TABLE1_COLUMNS])
    return _table(["head", "source", *TABLE1_COLUMNS], rows)


def table2_markdown(table2: dict) -> list[str]:
    """Table 2 lines: each mode's score and components, with the paper's score (Val14) beside ours."""
    lines = []
    for mode, rows in table2.items():
        paper = PAPER["table2"].get(mode, {})
        lines += ([""] if lines else []) + [f"**{mode}**", ""]
        lines += _table(["planner", "paper score", *TABLE2_COLUMNS],
                        [[name, _cell(paper.get(name, {}).get("score"))] + [_cell(row[c]) for c in TABLE2_COLUMNS]
                         for name, row in rows.items()])
    return lines


def table3_markdown(table3: dict) -> list[str]:
    """Table 3 lines: per design and epoch our average speed and score, and the paper's at the same epoch."""
    rows = []
    for design, points in table3.items():
        paper = PAPER["table3"].get(design, {})
        for epoch in _epochs(points):
            p = paper.get(epoch, {})
            rows.append([design, epoch, _cell(points[epoch]["avg_speed"], 4), _cell(p.get("avg_speed"), 4),
                         _cell(points[epoch]["score"]), _cell(p.get("score"))])
    return _table(["reward design", "epoch", "avg speed", "paper avg speed", "score", "paper score"], rows)


TITLES = {"table1": "Table 1: open loop", "table2": "Table 2: closed loop",
          "table3": "Table 3: explicit vs implicit rewards"}


def _notes(meta: dict) -> dict:
    get = lambda key: meta.get(key, "?")  # noqa: E731
    return {
        "table1": f"Ours: {get('table1_num_scenes')} held-out scenes; m/s, m/s^2, m/s^3, %.",
        "table2": f"Ours: {get('table2_num_scenarios')} scenarios of {get('table2_num_steps')} steps (0.1 s), a plan "
                  f"every {get('table2_plan_interval')} steps; score x100, components 0-1, mean speed m/s.",
        "table3": f"Ours: the {get('table3_strategy')} head; average speed (m/s) on {get('table3_num_scenes')} "
                  f"held-out scenes, non-reactive closed-loop score on {get('table3_num_scenarios')} scenarios; an "
                  f"epoch is grpo.steps_per_epoch = {get('policy_epoch_steps')} GRPO step(s).",
    }


def results_markdown(results: dict) -> str:
    """``results.md``: the three tables beside :data:`PAPER` and the orderings checked (holds / does not hold)."""
    meta = results.get("meta", {})
    lines = ["# M-Diffusion Planner at CPU scale", "",
             f"Profile `{meta.get('profile', '?')}`, synthetic scenes (not nuPlan): the values are not comparable "
             "with the paper's, the orderings are.", ""]
    notes = _notes(meta)
    renders = {"table1": table1_markdown, "table2": table2_markdown, "table3": table3_markdown}
    for key, render in renders.items():
        if key in results:
            lines += [f"## {TITLES[key]}", "", f"{notes[key]} Paper: {PAPER_SOURCES[key]}.", ""]
            lines += render(results[key]) + [""]
    lines += ["## Orderings checked", ""]
    for check in results.get("orderings", orderings(results)):
        lines.append(f"- {check['claim']}: **{'holds' if check['holds'] else 'does not hold'}** ({check['detail']})")
    return "\n".join(lines) + "\n"

"""The paper's Tables 1-3 from this port's evaluations, beside the paper's numbers, and the orderings they show.

* Table 1 (open loop, motion statistics per head): :func:`table1_rows` from
  :func:`mdiff_jax.eval.open_loop.evaluate_open_loop`.
* Table 2 (closed-loop score, non-reactive and reactive): :func:`table2_rows` from
  :func:`mdiff_jax.eval.closed_loop_eval.evaluate_closed_loop` (heads plus ``log_replay`` and ``constant_velocity``).
* Table 3 (explicit vs implicit rewards over GRPO epochs): ``{design: {"<epoch>": {"avg_speed", "score"}}}``.
* The trade-off sweep (beyond the paper): ``{variant: {"<steps>": point}}`` in the same shape, and
  :func:`tradeoff_ranking`, which variant shifts the behaviour furthest for no more score loss than the reference
  after each of its step counts.

:func:`orderings` computes, from a results dict, whether each ordering the paper reports holds (the same function
on :data:`PAPER` shows that the paper's numbers have them); :func:`results_markdown` renders the tables next to
:data:`PAPER` and the orderings. ``experiments.reproduce`` (:mod:`mdiff_jax.training.reproduce_run`) writes them.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from mdiff_jax.eval.closed_loop_eval import BASELINES, COLUMNS as TABLE2_COLUMNS, log_replay_at_name

TABLE1_COLUMNS = ("velocity", "acceleration", "jerk", "low_speed_pct", "mid_speed_pct", "high_speed_pct")
# Beside the paper's columns: the plan's start offset (``open_loop.TABLE1_COLUMNS``), the junction behind most of
# a tiny model's acceleration and jerk, and the jerk without that junction.
TABLE1_DIAGNOSTICS = ("start_offset", "plan_jerk")
TABLE1_ROW_COLUMNS = TABLE1_COLUMNS + TABLE1_DIAGNOSTICS  # a results.json Table 1 row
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
    """``{head: {column: value}}`` (:data:`TABLE1_ROW_COLUMNS`) of
    :func:`mdiff_jax.eval.open_loop.evaluate_open_loop`'s result."""
    return {name: {c: float(row[c]) for c in TABLE1_ROW_COLUMNS}
            for name, row in open_loop_result["strategies"].items()}


def table2_rows(closed_loop_result: dict) -> dict:
    """``{head or baseline: {"score", component: value}}`` of one mode's
    :func:`mdiff_jax.eval.closed_loop_eval.evaluate_closed_loop` result."""
    rows = dict(closed_loop_result["strategies"])
    rows.update({name: closed_loop_result[name] for name, _ in BASELINES if name in closed_loop_result})
    return {name: {c: float(row[c]) for c in TABLE2_COLUMNS} for name, row in rows.items()}


POINT_COLUMNS = ("jerk", "collision_rate", "offroad_rate")  # recorded beside a point's speed and score (rates in %)


def behaviour_point(stats: dict, score: float, steps: int, scenario_scores) -> dict:
    """A Table 3 / trade-off sweep point of a head after ``steps`` GRPO steps: the open-loop average speed (m/s;
    ``stats`` is :func:`mdiff_jax.eval.head_eval.evaluate_head`'s result), the closed-loop score (x100), and the
    head's open-loop jerk and collision / off-road rates. ``scenario_scores`` (x100, one per closed-loop scenario,
    in scenario order) are kept as ``"scenario_scores"``: every point of a run is scored on the same scenarios, so
    two points can be compared scenario by scenario (:func:`paired_standard_error`)."""
    point = {"avg_speed": float(stats["velocity"]), "score": float(score)}
    point.update({c: float(stats[c]) for c in POINT_COLUMNS})
    return dict(point, scenario_scores=[float(s) for s in scenario_scores], steps=int(steps))


def paired_standard_error(differences) -> float | None:
    """The standard error of the mean of per-scenario differences (sample standard deviation / sqrt(N)); None
    below two scenarios."""
    d = np.asarray(differences, np.float64)
    return float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size >= 2 else None


def _score_margin_differences(design_rows: dict, implicit_falls: bool) -> np.ndarray | None:
    """Per scenario, the terms whose mean is the Table 3 score claim's margin: explicit fall - implicit fall where
    the implicit design's score falls (``implicit_falls``), else the explicit fall alone. None unless the first and
    last points of both designs have scenario scores of one length."""
    explicit, implicit = design_rows["explicit"], design_rows["implicit"]
    first = explicit[_epochs(explicit)[0]].get("scenario_scores")
    lasts = [rows[_epochs(rows)[-1]].get("scenario_scores") for rows in (explicit, implicit)]
    if first is None or any(s is None or len(s) != len(first) for s in lasts):
        return None
    first, explicit_last, implicit_last = (np.asarray(s, np.float64) for s in (first, *lasts))
    explicit_fall, implicit_fall = first - explicit_last, first - implicit_last
    return explicit_fall - implicit_fall if implicit_falls else explicit_fall


def _epochs(design_rows: dict) -> list[str]:
    return sorted(design_rows, key=int)


def table3_shift(design_rows: dict) -> tuple[float, float]:
    """(speed decrease, score decrease) from the first to the last epoch of one design's Table 3 rows."""
    epochs = _epochs(design_rows)
    first, last = design_rows[epochs[0]], design_rows[epochs[-1]]
    return first["avg_speed"] - last["avg_speed"], first["score"] - last["score"]


def table3_speed_ratio(design_rows: dict) -> float:
    """The last epoch's average speed over the first's, for one design's Table 3 rows."""
    epochs = _epochs(design_rows)
    return design_rows[epochs[-1]]["avg_speed"] / design_rows[epochs[0]]["avg_speed"]


def speed_cost_summary(log_replay_at: dict, design_rows: dict) -> dict:
    """Table 3's speed-change reference: ``{"log_replay": score, design: {"speed_ratio", "score", "cost"}}``, where
    ``"log_replay"`` is the log's path at its own pace (fraction 1), not the time-indexed log-replay baseline.

    ``log_replay_at`` holds the closed-loop rows of the log's path driven at 1 and at each design's speed ratio
    (:func:`mdiff_jax.eval.closed_loop_eval.evaluate_closed_loop`'s ``log_replay_at``, keyed by
    ``log_replay_at_name``): the cost is what the speed change alone takes from a planner that otherwise drives as the
    log does, the effect the paper's score claim rests on, to set beside the noise of the score margin.
    """
    full = log_replay_at[log_replay_at_name(1.0)]["score"]
    out = {"log_replay": float(full)}
    for design, rows in design_rows.items():
        ratio = table3_speed_ratio(rows)
        score = float(log_replay_at[log_replay_at_name(ratio)]["score"])
        out[design] = {"speed_ratio": float(ratio), "score": score, "cost": float(full) - score}
    return out


def _per_head(values: dict) -> str:
    """``head value, ...`` to three decimals: the figures behind an ordering."""
    return ", ".join(f"{h} {x:.3f}" for h, x in values.items())


def orderings(results: dict) -> list[dict]:
    """The orderings the paper reports, evaluated on ``results`` (``table1`` and ``table3``; missing ones skipped).

    Returns ``[{"claim", "holds", "detail"}]``: aggressive speed > base > conservative (Table 1); comfortable jerk
    the lowest (Table 1); with explicit rewards the Table 3 head's speed falls more, and its score falls more, than
    with implicit ones (first to last epoch). A Table 3 claim needs the explicit fall to be a fall (> 0): when
    neither design costs any score, "explicit costs more" does not hold, whatever the noise between two gains.
    Where ``results['meta']`` gives Table 3's number of scenarios N, the score claim also has ``within_noise``:
    True when its margin is less than the noise, the larger of one scenario's full swing (100 / N points) and, where
    the points carry their scenario scores, twice the paired standard error of the margin over the N scenarios
    (also returned, as ``paired_se``): the designs are scored on the same scenarios, so the margin is a mean of
    per-scenario differences.
    """
    out = []
    t1 = results.get("table1", {})
    if all(h in t1 for h in ("aggressive", "base", "conservative")):
        v = {h: t1[h]["velocity"] for h in ("aggressive", "base", "conservative")}
        out.append({"claim": "Table 1: velocity aggressive > base > conservative",
                    "holds": v["aggressive"] > v["base"] > v["conservative"],
                    "detail": f"{_per_head(v)} m/s"})
    if "comfortable" in t1 and len(t1) > 1:
        jerk = {h: row["jerk"] for h, row in t1.items()}
        lowest = min(jerk, key=jerk.get)
        detail = f"{_per_head(jerk)} m/s^3 (lowest: {lowest})"
        if all("plan_jerk" in row for row in t1.values()):
            plan_jerk = {h: row["plan_jerk"] for h, row in t1.items()}
            detail += (f"; without the junction (plan_jerk): {_per_head(plan_jerk)} "
                       f"(lowest: {min(plan_jerk, key=plan_jerk.get)})")
        out.append({"claim": "Table 1: comfortable has the lowest jerk", "holds": lowest == "comfortable",
                    "detail": detail})
    t3 = results.get("table3", {})
    if all(d in t3 and len(t3[d]) > 1 for d in DESIGNS):
        shifts = {d: table3_shift(t3[d]) for d in DESIGNS}
        (ev, es), (iv, is_) = shifts["explicit"], shifts["implicit"]
        span = f"epoch {_epochs(t3['explicit'])[0]} -> {_epochs(t3['explicit'])[-1]}"
        out.append({"claim": "Table 3: explicit rewards lower the average speed more than implicit ones",
                    "holds": ev > max(iv, 0.0),
                    "detail": f"speed decrease {span}: explicit {ev:.4f}, implicit {iv:.4f} m/s"})
        score_claim = {"claim": "Table 3: explicit rewards cost more closed-loop score than implicit ones",
                       "holds": es > max(is_, 0.0),
                       "detail": f"score decrease {span}: explicit {es:.2f}, implicit {is_:.2f}"}
        scenarios = results.get("meta", {}).get("table3_num_scenarios")
        if scenarios:
            one_scenario = 100.0 / scenarios
            margin = es - max(is_, 0.0)
            noise = one_scenario
            score_claim["detail"] += f"; margin {margin:.2f}, one scenario of {scenarios} = {one_scenario:.2f}"
            differences = _score_margin_differences(t3, is_ > 0.0)
            se = None if differences is None else paired_standard_error(differences)
            if se is not None:
                noise = max(noise, 2.0 * se)
                score_claim["paired_se"] = se
                score_claim["detail"] += f", paired standard error {se:.2f}"
            score_claim["within_noise"] = bool(abs(margin) < noise)
        cost = results.get("table3_speed_cost", {})
        if all(d in cost for d in DESIGNS):
            score_claim["detail"] += "; the speed change alone costs the log's path " + ", ".join(
                f"{cost[d]['cost']:.2f} ({d}, speed x{cost[d]['speed_ratio']:.3f})" for d in DESIGNS)
        out.append(score_claim)
    return out


def _cell(value, digits: int = 2) -> str:
    """A number to ``digits`` decimals; ``-`` for none or NaN (results.json writes NaN as the string "nan")."""
    if value is None or math.isnan(float(value)):
        return "-"
    return f"{float(value):.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def table1_markdown(table1: dict) -> list[str]:
    """Table 1 lines: for each head our row and the paper's (``-`` where a source has no value)."""
    rows = []
    for head, row in table1.items():
        rows.append([head, "ours"] + [_cell(row.get(c)) for c in TABLE1_ROW_COLUMNS])
        paper = PAPER["table1"].get(head)
        if paper:
            rows.append([head, "paper"] + [_cell(paper.get(c)) for c in TABLE1_ROW_COLUMNS])
    return _table(["head", "source", *TABLE1_ROW_COLUMNS], rows)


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


def table3_markdown(table3: dict, speed_cost: dict | None = None) -> list[str]:
    """Table 3 lines: per design and epoch our average speed and score, and the paper's at the same epoch; then,
    with ``speed_cost`` (:func:`speed_cost_summary`), what each design's speed change alone costs the log replay."""
    rows = []
    for design, points in table3.items():
        paper = PAPER["table3"].get(design, {})
        for epoch in _epochs(points):
            p = paper.get(epoch, {})
            rows.append([design, epoch, _cell(points[epoch]["avg_speed"], 4), _cell(p.get("avg_speed"), 4),
                         _cell(points[epoch]["score"]), _cell(p.get("score"))])
    lines = _table(["reward design", "epoch", "avg speed", "paper avg speed", "score", "paper score"], rows)
    designs = [d for d in table3 if d in (speed_cost or {})]
    if designs:
        priced = ", ".join(f"{speed_cost[d]['score']:.2f} ({d}, x{speed_cost[d]['speed_ratio']:.3f})" for d in designs)
        lines += ["", "The speed change alone, priced on the same scenarios: the log's path driven at each design's "
                      f"last-to-first speed ratio scores {priced}, against {speed_cost['log_replay']:.2f} at the "
                      "log's own pace."]
    return lines


def tradeoff_ranking(rows: dict, reference: str) -> list[dict]:
    """The sweep's variants ranked by the behaviour shift they reach for no more score loss than the reference.

    The shift of a point is its average speed minus the first point's, signed so that the reference's last point
    shifts forward (the way its rewards push: up for aggressive, down for conservative); its score loss is the first
    point's score minus its own. There is one ranking per step count n of the reference: the budget is the
    reference's score loss after n steps (0 when it lost none), and for every variant the point with the largest
    shift within that budget is kept (none: the variant loses more score at every step count). One budget alone
    misleads: the reference's largest loss admits every variant once its long runs lose much, its smallest hardly
    any. Returns ``[{"budget_steps", "budget", "variant", "steps", "shift", "score_loss", "within_budget"}]``, by
    budget step count, then largest shift first, variants with no point within the budget last, by their smallest
    loss.
    """
    if reference not in rows:
        raise ValueError(f"the sweep has no reference variant {reference!r} (variants: {', '.join(rows)})")

    def points(name):
        labels = sorted(rows[name], key=int)
        first = rows[name][labels[0]]
        return [(int(label), rows[name][label]["avg_speed"] - first["avg_speed"],
                 first["score"] - rows[name][label]["score"]) for label in labels[1:]]

    ref = points(reference)
    sign = -1.0 if ref and ref[-1][1] < 0 else 1.0
    signed = {name: [(steps, sign * shift, loss) for steps, shift, loss in points(name)] for name in rows}
    ranking = []
    for budget_steps, _, reference_loss in ref:
        budget = max(0.0, reference_loss)
        ranked = []
        for name, candidates in signed.items():
            within = [c for c in candidates if c[2] <= budget + 1e-9]
            steps, shift, loss = max(within, key=lambda c: c[1]) if within else min(candidates, key=lambda c: c[2])
            ranked.append({"budget_steps": budget_steps, "budget": budget, "variant": name, "steps": steps,
                           "shift": shift, "score_loss": loss, "within_budget": bool(within)})
        ranking += sorted(ranked, key=lambda r: (not r["within_budget"],
                                                 -r["shift"] if r["within_budget"] else r["score_loss"]))
    return ranking


def tradeoff_markdown(rows: dict) -> list[str]:
    """Trade-off sweep lines: per variant and step count the speed shift, score change and safety rates."""
    lines = []
    for name, points in rows.items():
        labels = sorted(points, key=int)
        first = points[labels[0]]
        for label in labels:
            p = points[label]
            lines.append([name, label, _cell(p["avg_speed"] - first["avg_speed"], 4),
                          _cell(p["score"] - first["score"]), _cell(p["jerk"]), _cell(p["collision_rate"], 1),
                          _cell(p["offroad_rate"], 1)])
    return _table(["variant", "GRPO steps", "speed shift", "score change", "jerk", "collision %", "off-road %"], lines)


TITLES = {"table1": "Table 1: open loop", "table2": "Table 2: closed loop",
          "table3": "Table 3: explicit vs implicit rewards", "tradeoff": "Trade-off sweep (beyond the paper)"}


def _notes(meta: dict) -> dict:
    get = lambda key: meta.get(key, "?")  # noqa: E731
    return {
        "table1": f"Ours: {get('table1_num_scenes')} held-out scenes; m/s, m/s^2, m/s^3, %.",
        "table2": f"Ours: {get('table2_num_scenarios')} scenarios of {get('table2_num_steps')} steps (0.1 s), a plan "
                  f"every {get('table2_plan_interval')} steps; score x100, components 0-1, mean speed m/s.",
        "table3": f"Ours: the {get('table3_strategy')} head; average speed (m/s) on {get('table3_num_scenes')} "
                  f"held-out scenes, non-reactive closed-loop score on {get('table3_num_scenarios')} scenarios; an "
                  f"epoch is table3.epoch_steps = {get('table3_epoch_steps')} GRPO step(s).",
        "tradeoff": f"GRPO variants of the {get('tradeoff_strategy')} head (explicit rewards; "
                    "`tradeoff_variants` in the config), scored as Table 3 with the non-reactive closed-loop score on "
                    f"{get('tradeoff_num_scenarios')} scenarios; shifts and changes against the transferred head.",
    }


def results_markdown(results: dict) -> str:
    """``results.md``: the three tables beside :data:`PAPER` and the orderings checked (holds / does not hold)."""
    meta = results.get("meta", {})
    lines = ["# M-Diffusion Planner at CPU scale", "",
             f"Profile `{meta.get('profile', '?')}`, synthetic scenes (not nuPlan): the values are not comparable "
             "with the paper's, the orderings are.", ""]
    notes = _notes(meta)
    renders = {"table1": table1_markdown, "table2": table2_markdown,
               "table3": lambda t3: table3_markdown(t3, results.get("table3_speed_cost"))}
    for key, render in renders.items():
        if key in results:
            lines += [f"## {TITLES[key]}", "", f"{notes[key]} Paper: {PAPER_SOURCES[key]}.", ""]
            lines += render(results[key]) + [""]
    if results.get("tradeoff"):
        lines += [f"## {TITLES['tradeoff']}", "", notes["tradeoff"], ""] + tradeoff_markdown(results["tradeoff"])
        for budget_steps, group in itertools.groupby(results.get("tradeoff_ranking", []),
                                                     key=lambda r: r["budget_steps"]):
            group = list(group)
            lines += ["", f"Largest shift within the reference's score loss after {budget_steps} steps "
                          f"({group[0]['budget']:.2f}):", ""]
            for r in group:
                where = "within" if r["within_budget"] else "over"
                lines.append(f"- {r['variant']}: shift {r['shift']:.4f} m/s at {r['steps']} steps, score loss "
                             f"{r['score_loss']:.2f} ({where} the budget)")
        lines.append("")
    lines += ["## Orderings checked", ""]
    for check in results.get("orderings", orderings(results)):
        noise = ", within noise" if check.get("within_noise") else ""
        verdict = "holds" if check["holds"] else "does not hold"
        lines.append(f"- {check['claim']}: **{verdict}{noise}** ({check['detail']})")
    return "\n".join(lines) + "\n"

"""A drive: talk to the planner and watch the strategy head switch mid-episode.

    python -m experiments.drive --workdir=runs/tiny_heads --scenario=DIR/scene_000000.npz \
        --say="t=0:Take me to the station" --say="t=4:I'm running late" --say="t=9:it's starting to snow" \
        [--out=runs/drive] [--backend=embedding|keyword|llm] [--steps=149]

Scripted: each ``--say="t=SECONDS:WORDS"`` is said at that time of the episode. Interactive (no ``--say``): type
one line per utterance; each is decided at once (with the earlier lines as history) and its strategy, confidence
and rationale are printed. A line may start with ``t=SECONDS:`` to say when it is said; otherwise it comes
``--gap`` seconds after the previous one (the first at 0 s). An empty line or end of input ends the conversation
and runs the episode. Before the first utterance the planner uses the base head.

Without a trained model, ``--random_init_config=experiments/configs/tiny.py`` plans with freshly initialised
parameters (as ``experiments.evaluate``). Writes ``decisions.json`` (every utterance with its time, step, strategy,
confidence, rationale and backend, the switches, and the per-step time, speed and head) and ``speed.png`` into
``--out``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from absl import app, flags, logging

from mdiff_jax.eval import drive
from mdiff_jax.eval.plot_drive import save_speed_plot
from mdiff_jax.intent import script
from mdiff_jax.intent.decision import BACKENDS
from mdiff_jax.model import network
from mdiff_jax.sim import rollout, tracker
from mdiff_jax.training.run_dir import load_model

_WORKDIR = flags.DEFINE_string("workdir", None, "model run directory (config.json + checkpoints/)")
_RANDOM_INIT = flags.DEFINE_string("random_init_config", None, "config file: plan with random parameters instead")
_SCENARIO = flags.DEFINE_string("scenario", None, "scene npz file with the sim_* replay records")
_OUT = flags.DEFINE_string("out", "runs/drive", "output directory (decisions.json, speed.png)")
_SAY = flags.DEFINE_multi_string("say", [], 'an utterance "t=SECONDS:WORDS"; repeat the flag (none: interactive)')
_BACKEND = flags.DEFINE_enum("backend", "embedding", list(BACKENDS), "intent backend")
_GAP = flags.DEFINE_float("gap", 3.0, "interactive: seconds between lines typed without a t= prefix", lower_bound=0)
_STEPS = flags.DEFINE_integer("steps", rollout.NUM_STEPS, "simulated steps of 0.1 s (capped by the scenario's log)")
_INTERVAL = flags.DEFINE_integer("plan_interval", 1, "planner call interval in 0.1 s steps", lower_bound=1)
_AGENTS = flags.DEFINE_enum("agents", "nonreactive", ["nonreactive", "reactive"], "log replay or IDM agents")
_SEED = flags.DEFINE_integer("seed", 0, "planner noise seed")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if not _SCENARIO.value:
        raise app.UsageError("--scenario=FILE.npz is required")
    try:
        utterances = [script.parse_say(spec) for spec in _SAY.value]
        config, params = load_model(_WORKDIR.value, _RANDOM_INIT.value)
        scn = drive.load_scenario(_SCENARIO.value)
        strategies = network.strategy_names(config)
        conversation = script.Conversation(_BACKEND.value, strategies)
    except (ValueError, OSError) as error:
        sys.exit(f"drive: {error}")
    num_steps = min(_STEPS.value, drive.max_steps(scn))
    if utterances:
        for utterance in script.in_time_order(utterances):
            print(f"t={utterance.time_s:g}s: {utterance.text}")
            print(script.describe(conversation.say(utterance)), flush=True)
    else:
        print("Say something to the planner (a line may start with 't=SECONDS:'); an empty line or Ctrl-D starts "
              "the drive.")
        prompt = "you> " if sys.stdin.isatty() else ""
        script.converse(conversation, lambda: input(prompt), lambda text: print(text, flush=True), _GAP.value)
    try:
        ids = script.schedule(conversation.decisions, num_steps, tracker.DT, initial_id=strategies.index("base"))
    except ValueError as error:
        sys.exit(f"drive: {error}")
    logging.info("simulating %d steps (%s)", num_steps, ", ".join(f"{strategies[s]} from step {k}"
                                                                    for k, s in script.switches(ids)) or "no switch")
    episode = drive.run_episode(config, params, scn, ids, plan_interval=_INTERVAL.value,
                                reactive=_AGENTS.value == "reactive", seed=_SEED.value)
    log = drive.drive_log(conversation.decisions, episode, strategies, scenario=str(_SCENARIO.value),
                          model=_WORKDIR.value or f"random init: {_RANDOM_INIT.value}", agents=_AGENTS.value,
                          plan_interval=_INTERVAL.value, seed=_SEED.value, requested_backend=_BACKEND.value)
    path = drive.write_log(_OUT.value, log)
    png = Path(_OUT.value) / drive.PLOT_FILE
    save_speed_plot(episode, strategies, conversation.decisions, png, title=f"Drive on {Path(_SCENARIO.value).name}")
    print(f"wrote {path} and {png}")


if __name__ == "__main__":
    app.run(main)

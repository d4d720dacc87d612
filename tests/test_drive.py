"""The drive: ``--say`` specs, the conversation's schedule of heads, and ``experiments.drive`` end to
end with a micro random-init model on one synthetic scene, its heads switching at the said times."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mdiff_jax import intent
from mdiff_jax.config import DEFAULT_STRATEGIES
from mdiff_jax.intent import script
from mdiff_jax.intent.decision import Decision

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from tests.configs.micro import get_config as micro_config  # noqa: E402

# The micro model with the four heads and plans long enough for the LQR tracker (future_len > 10).
MICRO_DRIVE_CONFIG = '''
from tests.configs.micro import get_config as micro_config


def get_config():
    c = micro_config()
    c.model.strategies = ("base", "aggressive", "conservative", "comfortable")
    c.data.future_len = 12
    return c
'''


@pytest.mark.parametrize(
    "spec,time_s,text",
    [
        ("t=0:I'm running late", 0.0, "I'm running late"),
        ("t=2.5: it's snowing now ", 2.5, "it's snowing now"),
        (" t = 10 :Back to normal, please.", 10.0, "Back to normal, please."),
        ("t=1:Note: my flight is at 10:30", 1.0, "Note: my flight is at 10:30"),  # only the first colon splits
        ("t=1e1:ok", 10.0, "ok"),
    ],
)
def test_parse_say_good_specs(spec, time_s, text):
    assert script.parse_say(spec) == script.Utterance(time_s, text)


@pytest.mark.parametrize(
    "spec,message",
    [
        ("I'm running late", "is not of the form"),
        ("t=3 I'm late", "is not of the form"),
        ("time=3:I'm late", "is not of the form"),
        ("t=soon:I'm late", "is not a number of seconds"),
        ("t=:I'm late", "is not a number of seconds"),
        ("t=-1:I'm late", ">= 0"),
        ("t=nan:I'm late", ">= 0"),
        ("t=inf:I'm late", ">= 0"),
        ("t=4:   ", "has no words"),
    ],
)
def test_parse_say_malformed_specs_name_the_spec(spec, message):
    with pytest.raises(script.SayError) as error:
        script.parse_say(spec)
    assert repr(spec) in str(error.value) and message in str(error.value)


def test_typed_lines_take_their_time_or_follow_the_previous():
    assert script.parse_typed_line("  ", None, 3.0) is None
    assert script.parse_typed_line("Take me home", None, 3.0) == script.Utterance(0.0, "Take me home")
    assert script.parse_typed_line("I'm late", 2.0, 3.0) == script.Utterance(5.0, "I'm late")
    assert script.parse_typed_line("t=7: snow!", 2.0, 3.0) == script.Utterance(7.0, "snow!")
    with pytest.raises(script.SayError, match="before the previous utterance"):
        script.parse_typed_line("t=1: snow!", 2.0, 3.0)


def _timed(time_s: float, strategy: str) -> script.TimedDecision:
    decision = Decision(strategy, 0.9, "test")
    return script.TimedDecision(script.Utterance(time_s, strategy), decision, DEFAULT_STRATEGIES.index(strategy), "x")


def test_schedule_holds_each_decision_from_its_first_step():
    decisions = [_timed(1.0, "aggressive"), _timed(0.25, "comfortable"), _timed(3.0, "base")]
    ids = script.schedule(decisions, num_steps=40, dt=0.1)
    assert ids.dtype == np.int32 and ids.shape == (40,)
    expected = np.zeros(40, np.int32)
    expected[3:10] = 3  # t = 0.25 s takes effect at step 3 (0.3 s), the first step at or after it
    expected[10:30] = 1
    assert ids.tolist() == expected.tolist()
    assert script.switches(ids) == [(3, 3), (10, 1), (30, 0)]
    with pytest.raises(ValueError, match="after the end of the episode"):
        script.schedule([_timed(4.0, "aggressive")], num_steps=40, dt=0.1)


def test_conversation_uses_history_and_time_order():
    utterances = [script.Utterance(2.0, "Thanks."), script.Utterance(0.0, "I'm late for my train, please hurry.")]
    decisions = script.decide(utterances, backend="keyword")
    assert [d.utterance.time_s for d in decisions] == [0.0, 2.0]
    assert [d.decision.strategy for d in decisions] == ["aggressive", "aggressive"]  # "thanks" keeps the decision
    assert [d.strategy_id for d in decisions] == [1, 1] and decisions[0].backend == "keyword"
    conversation = script.Conversation("keyword", ("base", "conservative"))
    assert conversation.say(script.Utterance(1.0, "Hurry up!")).decision.strategy == "base"  # no aggressive head
    with pytest.raises(ValueError, match="before the previous utterance"):
        conversation.say(script.Utterance(0.5, "It's icy."))
    entry = decisions[1].to_json(0.1)
    assert entry["step"] == 20 and entry["utterance"] == "Thanks." and entry["strategy"] == "aggressive"
    assert set(entry) == {"time_s", "step", "utterance", "strategy", "strategy_id", "confidence", "rationale",
                          "backend"}


def test_interactive_conversation_decides_each_line_as_typed():
    lines = iter(["Take me to the museum.", "t=oops: hurry", "t=4: I'm late, hurry!", "It's foggy now.", "",
                  "never read"])
    shown = []

    def read_line():
        return next(lines)

    conversation = script.Conversation("keyword")
    decisions = script.converse(conversation, read_line, shown.append, gap_s=2.5)
    assert [(d.utterance.time_s, d.decision.strategy) for d in decisions] == [
        (0.0, "base"), (4.0, "aggressive"), (6.5, "conservative")]
    assert next(lines) == "never read"  # the empty line ended the conversation
    assert "'t=oops: hurry'" in shown[1] and "try again" in shown[1]
    assert "t=4s -> aggressive (confidence" in shown[2] and "[keyword]" in shown[2]
    # End of input also ends it.
    more = script.converse(script.Conversation("keyword"), _eof, shown.append, 1.0)
    assert more == []


def _eof():
    raise EOFError


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    from mdiff_jax.data.synthetic import write_dataset  # pylint: disable=import-outside-toplevel

    out = tmp_path_factory.mktemp("drive_scene")
    data_config = micro_config().data
    data_config.future_len = 12
    write_dataset(out, 1, seed=3, data_config=data_config, num_workers=1)
    (path,) = sorted(out.glob("*.npz"))
    return path


def _drive(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "experiments.drive", *args], cwd=REPO, env=env, input=stdin,
                          capture_output=True, text=True, timeout=600)


def test_scripted_drive_switches_heads_at_the_said_times(tmp_path, scene_file):
    config = tmp_path / "micro_drive.py"
    config.write_text(MICRO_DRIVE_CONFIG)
    out = tmp_path / "out"
    result = _drive(
        f"--random_init_config={config}", f"--scenario={scene_file}", f"--out={out}", "--steps=30",
        "--backend=keyword", "--say=t=1:I'm late for my train, hurry up!", "--say=t=0.2:Take me to the station.",
        "--say=t=2.05:Whoa, the road is icy here.", "--say=t=2.5:Thanks.",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "-> aggressive" in result.stdout and "-> conservative" in result.stdout
    log = json.loads((out / "decisions.json").read_text())
    assert [d["utterance"] for d in log["decisions"]] == [
        "Take me to the station.", "I'm late for my train, hurry up!", "Whoa, the road is icy here.", "Thanks."]
    assert [d["strategy"] for d in log["decisions"]] == ["base", "aggressive", "conservative", "conservative"]
    assert [d["step"] for d in log["decisions"]] == [2, 10, 21, 25]
    # Each logged decision is the keyword backend's for that utterance with the earlier ones as history: the program
    # records what was decided, not a default or the previous turn's confidence.
    history = []
    for entry in log["decisions"]:
        expected = intent.parse(entry["utterance"], history, backend="keyword", strategies=DEFAULT_STRATEGIES)
        history.append(entry["utterance"])
        assert entry["backend"] == "keyword" and entry["rationale"] == expected.rationale
        assert entry["confidence"] == pytest.approx(expected.confidence, abs=1e-6)
    ids = log["steps"]["strategy_id"]
    assert ids == [0] * 10 + [1] * 11 + [2] * 9  # the heads switch at steps 10 and 21
    assert [s["step"] for s in log["switches"]] == [10, 21]
    assert [s["strategy"] for s in log["switches"]] == ["aggressive", "conservative"]
    assert len(log["steps"]["speed"]) == 30 and all(np.isfinite(log["steps"]["speed"]))
    assert log["steps"]["time_s"][:3] == [0.0, 0.1, 0.2]
    png = out / "speed.png"
    assert png.stat().st_size > 5000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_drive_program_refuses_a_malformed_say(tmp_path, scene_file):
    result = _drive("--random_init_config=tests/configs/micro.py", f"--scenario={scene_file}",
                    f"--out={tmp_path}", "--say=at 3 s: hurry")
    assert result.returncode == 1
    assert "'at 3 s: hurry'" in result.stderr and not (tmp_path / "decisions.json").exists()

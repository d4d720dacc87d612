"""Tests of the LLM intent backend against a local chat-completions server (127.0.0.1, port 0, in a thread).

The fake server answers each request with the next scripted behaviour: a valid answer, malformed content, an HTTP
error status, or a stall longer than the client's timeout. No other network is used.
"""

from __future__ import annotations

import http.server
import json
import logging
import threading
import time
from collections.abc import Iterator

import pytest

from conftest import ensure_default_intent_head
from mdiff_jax import intent
from mdiff_jax.intent import llm
from mdiff_jax.intent.decision import Decision


class FakeChatServer:
    """A chat-completions endpoint that replays scripted behaviours and records the requests it receives."""

    def __init__(self):
        self.script: list[tuple[str, object]] = []
        self.requests: list[dict] = []
        self.headers: list[dict[str, str]] = []
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 (http.server's naming)
                length = int(self.headers.get("Content-Length", 0))
                server.requests.append(json.loads(self.rfile.read(length)))
                server.headers.append(dict(self.headers))
                kind, value = server.script.pop(0) if server.script else ("status", 500)
                if self.path != "/v1/chat/completions":
                    kind, value = "status", 404
                if kind == "stall":
                    time.sleep(value)  # the client has timed out and gone; there is nobody to answer
                    return
                if kind == "status":
                    self.send_response(value)
                    self.end_headers()
                    return
                content = value if kind == "content" else json.dumps(value)
                body = json.dumps({"choices": [{"index": 0, "message": {"role": "assistant", "content": content}}]})
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body.encode())

            def log_message(self, *args):  # keep pytest output quiet
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


class StubFallback:
    """Offline fall-back that records its calls (keeps these tests free of the MiniLM model)."""

    name = "stub"

    def __init__(self):
        self.calls = []

    def decide(self, utterance, history, strategies):
        self.calls.append((utterance, tuple(history), tuple(strategies)))
        return Decision("base", 1.0, "stub fall-back")


@pytest.fixture
def server() -> Iterator[FakeChatServer]:
    fake = FakeChatServer()
    yield fake
    fake.close()


def make_backend(server: FakeChatServer, **config) -> tuple[llm.LLMBackend, StubFallback]:
    settings = {"base_url": server.base_url, "model": "test-model", "api_key": "sk-test", "backoff_s": 0.01}
    settings.update(config)
    fallback = StubFallback()
    return llm.LLMBackend(llm.LLMConfig(**settings), fallback=fallback), fallback


ANSWER = {"strategy": "conservative", "confidence": 0.9, "rationale": "Ice outweighs the hurry."}


def test_valid_answer_and_request_protocol(server):
    backend, fallback = make_backend(server)
    server.script = [("answer", ANSWER)]
    decision = intent.parse("But the road is icy.", history=["I'm late."], backend=backend)
    assert decision.strategy == "conservative" and decision.confidence == 0.9
    assert decision.rationale.startswith("[llm test-model, prompt_v1]") and "Ice" in decision.rationale
    assert not fallback.calls
    (request,) = server.requests
    assert request["model"] == "test-model" and request["temperature"] == 0.0
    assert request["response_format"] == {"type": "json_object"}
    system, user = request["messages"]
    assert system["role"] == "system" and user["role"] == "user"
    assert all(name in system["content"] for name in intent.DEFAULT_STRATEGIES)
    assert "1. I'm late." in user["content"] and "But the road is icy." in user["content"]
    assert server.headers[0]["Authorization"] == "Bearer sk-test"


def test_code_fenced_answer_is_accepted(server):
    backend, _ = make_backend(server)
    server.script = [("content", "```json\n" + json.dumps(ANSWER) + "\n```")]
    assert intent.parse("It's icy", backend=backend).strategy == "conservative"


def test_malformed_reply_is_retried(server):
    backend, fallback = make_backend(server)
    server.script = [("content", "Sure! I think conservative."), ("answer", ANSWER)]
    assert intent.parse("It's icy", backend=backend).strategy == "conservative"
    assert len(server.requests) == 2 and not fallback.calls


@pytest.mark.parametrize(
    "script",
    [
        [("content", "{not json")] * 3,
        [("answer", {"strategy": "sporty", "confidence": 0.9, "rationale": "x"})] * 3,
        [("answer", {**ANSWER, "confidence": 1.7})] * 3,
        [("answer", {**ANSWER, "extra": "key"})] * 3,
        [("status", 500)] * 3,
        [("status", 503), ("status", 500), ("status", 502)],
    ],
    ids=["malformed-json", "unknown-strategy", "confidence-range", "extra-key", "http-500", "http-5xx-mix"],
)
def test_persistent_failure_falls_back_with_warning(server, caplog, script):
    backend, fallback = make_backend(server, max_retries=2)
    server.script = list(script)
    with caplog.at_level(logging.WARNING):
        decision = intent.parse("It's icy", history=["I'm late"], backend=backend)
    assert len(server.requests) == 3  # one try and two retries
    assert fallback.calls == [("It's icy", ("I'm late",), intent.DEFAULT_STRATEGIES)]
    assert decision.strategy == "base" and decision.rationale.startswith("LLM unavailable")
    assert any("falling back to the stub backend" in record.getMessage() for record in caplog.records)


def test_client_error_is_not_retried(server, caplog):
    backend, fallback = make_backend(server, max_retries=3)
    server.script = [("status", 401)]
    with caplog.at_level(logging.WARNING):
        intent.parse("Hurry", backend=backend)
    assert len(server.requests) == 1 and len(fallback.calls) == 1
    assert "HTTP 401" in caplog.text


def test_timeout_falls_back_quickly(server, caplog):
    backend, fallback = make_backend(server, timeout_s=0.2, max_retries=1)
    server.script = [("stall", 1.0), ("stall", 1.0)]
    start = time.monotonic()
    with caplog.at_level(logging.WARNING):
        decision = intent.parse("Hurry", backend=backend)
    assert time.monotonic() - start < 1.5
    assert decision.rationale.startswith("LLM unavailable") and len(fallback.calls) == 1
    assert "timed out" in caplog.text


def test_unreachable_endpoint_falls_back(caplog):
    fallback = StubFallback()
    # Port 9 on the loopback interface (discard) refuses connections; nothing leaves the machine.
    config = llm.LLMConfig(base_url="http://127.0.0.1:9/v1", model="m", max_retries=0, timeout_s=0.5)
    with caplog.at_level(logging.WARNING):
        intent.parse("Hurry", backend=llm.LLMBackend(config, fallback=fallback))
    assert len(fallback.calls) == 1 and "falling back" in caplog.text


def test_invalid_base_url_falls_back_without_retrying(caplog):
    fallback = StubFallback()
    config = llm.LLMConfig(base_url="not-a-url", model="m", max_retries=3)
    with caplog.at_level(logging.WARNING):
        intent.parse("Hurry", backend=llm.LLMBackend(config, fallback=fallback))
    assert len(fallback.calls) == 1 and "invalid base URL" in caplog.text


def test_server_error_then_success(server):
    backend, fallback = make_backend(server)
    server.script = [("status", 503), ("answer", ANSWER)]
    assert intent.parse("It's icy", backend=backend).strategy == "conservative"
    assert len(server.requests) == 2 and not fallback.calls


def test_strategy_subset_is_enforced(server):
    backend, fallback = make_backend(server, max_retries=0)
    server.script = [("answer", ANSWER)]  # conservative is not a head here
    decision = intent.parse("It's icy", backend=backend, strategies=("base", "aggressive"))
    assert decision.strategy == "base" and len(fallback.calls) == 1
    system_prompt = server.requests[0]["messages"][0]["content"]
    assert "Answer with one of the allowed strategies only: base, aggressive" in system_prompt


def test_environment_configuration(server, monkeypatch):
    monkeypatch.setenv(llm.ENV_BASE_URL, server.base_url)
    monkeypatch.setenv(llm.ENV_MODEL, "env-model")
    monkeypatch.setenv(llm.ENV_API_KEY, "sk-env")
    server.script = [("answer", {"strategy": "comfortable", "confidence": 0.8, "rationale": "Pregnant passenger."})]
    decision = intent.parse("My wife is pregnant", backend="llm")
    assert decision.strategy == "comfortable"
    assert server.requests[0]["model"] == "env-model"
    assert server.headers[0]["Authorization"] == "Bearer sk-env"


def test_unconfigured_llm_falls_back_to_embedding_backend(monkeypatch, caplog):
    ensure_default_intent_head()
    for variable in (llm.ENV_BASE_URL, llm.ENV_MODEL, llm.ENV_API_KEY):
        monkeypatch.delenv(variable, raising=False)
    with caplog.at_level(logging.WARNING):
        decision = intent.parse("It's snowing and the roads are slick", backend="llm")
    assert decision.strategy == "conservative"
    assert "not configured" in decision.rationale and "[embedding]" in decision.rationale
    assert "MDIFF_LLM_BASE_URL" in caplog.text


def test_parse_answer_strictness():
    strategies = intent.DEFAULT_STRATEGIES
    assert llm.parse_answer(json.dumps(ANSWER), strategies).strategy == "conservative"
    for bad in ("[]", "null", json.dumps({**ANSWER, "confidence": True}), json.dumps({**ANSWER, "rationale": " "})):
        with pytest.raises(llm.LLMError):
            llm.parse_answer(bad, strategies)


def test_prompt_template_is_versioned_and_complete():
    prompt = llm.PromptTemplate.load()
    assert prompt.version == "prompt_v1"
    system, user = prompt.messages("ok", [], intent.DEFAULT_STRATEGIES)
    assert "$" not in system["content"] + user["content"]
    assert '"strategy"' in system["content"] and '"confidence"' in system["content"]
    assert "(none)" in user["content"]

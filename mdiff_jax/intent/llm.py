"""LLM intent backend for any OpenAI-compatible chat-completions endpoint (standard library HTTP only).

The prompt is the versioned template ``prompt_v1.txt`` (system part, then a ``---- user ----`` line, then the user
part; ``$allowed_strategies``, ``$history`` and ``$utterance`` are filled in). The reply must be one JSON object
``{"strategy": ..., "confidence": ..., "rationale": ...}``; it is parsed strictly (exactly those keys, an allowed
strategy, a confidence in [0, 1], a non-empty rationale; one surrounding Markdown code fence is tolerated).

Transient failures (connection errors, timeouts, HTTP 408/429/5xx, malformed replies) are retried with exponential
back-off; after the last try, or at once for a missing or invalid configuration or another HTTP error, the backend
logs a warning and answers with the offline fall-back backend (embedding by default), saying so in the rationale.
Servers that reject ``response_format`` (HTTP 400) need ``LLMConfig(json_mode=False)``.

Configuration: :class:`LLMConfig`, or the environment variables ``MDIFF_LLM_BASE_URL`` (e.g.
``https://api.openai.com/v1``; ``/chat/completions`` is appended), ``MDIFF_LLM_MODEL`` and ``MDIFF_LLM_API_KEY``.
"""

from __future__ import annotations

import dataclasses
import http.client
import json
import logging
import os
import pathlib
import re
import string
import time
import urllib.error
import urllib.request
from collections.abc import Sequence

from mdiff_jax.intent.decision import Decision

PROMPT_PATH = pathlib.Path(__file__).resolve().with_name("prompt_v1.txt")
ENV_BASE_URL = "MDIFF_LLM_BASE_URL"
ENV_MODEL = "MDIFF_LLM_MODEL"
ENV_API_KEY = "MDIFF_LLM_API_KEY"
_USER_SEPARATOR = "---- user ----"
_ANSWER_KEYS = frozenset({"strategy", "confidence", "rationale"})
_RETRYABLE_STATUS = frozenset({408, 409, 425, 429, 500, 502, 503, 504})
_CODE_FENCE = re.compile(r"^```(?:json)?\s*(?P<body>.*?)\s*```$", re.DOTALL)


class LLMError(RuntimeError):
    """The LLM backend could not produce a valid decision.

    Attributes:
        retryable: whether trying again might help (timeouts, 5xx, malformed replies).
    """

    def __init__(self, message: str, retryable: bool = True):
        super().__init__(message)
        self.retryable = retryable


@dataclasses.dataclass(frozen=True)
class LLMConfig:
    """How to reach the chat-completions endpoint.

    Attributes:
        base_url: endpoint root, e.g. ``http://localhost:8000/v1``; ``/chat/completions`` is appended.
        model: model name sent in the request.
        api_key: sent as ``Authorization: Bearer ...`` when set.
        timeout_s: socket timeout of one request.
        max_retries: extra attempts after the first for retryable failures.
        backoff_s: wait before the first retry; doubled for each further one.
        temperature: sampling temperature (0 for repeatable answers).
        json_mode: send ``response_format: {"type": "json_object"}`` (turn off for servers that reject it).
    """

    base_url: str = ""
    model: str = ""
    api_key: str | None = None
    timeout_s: float = 10.0
    max_retries: int = 2
    backoff_s: float = 0.5
    temperature: float = 0.0
    json_mode: bool = True

    @classmethod
    def from_env(cls, **overrides) -> LLMConfig:
        """Reads ``MDIFF_LLM_BASE_URL``, ``MDIFF_LLM_MODEL`` and ``MDIFF_LLM_API_KEY``; ``overrides`` win."""
        values = {
            "base_url": os.environ.get(ENV_BASE_URL, ""),
            "model": os.environ.get(ENV_MODEL, ""),
            "api_key": os.environ.get(ENV_API_KEY) or None,
        }
        values.update(overrides)
        return cls(**values)

    def missing(self) -> list[str]:
        """Names of the settings that must still be provided."""
        return [
            f"{name} (or ${variable})"
            for name, variable, value in (("base_url", ENV_BASE_URL, self.base_url), ("model", ENV_MODEL, self.model))
            if not value
        ]


@dataclasses.dataclass(frozen=True)
class PromptTemplate:
    """A system/user prompt pair read from a versioned template file.

    Attributes:
        system: the system message template.
        user: the user message template.
        version: the file's stem, e.g. ``prompt_v1``.
    """

    system: string.Template
    user: string.Template
    version: str

    @classmethod
    def load(cls, path: str | os.PathLike[str] = PROMPT_PATH) -> PromptTemplate:
        """Reads a template file.

        Raises:
            ValueError: when the file lacks the ``---- user ----`` separator line.
        """
        path = pathlib.Path(path)
        system, separator, user = path.read_text(encoding="utf-8").partition(f"\n{_USER_SEPARATOR}\n")
        if not separator:
            raise ValueError(f"Prompt template {path} lacks a '{_USER_SEPARATOR}' line")
        return cls(string.Template(system.strip()), string.Template(user.strip()), path.stem)

    def messages(self, utterance: str, history: Sequence[str], strategies: Sequence[str]) -> list[dict[str, str]]:
        """The chat messages for one conversation."""
        history_text = "\n".join(f"{index}. {turn}" for index, turn in enumerate(history, start=1)) or "(none)"
        fields = {"allowed_strategies": ", ".join(strategies), "history": history_text, "utterance": utterance}
        return [
            {"role": "system", "content": self.system.substitute(fields)},
            {"role": "user", "content": self.user.substitute(fields)},
        ]


def parse_answer(content: str, strategies: Sequence[str]) -> Decision:
    """Parses the model's reply strictly.

    Args:
        content: the assistant message text.
        strategies: the allowed strategy names.

    Returns:
        The decision.

    Raises:
        LLMError: when the reply is not exactly one valid answer object.
    """
    text = content.strip()
    fenced = _CODE_FENCE.match(text)
    if fenced:
        text = fenced.group("body")
    try:
        answer = json.loads(text)
    except json.JSONDecodeError as error:
        raise LLMError(f"reply is not JSON ({error.msg}): {content[:200]!r}") from error
    if not isinstance(answer, dict):
        raise LLMError(f"reply is not a JSON object: {content[:200]!r}")
    if set(answer) != _ANSWER_KEYS:
        raise LLMError(f"reply must have exactly the keys {sorted(_ANSWER_KEYS)}, got {sorted(answer)}")
    strategy, confidence, rationale = answer["strategy"], answer["confidence"], answer["rationale"]
    if strategy not in strategies:
        raise LLMError(f"reply names strategy {strategy!r}, not one of {tuple(strategies)}")
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not 0.0 <= confidence <= 1.0:
        raise LLMError(f"reply confidence must be a number in [0, 1], got {confidence!r}")
    if not isinstance(rationale, str) or not rationale.strip():
        raise LLMError("reply rationale must be a non-empty string")
    return Decision(strategy, float(confidence), rationale.strip())


class LLMBackend:
    """Chat-completions intent backend with retries and an offline fall-back (see the module docstring)."""

    name = "llm"

    def __init__(self, config: LLMConfig | None = None, fallback=None, prompt: PromptTemplate | None = None):
        """Creates the backend.

        Args:
            config: endpoint settings; defaults to :meth:`LLMConfig.from_env`.
            fallback: backend used when the LLM fails (anything with ``decide``); defaults to the embedding
                backend, created only when first needed.
            prompt: the prompt template; defaults to ``prompt_v1.txt``.
        """
        self.config = config or LLMConfig.from_env()
        self.prompt = prompt or PromptTemplate.load()
        self._fallback = fallback

    @property
    def fallback(self):
        """The offline backend used on failure."""
        if self._fallback is None:
            from mdiff_jax import intent  # pylint: disable=import-outside-toplevel

            self._fallback = intent.get_backend("embedding")
        return self._fallback

    def decide(self, utterance: str, history: Sequence[str], strategies: Sequence[str]) -> Decision:
        """Asks the LLM; on any failure logs a warning and answers with the fall-back backend."""
        try:
            decision = self.query(utterance, history, strategies)
        except Exception as error:  # pylint: disable=broad-except
            # Any failure, including an unexpected one, must not leave the planner without a strategy.
            logging.warning(
                "LLM intent backend failed (%s: %s); falling back to the %s backend",
                type(error).__name__,
                error,
                self.fallback.name,
            )
            offline = self.fallback.decide(utterance, history, strategies)
            return dataclasses.replace(offline, rationale=f"LLM unavailable ({error}); {offline.rationale}")
        tag = f"[llm {self.config.model}, {self.prompt.version}]"
        return dataclasses.replace(decision, rationale=f"{tag} {decision.rationale}")

    def query(self, utterance: str, history: Sequence[str], strategies: Sequence[str]) -> Decision:
        """Asks the LLM, retrying transient failures.

        Raises:
            LLMError: when no valid decision was obtained.
        """
        missing = self.config.missing()
        if missing:
            raise LLMError(f"not configured: set {', '.join(missing)}", retryable=False)
        body = {
            "model": self.config.model,
            "messages": self.prompt.messages(utterance, history, strategies),
            "temperature": self.config.temperature,
        }
        if self.config.json_mode:
            body["response_format"] = {"type": "json_object"}
        attempts = self.config.max_retries + 1
        for attempt in range(attempts):
            try:
                return parse_answer(self._complete(body), strategies)
            except LLMError as error:
                if not error.retryable or attempt == attempts - 1:
                    raise LLMError(f"{error} (after {attempt + 1} attempt(s))", error.retryable) from error
                logging.info("LLM intent request failed (%s); retrying", error)
                time.sleep(self.config.backoff_s * 2**attempt)
        raise AssertionError("unreachable")

    def _complete(self, body: dict) -> str:
        """One chat-completions request; returns the assistant message text."""
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self.config.api_key:
            headers["Authorization"] = f"Bearer {self.config.api_key}"
        url = self.config.base_url.rstrip("/") + "/chat/completions"
        try:
            request = urllib.request.Request(url, data=json.dumps(body).encode("utf-8"), headers=headers, method="POST")
        except ValueError as error:
            raise LLMError(f"invalid base URL {self.config.base_url!r}: {error}", retryable=False) from error
        try:
            with urllib.request.urlopen(request, timeout=self.config.timeout_s) as response:
                payload = response.read()
        except urllib.error.HTTPError as error:
            raise LLMError(f"HTTP {error.code} from {request.full_url}", error.code in _RETRYABLE_STATUS) from error
        except (urllib.error.URLError, TimeoutError, ConnectionError, http.client.HTTPException) as error:
            raise LLMError(f"request to {request.full_url} failed: {error}") from error
        try:
            content = json.loads(payload)["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError) as error:
            raise LLMError(f"response is not a chat completion: {payload[:200]!r}") from error
        if not isinstance(content, str):
            raise LLMError(f"chat completion has no text content: {payload[:200]!r}")
        return content

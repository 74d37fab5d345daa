"""An OpenAI-compatible chat endpoint (`POST {url}/chat/completions`) as the reasoning LLM,
with the standard library only (urllib). Works with vLLM, llama.cpp's server, TGI, OpenAI.

    chat = OpenAIChatModel("http://127.0.0.1:8000/v1", model="my-model")
    chat.chat([{"role": "user", "content": "hi"}])     # the first choice's message content

The key, if any, is read from the environment variable `key_env` (never from the command
line). Transient failures (connection errors, HTTP 429 / 5xx) are retried `retries` times with
a growing pause; other HTTP errors and replies without `choices[0].message.content` raise
`BackendError` naming the URL and what came back.
"""

from __future__ import annotations

import json
import os
import time
import urllib.error
import urllib.request

from ecot_jax.labeling.errors import LabelingError


class BackendError(LabelingError):
    """A model server failed or answered in an unexpected shape."""


class OpenAIChatModel:
    def __init__(self, url: str, model: str = "default", key_env: str = "OPENAI_API_KEY",
                 timeout: float = 120.0, max_tokens: int = 8192, temperature: float = 0.0,
                 retries: int = 3, backoff_s: float = 1.0):
        self.endpoint = url.rstrip("/") + "/chat/completions"
        self.model, self.timeout, self.max_tokens = model, timeout, max_tokens
        self.temperature, self.retries, self.backoff_s = temperature, retries, backoff_s
        self.key_env = key_env

    def _request(self, messages: list[dict]) -> dict:
        body = json.dumps({"model": self.model, "messages": messages, "max_tokens": self.max_tokens,
                           "temperature": self.temperature}).encode()
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.key_env, "")
        if key:
            headers["Authorization"] = f"Bearer {key}"
        request = urllib.request.Request(self.endpoint, data=body, headers=headers, method="POST")
        with urllib.request.urlopen(request, timeout=self.timeout) as response:
            return json.loads(response.read().decode("utf-8"))

    def chat(self, messages: list[dict]) -> str:
        for attempt in range(self.retries + 1):
            try:
                payload = self._request(messages)
                break
            except urllib.error.HTTPError as error:
                if error.code not in (429, 500, 502, 503, 504) or attempt == self.retries:
                    detail = error.read()[:300].decode("utf-8", "replace")
                    raise BackendError(f"{self.endpoint} answered HTTP {error.code}: {detail}") from None
            except (urllib.error.URLError, TimeoutError, ConnectionError) as error:
                if attempt == self.retries:
                    raise BackendError(f"{self.endpoint} unreachable after {attempt + 1} tries: {error}") from None
            except json.JSONDecodeError as error:
                raise BackendError(f"{self.endpoint} did not answer JSON: {error}") from None
            time.sleep(self.backoff_s * (2 ** attempt))
        try:
            content = payload["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise BackendError(f"{self.endpoint}: no choices[0].message.content in {str(payload)[:300]}") from None
        if not isinstance(content, str):
            raise BackendError(f"{self.endpoint}: message content is {type(content).__name__}, not text")
        return content

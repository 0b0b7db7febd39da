"""An OpenAI-compatible chat-completions backend for the VLM labeller, through the ``openai`` SDK.

One client speaks to OpenAI's API and to the servers that mimic it for open VLMs (vLLM, Ollama,
LM Studio, llama.cpp's server): ``labeller.vlm.base_url`` picks the server. The prompt parts go
in one user message, in order; images as ``data:image/png;base64`` URLs (what every one of those
servers accepts). Retries, breaker, rate limit, cache and audit log are VlmClient's, as for Gemini:
the SDK's own retries are off so that every failure is seen, counted and logged there.
"""

from __future__ import annotations

import base64


def content_parts(parts: list[str | bytes]) -> list[dict]:
    """Prompt text and PNG bytes -> chat-completions content parts, order kept (picture 1 first)."""
    out: list[dict] = []
    for p in parts:
        if isinstance(p, bytes):
            url = "data:image/png;base64," + base64.b64encode(p).decode("ascii")
            out.append({"type": "image_url", "image_url": {"url": url}})
        else:
            out.append({"type": "text", "text": p})
    return out


class OpenAIBackend:
    name = "openai"

    def __init__(self, model: str, api_key: str, base_url: str | None, timeout_s: float, temperature: float):
        import openai

        # max_retries=0: VlmClient retries with its own backoff and logs each attempt.
        self.client = openai.OpenAI(api_key=api_key, base_url=base_url, timeout=timeout_s, max_retries=0)
        self.model, self.temperature = model, temperature

    def generate(self, parts: list[str | bytes]) -> str:
        resp = self.client.chat.completions.create(
            model=self.model, temperature=self.temperature,
            messages=[{"role": "user", "content": content_parts(parts)}])
        if not resp.choices:
            return ""  # an empty answer: a counted parse failure, never a label
        return resp.choices[0].message.content or ""

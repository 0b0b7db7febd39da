"""A local stand-in for an OpenAI-compatible chat-completions server (what vLLM, Ollama and OpenAI
speak): POST <base>/chat/completions with messages whose content is text and image_url parts. It
answers from a scripted plan and records every request (path, headers, body), like fake_gemini.py."""

from __future__ import annotations

import time
from collections import deque

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from tests.local_server import ThreadedServer


def _reply(model: str, text: str) -> dict:
    return {"id": "chatcmpl-fake", "object": "chat.completion", "created": int(time.time()), "model": model,
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}],
            "usage": {"prompt_tokens": 10, "completion_tokens": 1, "total_tokens": 11}}


class FakeOpenAI:
    """plan items: ("text", s) | ("status", code) | ("sleep", seconds, s). With the plan empty, a
    describe prompt gets a description and an answer prompt gets ``answer``."""

    def __init__(self, answer: str = "1"):
        self.plan: deque = deque()
        self.answer = answer
        self.requests: list[dict] = []
        self.app = FastAPI()
        self.app.add_api_route("/{prefix:path}/chat/completions", self._handle, methods=["POST"])
        self._server = ThreadedServer(self.app)

    async def _handle(self, prefix: str, request: Request):
        body = await request.json()
        self.requests.append({"path": request.url.path, "headers": dict(request.headers), "body": body})
        model = body.get("model", "")
        item = self.plan.popleft() if self.plan else None
        if item is None:
            if any("Reply with a single character" in t for t in self.texts(self.requests[-1])):
                return JSONResponse(_reply(model, self.answer))
            return JSONResponse(_reply(model, "Picture 1 shows the gripper far away; picture 2 shows it closer."))
        if item[0] == "status":
            return JSONResponse({"error": {"message": "scripted failure", "type": "server_error", "code": None}},
                                status_code=item[1])
        if item[0] == "sleep":
            time.sleep(item[1])
        return JSONResponse(_reply(model, item[-1]))

    def start(self, port: int) -> str:
        """Serves at http://127.0.0.1:PORT/v1 (the base_url an OpenAI client is given)."""
        self._server.serve(port)
        return f"http://127.0.0.1:{port}/v1"

    def stop(self) -> None:
        self._server.stop()

    @staticmethod
    def parts(req: dict) -> list[dict]:
        return [p for m in req["body"]["messages"] for p in (m["content"] if isinstance(m["content"], list)
                                                             else [{"type": "text", "text": m["content"]}])]

    @classmethod
    def texts(cls, req: dict) -> list[str]:
        return [p["text"] for p in cls.parts(req) if p["type"] == "text"]

    @classmethod
    def images(cls, req: dict) -> list[str]:
        """The image_url parts' URLs, in order."""
        return [p["image_url"]["url"] for p in cls.parts(req) if p["type"] == "image_url"]

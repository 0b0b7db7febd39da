"""A local stand-in for the Gemini REST API (the one thing that cannot exist here).

It speaks the wire format both SDKs use — POST /{v1|v1beta}/models/<model>:generateContent with
JSON contents of text and inline_data parts — and answers from a scripted plan, recording every
request (path, headers, body) so tests can check what the SDKs actually sent.
"""

from __future__ import annotations

import time
from collections import deque

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from tests.local_server import ThreadedServer


def _reply(text: str) -> dict:
    return {"candidates": [{"content": {"role": "model", "parts": [{"text": text}]}, "finishReason": "STOP",
                            "index": 0}],
            "usageMetadata": {"promptTokenCount": 10, "candidatesTokenCount": 1, "totalTokenCount": 11}}


class FakeGemini:
    """plan items: ("text", s) | ("status", code) | ("sleep", seconds, s). When the plan is empty,
    ``default`` answers: a description for describe prompts, else ``answer``."""

    def __init__(self, answer: str = "1"):
        self.plan: deque = deque()
        self.answer = answer
        self.requests: list[dict] = []
        self.app = FastAPI()
        self.app.add_api_route("/{version}/models/{model_action:path}", self._handle, methods=["POST"])
        self._server = ThreadedServer(self.app)

    async def _handle(self, version: str, model_action: str, request: Request):
        body = await request.json()
        self.requests.append({"version": version, "model_action": model_action, "headers": dict(request.headers),
                              "body": body, "query": str(request.url.query)})
        item = self.plan.popleft() if self.plan else None
        if item is None:
            texts = [p.get("text", "") for c in body.get("contents", []) for p in c.get("parts", [])]
            if any("Reply with a single character" in t for t in texts):
                return JSONResponse(_reply(self.answer))
            return JSONResponse(_reply("Picture 1 shows the gripper far away; picture 2 shows it closer."))
        if item[0] == "status":
            return JSONResponse({"error": {"code": item[1], "message": "scripted failure", "status": "UNAVAILABLE"}},
                                status_code=item[1])
        if item[0] == "sleep":
            time.sleep(item[1])
            return JSONResponse(_reply(item[2]))
        return JSONResponse(_reply(item[1]))

    def start(self, port: int) -> str:
        self._server.serve(port)
        return f"http://127.0.0.1:{port}"

    def stop(self) -> None:
        self._server.stop()

    @staticmethod
    def parts(req: dict) -> list[dict]:
        return [p for c in req["body"]["contents"] for p in c["parts"]]

"""A fake LLM server for tests: FastAPI + uvicorn on 127.0.0.1 speaking both the Ollama
(``/api/chat``) and the OpenAI-compatible (``/v1/chat/completions``) APIs, so the real clients
and the real HTTP path are exercised."""

from __future__ import annotations

import json
import socket
import threading
import time

import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response


def good(a0="CRAFT_PICKAXE", a1="CRAFT_PICKAXE") -> str:
    return json.dumps(
        {"dag_check": "wood and stone are had", "agent_0_option": a0, "agent_1_option": a1}
    )


class FakeLLMServer:
    """One server speaking both APIs; ``script`` is a list of behaviours, one per request
    (the last one repeats): a reply text, or "500", or ("slow", seconds, text), or "schema"
    (a reply that follows the JSON schema the request sent: the first choice of each enum,
    1.0 for numbers, "ok" for text, as a server that enforces its format would)."""

    def __init__(self):
        self.script: list = [good()]
        self.requests: list[dict] = []
        self.headers: list[dict] = []
        app = FastAPI()

        @app.post("/api/chat")
        async def chat(req: Request):
            return await self._answer(req, ollama=True)

        @app.post("/v1/chat/completions")
        async def completions(req: Request):
            return await self._answer(req, ollama=False)

        @app.get("/api/tags")
        async def tags():
            return {"models": [{"name": "qwen2.5:7b", "model": "qwen2.5:7b", "size": 1,
                                "digest": "0", "modified_at": "2026-12-13T00:00:00Z"}]}  # fmt: skip

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        cfg = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(cfg)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    async def _answer(self, req: Request, *, ollama: bool):
        body = await req.json()
        self.requests.append(body)
        self.headers.append(dict(req.headers))
        i = min(len(self.requests) - 1, len(self.script) - 1)
        what = self.script[i]
        if what == "500":
            return JSONResponse({"error": "model crashed"}, status_code=500)
        if what == "404":  # Ollama's answer while the model is not pulled yet
            return JSONResponse({"error": f'model "{body["model"]}" not found, try pulling it '
                                 "first"}, status_code=404)  # fmt: skip
        if isinstance(what, tuple):  # ("slow", seconds, text)
            import asyncio

            await asyncio.sleep(what[1])
            what = what[2]
        if what == "schema":
            what = json.dumps(from_schema(body, ollama=ollama))
        if ollama:
            out = {"model": body["model"], "created_at": "2026-12-13T00:00:00Z",
                   "message": {"role": "assistant", "content": what}, "done": True}  # fmt: skip
        else:
            out = {"id": "x", "object": "chat.completion", "model": body["model"],
                   "choices": [{"index": 0, "message": {"role": "assistant", "content": what},
                                "finish_reason": "stop"}]}  # fmt: skip
        # json.dumps escapes non-ASCII: a reply holding a lone surrogate goes out as a "\udcff"
        # escape, as a real server may send it (FastAPI's own encoder would raise on it)
        return Response(json.dumps(out), media_type="application/json")

    def __enter__(self):
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started:
            if time.monotonic() > deadline:
                raise RuntimeError("fake server did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(timeout=5)


def from_schema(body: dict, *, ollama: bool) -> dict:
    """A reply object that satisfies the JSON schema a chat request carried."""
    if ollama:
        schema = body.get("format") or {}
    else:
        schema = ((body.get("response_format") or {}).get("json_schema") or {}).get("schema") or {}
    out: dict = {}
    for key, prop in (schema.get("properties") or {}).items():
        if "enum" in prop:
            out[key] = prop["enum"][0]
        elif prop.get("type") == "number":
            out[key] = 1.0
        else:
            out[key] = "ok"
    return out

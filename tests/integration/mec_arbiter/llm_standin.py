"""A STAND-IN for an OpenAI-compatible chat-completions server, for the llm reasoner's tests only.

It is not a language model: its answer is scripted by the `model` name of the request —
`standin-ack` (ACK), `standin-plan` (PLAN: the requested plan after a 1 s hold in the current lane),
`standin-garbage` (prose, not JSON), `standin-slow` (sleeps `slow_s` before an ACK), `standin-unsafe-ack`
(ACK whatever the facts say), `standin-bad-plan` (PLAN with a 3-lane jump). Every request body is kept in
`requests` so tests can check what the client sends (response_format, max_tokens, seed).
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


def _completion(model: str, content: str) -> dict[str, Any]:
    return {
        "id": "standin-1",
        "object": "chat.completion",
        "created": 0,
        "model": model,
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
    }


def scripted_answer(body: dict[str, Any]) -> str:
    """The content the stand-in answers for one request body."""
    model = body.get("model", "")
    if model == "standin-garbage":
        return "Sure! The plan looks great to me, go ahead."
    if model in ("standin-ack", "standin-slow", "standin-unsafe-ack"):
        return json.dumps({"kind": "ACK", "plan": None, "rationale": "stand-in: approve as proposed"})
    facts = json.loads(body["messages"][-1]["content"])
    lane = facts["request"]["state"]["lane"]
    plan = facts["request"]["plan"]
    if model == "standin-bad-plan":
        revised = [{"target_lane": min(lane + 3, 8), "speed_mps": plan[0]["speed_mps"], "hold_s": 2.5}]
    else:
        revised = [{"target_lane": lane, "speed_mps": plan[0]["speed_mps"], "hold_s": 1.0}, *plan]
    return json.dumps({"kind": "PLAN", "plan": {"primitives": revised}, "rationale": "stand-in: wait 1 s first"})


class StandIn:
    """Serve the stand-in on 127.0.0.1:`port` in a background thread; use as a context manager."""

    def __init__(self, port: int, slow_s: float = 3.0) -> None:
        self.requests: list[dict[str, Any]] = []
        standin = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's naming
                length = int(self.headers.get("Content-Length", "0"))
                body = json.loads(self.rfile.read(length) or b"{}")
                standin.requests.append(body)
                if not self.path.endswith("/chat/completions"):
                    self.send_error(404)
                    return
                if body.get("model") == "standin-slow":
                    time.sleep(slow_s)
                payload = json.dumps(_completion(body.get("model", ""), scripted_answer(body))).encode()
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (timeout): fine

            def log_message(self, *args: Any) -> None:
                pass

        self._server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self._server.daemon_threads = True
        self._thread = threading.Thread(target=self._server.serve_forever, name="llm-standin", daemon=True)
        self.url = f"http://127.0.0.1:{port}/v1"

    def __enter__(self) -> StandIn:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)

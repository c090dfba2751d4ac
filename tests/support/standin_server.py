"""A stand-in server that speaks the wire protocol on loopback (HTTP /readyz, /v1/info, /v1/act, /metrics and a
WebSocket on its own port), for testing the clients' timeouts, reconnects and decoding and the load-test runner.

It answers with fixed waypoints (the policy is not under test where it is used; the real service is exercised by
tests/e2e). Per frame it can be told to answer late (speed == SLOW) or to drop the connection (speed == DROP);
it takes the language branch when the mode is language, or in gate mode when speed >= LANGUAGE_SPEED.
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import websockets.sync.server

from bluevla.clients.protocol import loads_json, packb, parse_observation, unpackb

SLOW, DROP = 99.0, 77.0
LATE_S = 0.8  # how late a SLOW reply comes; client timeouts in these tests are 0.3 s
LANGUAGE_SPEED = 8.0  # m/s: in gate mode, frames at least this fast take the language branch
BRANCH_S = {"language": 0.04, "direct": 0.01}  # seconds each branch "computes"
METADATA = {"server": "stand-in", "backbone": "none", "image_size": [8, 16], "gate_kind": "none",
            "gate_sha256": None, "threshold": 0.5, "hidden_size": 4}


def takes_language(obs) -> bool:
    return obs.mode == "language" or (obs.mode == "gate" and obs.speed >= LANGUAGE_SPEED and obs.speed != SLOW)


def timing(language: bool) -> dict:
    """server_timing as the service sends it: the policy's total, the queue wait, the whole server time."""
    total = 1000.0 * BRANCH_S["language" if language else "direct"]
    return {"total_ms": total, "queue_ms": 0.25, "request_ms": total + 0.5}


def reply_for(obs, binary: bool) -> dict:
    language = takes_language(obs)
    route = np.tile(np.array([[1.0, 0.0]], np.float32), (20, 1)).cumsum(axis=0)  # (20, 2)
    wps = np.tile(np.array([[0.5, 0.0]], np.float32), (10, 1)).cumsum(axis=0)
    reply = {"route": route if binary else route.tolist(), "speed_wps": wps if binary else wps.tolist(),
             "text": "ok" if language else "", "gate_prob": 0.9 if language else 0.1, "language": language,
             "branch": "language" if language else "direct", "mode": obs.mode,
             "server_timing": timing(language), "request_id": "x"}
    if obs.frame is not None:
        reply["frame"] = obs.frame
    return reply


class StandIn:
    """HTTP (/readyz, /v1/info, /v1/act, /metrics) and WebSocket stand-ins on two loopback ports."""

    def __init__(self, not_ready_polls: int = 0, branch_delay: bool = False):
        self.not_ready_polls = not_ready_polls
        self.branch_delay = branch_delay  # sleep BRANCH_S per frame, like a policy whose branches cost differently
        self.acts = 0
        self.frames = {"language": 0, "direct": 0}  # what /metrics reports
        self._lock = threading.Lock()
        stand_in = self

        def answer(obs) -> dict:
            branch = "language" if takes_language(obs) else "direct"
            if stand_in.branch_delay:
                time.sleep(BRANCH_S[branch])
            with stand_in._lock:
                stand_in.acts += 1
                stand_in.frames[branch] += 1
            return branch

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def _send(self, status: int, body: bytes, content_type: str) -> None:
                self.send_response(status)
                self.send_header("content-type", content_type)
                self.send_header("content-length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):
                if self.path == "/readyz":
                    ready = stand_in.not_ready_polls <= 0
                    stand_in.not_ready_polls -= 1
                    self._send(200 if ready else 503, b"{}", "application/json")
                elif self.path == "/metrics":
                    text = "".join(f'bluevla_frames_total{{branch="{b}"}} {n:.1f}\n'
                                   for b, n in stand_in.frames.items())
                    self._send(200, text.encode(), "text/plain")
                else:
                    self._send(200, json.dumps(METADATA).encode(), "application/json")

            def do_POST(self):
                data = self.rfile.read(int(self.headers["content-length"]))
                binary = "msgpack" in self.headers["content-type"]
                try:
                    obs = parse_observation(unpackb(data) if binary else loads_json(data), from_json=not binary)
                except ValueError as exc:
                    self._send(exc.status, json.dumps(exc.to_wire()).encode(), "application/json")
                    return
                if obs.speed == SLOW:
                    time.sleep(LATE_S)
                answer(obs)
                reply = reply_for(obs, binary)
                if binary:
                    self._send(200, packb(reply), "application/msgpack")
                else:
                    self._send(200, json.dumps(reply).encode(), "application/json")

        def ws_handler(conn):
            conn.send(packb(METADATA))
            for message in conn:
                try:
                    obs = parse_observation(unpackb(message))
                except ValueError as exc:
                    conn.send(json.dumps(exc.to_wire()))  # in-band text error; the connection stays open
                    continue
                if obs.speed == DROP:
                    return
                if obs.speed == SLOW:
                    time.sleep(LATE_S)
                answer(obs)
                try:
                    conn.send(packb(reply_for(obs, True)))
                except websockets.exceptions.ConnectionClosed:
                    return

        self.http = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.ws = websockets.sync.server.serve(ws_handler, "127.0.0.1", 0, compression=None, max_size=None)
        self._threads = [threading.Thread(target=self.http.serve_forever, args=(0.05,), daemon=True),
                         threading.Thread(target=self.ws.serve_forever, daemon=True)]
        for t in self._threads:
            t.start()
        self.url = f"http://127.0.0.1:{self.http.server_address[1]}"
        # the WebSocket stand-in listens on its own port; /readyz is asked of the HTTP one
        self.ws_port = self.ws.socket.getsockname()[1]

    def close(self) -> None:
        self.http.shutdown()
        self.http.server_close()
        self.ws.shutdown()

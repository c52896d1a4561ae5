"""``pam_control.rest``: the commands' one HTTP call, against a real local HTTP server."""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from pam_control.rest import request, request_json


class _Handler(BaseHTTPRequestHandler):
    def log_message(self, *_args: object) -> None:
        pass

    def _reply(self, status: int, body: bytes, ctype: str = "application/json") -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:
        if self.path == "/text":
            self._reply(200, b"k,t\n0,0\n", "text/csv")
        elif self.path == "/empty":
            self._reply(200, b"")
        elif self.path == "/missing":
            self._reply(404, b'{"message": "no such thing", "detail": null}')
        else:
            seen = {
                "auth": self.headers.get("Authorization"),
                "ctype": self.headers.get("Content-Type"),
            }
            self._reply(200, json.dumps(seen).encode())

    def do_POST(self) -> None:
        n = int(self.headers.get("Content-Length", "0"))
        body = json.loads(self.rfile.read(n))
        self._reply(200, json.dumps({"got": body, "ctype": self.headers["Content-Type"]}).encode())


@pytest.fixture(scope="module")
def base() -> Iterator[str]:
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def test_json_both_ways_with_the_token(base: str) -> None:
    assert request_json("GET", f"{base}/", "T") == (
        200,
        {"auth": "Bearer T", "ctype": None},  # no body, no content type
    )
    status, rep = request_json("POST", f"{base}/", None, {"a": 1.5, "b": [1, 2]})
    assert status == 200
    assert rep == {"got": {"a": 1.5, "b": [1, 2]}, "ctype": "application/json"}


def test_an_error_status_is_returned_not_raised(base: str) -> None:
    status, rep = request_json("GET", f"{base}/missing")
    assert status == 404
    assert rep["message"] == "no such thing"


def test_text_and_empty_bodies(base: str) -> None:
    assert request_json("GET", f"{base}/text") == (200, "k,t\n0,0\n")
    assert request_json("GET", f"{base}/empty") == (200, None)
    assert request("GET", f"{base}/text") == (200, b"k,t\n0,0\n")


def test_an_unreachable_server_is_one_oserror_naming_it() -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/api/status"
    with pytest.raises(OSError, match=rf"^cannot reach the server at {url}: "):
        request("GET", url, timeout_s=2.0)
    with pytest.raises(OSError, match=rf"^cannot reach the server at http://x:{port}: "):
        request("GET", url, timeout_s=2.0, server=f"http://x:{port}")

"""An HTTP client for the live app's tests that sends what the app's own pages send.

Same-origin headers (``Origin`` and ``Host`` of the server), any body and Content-Type,
and optionally a chunked body (no Content-Length), which ``urllib`` cannot send.
"""

from __future__ import annotations

import http.client
import json
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

JSON = "application/json"


@dataclass(frozen=True)
class Answer:
    status: int
    content_type: str
    body: bytes

    @property
    def json(self) -> Any:
        return json.loads(self.body)

    @property
    def error(self) -> str:
        return self.json["error"]


def send(
    port: int,
    method: str,
    path: str,
    body: bytes | dict | list | None = None,
    content_type: str | None = JSON,
    *,
    chunks: Iterable[bytes] | None = None,
    timeout_s: float = 30.0,
    read: bool = True,
) -> Answer:
    """One request as a same-origin page sends it; ``chunks`` sends a chunked body."""
    if isinstance(body, dict | list):
        body = json.dumps(body).encode()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
    headers = {"Origin": f"http://127.0.0.1:{port}"}
    if content_type is not None and (body is not None or chunks is not None):
        headers["Content-Type"] = content_type
    try:
        if chunks is not None:
            conn.request(method, path, body=chunks, headers=headers, encode_chunked=True)
        else:
            conn.request(method, path, body=body, headers=headers)
        r = conn.getresponse()
        data = r.read() if read else r.read(256)
        return Answer(r.status, r.getheader("Content-Type", ""), data)
    finally:
        conn.close()

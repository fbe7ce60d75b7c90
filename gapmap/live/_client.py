"""A Python client of the live view: `read_events(url)` follows a run (``gapmap run ... --live``) without a browser.

It reads the page's Server-Sent Events (``/events``, `gapmap.live._server`) and yields each ``state`` event's JSON,
the same as ``/state.json`` (`LiveState.snapshot`: ``frames``, ``poses``, ``counters``, ``tiles``, ...), as it
arrives. Standard library only.
"""

from __future__ import annotations

import json
import urllib.request
from collections.abc import Iterator


def read_events(url: str, stop_after: int | None = None, timeout: float = 600.0) -> Iterator[dict]:
    """The ``state`` events of one connection to the live view at ``url`` (the page's address, or its ``/events``),
    parsed, until the server ends the stream (the run is done and its final map sent; a connection after that gets
    ``204 No Content``: nothing) or ``stop_after`` events were read (the connection then closes, as a browser tab
    that goes away). ``timeout``: seconds one read may wait (the server sends a keep-alive every 10 s). A server
    that is gone raises `OSError` (`urllib.error.URLError`)."""
    if not url.rstrip("/").endswith("/events"):
        url = url.rstrip("/") + "/events"
    read = 0
    with urllib.request.urlopen(url, timeout=timeout) as r:
        if r.status == 204:
            return
        event, data = "message", []
        for raw in r:
            line = raw.decode("utf-8").rstrip("\r\n")
            if line.startswith("data:"):
                data.append(line[5:].removeprefix(" "))
            elif line.startswith("event:"):
                event = line[6:].strip()
            elif line == "":  # an event ends (a comment or a retry line alone carries none)
                if data and event in ("state", "message"):
                    yield json.loads("\n".join(data))
                    read += 1
                    if stop_after is not None and read >= stop_after:
                        return
                event, data = "message", []

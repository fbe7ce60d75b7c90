"""The live view's web server: the standard library's `ThreadingHTTPServer`, the page and Server-Sent Events.

Routes (everything served by gapmap: the page fetches nothing from elsewhere, it works offline):

- ``/`` the page (``static/index.html``, ``app.js``, ``style.css``);
- ``/state.json``: `LiveState.snapshot` (what the page draws);
- ``/events``: Server-Sent Events, one ``state`` event (the same JSON) at connection and after every change (at most
  ``MAX_RATE_HZ`` a second, a comment every ``KEEPALIVE_S`` in between); once the run has ended and the final map is
  sent the stream closes and a reconnection gets ``204 No Content`` (browsers then stop reconnecting, the page keeps
  the final map; a reload fetches it again from ``/state.json``);
- ``/tile/I_J.jpg`` a tile of the live mosaic (`LiveCanvas`), ``/mosaic.jpg`` the whole live mosaic,
  ``/latest.jpg`` the newest frame, ``/coverage.png`` the coverage layer (BGRA).

Each request has a thread of its own (daemon threads): a browser that connects, disconnects or reloads at any moment
costs its own thread only; a write to a closed connection ends that request quietly. Nothing here runs on the
mapping thread: the state is fed by the mapper subscription's own thread (`OnlineMapper.subscribe`).
"""

from __future__ import annotations

import errno
import json
import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from .._errors import InputError
from ._state import LiveState

STATIC = Path(__file__).with_name("static")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8"}
MAX_RATE_HZ = 5.0
# the view folds in updates at most this often: meanwhile the mailbox merges them, so a fast survey costs the view
# (and the GIL the mapping thread needs) one pass per interval, not one per frame
APPLY_EVERY_S = 0.2
KEEPALIVE_S = 10.0
_TILE = re.compile(r"^/tile/(-?\d+)_(-?\d+)\.jpg$")


class _Handler(BaseHTTPRequestHandler):
    server_version = "gapmap-live"
    state: LiveState  # set on the subclass `LiveServer` makes
    stopping: threading.Event

    def log_message(self, format, *args) -> None:  # noqa: A002 - the stdlib's name
        pass  # a request is not news: the terminal keeps the progress bar

    def _send(self, code: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def do_HEAD(self) -> None:  # noqa: N802 - the stdlib's name
        self.do_GET()

    def do_GET(self) -> None:  # noqa: N802 - the stdlib's name
        try:
            self._route(self.path.split("?", 1)[0])
        except (BrokenPipeError, ConnectionResetError, ConnectionAbortedError, TimeoutError):
            pass  # the browser went away (closed, reloaded): nothing to do
        except OSError as e:
            if e.errno not in (errno.EPIPE, errno.ECONNRESET):
                raise

    def _route(self, path: str) -> None:
        st = self.state
        if path in ("/", "/index.html"):
            path = "/index.html"
        name = path.lstrip("/")
        if name in ("index.html", "app.js", "style.css"):
            self._send(200, (STATIC / name).read_bytes(), _TYPES[Path(name).suffix])
        elif path == "/state.json":
            self._send(200, json.dumps(st.snapshot()).encode(), "application/json")
        elif path == "/events":
            self._events()
        elif (m := _TILE.match(path)) is not None:
            self._image(st.image("tile", (int(m.group(1)), int(m.group(2)))), "image/jpeg", cache=True)
        elif path == "/latest.jpg":
            self._image(st.image("latest"), "image/jpeg")
        elif path == "/mosaic.jpg":
            self._image(st.image("mosaic"), "image/jpeg")
        elif path == "/coverage.png":
            self._image(st.image("coverage"), "image/png")
        else:
            self._send(404, b"not found\n", "text/plain")

    def _image(self, data: bytes | None, ctype: str, cache: bool = False) -> None:
        if data is None:
            self._send(404, b"not yet\n", "text/plain")
        else:
            self._send(200, data, ctype, cache)  # tiles: the page asks ?v=VERSION, so a cached one is never stale

    def _events(self) -> None:
        st = self.state
        with st.lock:
            ended = st.done is not None and st.final
        if ended:  # the final map is on the page already (or a reload fetches /state.json): stop reconnecting
            self.send_response(204)
            self.end_headers()
            return
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(b"retry: 1000\n\n")
        sent = -1
        while not self.stopping.is_set():
            with st.lock:
                st.changed.wait_for(lambda: st.version != sent or self.stopping.is_set(), KEEPALIVE_S)
                version, ended = st.version, st.done is not None and st.final
            if version == sent:
                self.wfile.write(b": keepalive\n\n")
                self.wfile.flush()
                continue
            body = json.dumps(st.snapshot()).encode()
            self.wfile.write(b"event: state\ndata: " + body + b"\n\n")
            self.wfile.flush()
            sent = version
            if ended:
                return
            self.stopping.wait(1.0 / MAX_RATE_HZ)


class LiveServer:
    """``gapmap run --live``: binds ``host:port`` at once (a port in use is an `InputError`, before any mapping),
    serves `LiveState` from a daemon thread; `attach` subscribes to a mapper, `finish_run` marks the end, `close`
    stops serving. ``port`` 0: a free port (`url` says which)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, preview_px: int = 160,
                 max_pixels: int = 4_000_000):
        self.state = LiveState(max_pixels)
        self.preview_px = int(preview_px)
        self.stopping = threading.Event()
        handler = type("LiveHandler", (_Handler,), {"state": self.state, "stopping": self.stopping})
        try:
            self.httpd = ThreadingHTTPServer((host, int(port)), handler)
        except OSError as e:
            why = "is in use" if e.errno == errno.EADDRINUSE else f"cannot be opened ({e.strerror or e})"
            raise InputError(f"--live: port {port} on {host} {why}; choose another with --live PORT") from None
        self.httpd.daemon_threads = True
        self.host, self.port = host, int(self.httpd.server_address[1])
        self.subscription = None
        self._backfilling: threading.Thread | None = None
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="gapmap-live", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def attach(self, mapper, source=None) -> None:
        """Subscribe to ``mapper``'s updates (`run_mapping`'s ``watch``); ``source``: for its drop counters. A
        resumed run's mapper holds frames already: the first update is its map, and their previews are read again
        from ``source`` (`FrameReader.earlier`) on a thread of its own (`_backfill`)."""
        self.state.source = source
        names = list(mapper.names)

        def apply(update) -> None:
            self.state.apply(update)
            if not update.final:
                self.stopping.wait(APPLY_EVERY_S)

        self.subscription = mapper.subscribe(preview_px=self.preview_px, callback=apply)
        if names and hasattr(source, "earlier"):
            self._backfilling = threading.Thread(target=self._backfill, args=(source, names), daemon=True,
                                                 name="gapmap-live-backfill")
            self._backfilling.start()

    def _backfill(self, source, names: list[str], batch: int = 16) -> None:
        """The previews of the frames mapped before the resume, ``batch`` at a time into the state (the mapper
        keeps no images). A frame that cannot be read again stays undrawn; the run is never disturbed."""
        from .._input_digest import MappedFrames
        from .._updates import preview

        got: dict = {}
        try:
            for k, image in MappedFrames(source.earlier(names), names):
                if self.stopping.is_set():
                    return
                got[k] = preview(image, self.preview_px)
                if len(got) >= batch:
                    self.state.add_previews(got)
                    got = {}
        except Exception as e:  # noqa: BLE001 - the view misses those frames; the run goes on
            import sys

            print(f"gapmap: warning: the live view cannot draw the frames mapped before ({type(e).__name__}: {e})",
                  file=sys.stderr)
        if got:
            self.state.add_previews(got)

    def finish_run(self, report: dict | None) -> None:
        """The run ended with ``report`` (None: failed or interrupted); waits briefly for the final update."""
        if self._backfilling is not None:  # the final map shows every frame
            self._backfilling.join(timeout=30.0)
        if self.subscription is not None:
            if report is None:  # no final update is coming
                self.subscription.close()
            self.subscription.join(timeout=10.0)
            if self.subscription.error is not None:  # the view stopped following; the run itself is unharmed
                import sys

                e = self.subscription.error
                print(f"gapmap: warning: the live view stopped updating ({type(e).__name__}: {e})", file=sys.stderr)
        self.state.finish_run(report)

    def linger(self, seconds: float | None) -> None:
        """Keep serving the final map for ``seconds`` (None: until Ctrl-C or SIGTERM, either ends it cleanly)."""
        import signal
        import sys
        import time

        if seconds is not None and seconds <= 0:
            return
        how = "until Ctrl-C" if seconds is None else f"for {seconds:g} s (Ctrl-C ends it sooner)"
        print(f"gapmap: the live view at {self.url} shows the final map {how}", file=sys.stderr, flush=True)

        def stop(signum, frame):
            raise KeyboardInterrupt

        try:
            previous = signal.signal(signal.SIGTERM, stop)
        except ValueError:  # not the main thread: no signal handlers there
            previous = None
        try:
            deadline = None if seconds is None else time.monotonic() + seconds
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.2 if deadline is None else max(min(0.2, deadline - time.monotonic()), 0.0))
        except KeyboardInterrupt:
            pass
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)

    def close(self) -> None:
        self.stopping.set()
        with self.state.lock:
            self.state.changed.notify_all()
        if self.subscription is not None:
            self.subscription.close()
        self.httpd.shutdown()
        self.httpd.server_close()

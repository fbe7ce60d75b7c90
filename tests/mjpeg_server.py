"""A test's own MJPEG stream over HTTP (``multipart/x-mixed-replace``) on 127.0.0.1, what an IP camera serves:
used by tests/test_sources.py and benchmarks/bench_live.py."""

from __future__ import annotations

import http.server
import threading
import time
from pathlib import Path


class MJPEGServer:
    """``http://127.0.0.1:PORT/stream.mjpg``: the files as one multipart/x-mixed-replace stream per connection, at
    ``fps`` (0: as fast as the client reads), then the connection closes (the stream ends); ``cut``: it closes in
    the middle of one more frame (a camera unplugged, a network gone); ``port``: 0 picks a free one (another
    server on a closed one's port serves the same URL: a resumed run's input)."""

    def __init__(self, files: list[Path], fps: float = 0.0, cut: bool = False, port: int = 0):
        frames = [f.read_bytes() for f in files]
        self.sent = 0

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_GET(h):
                if h.path != "/stream.mjpg":
                    h.send_error(404)
                    return
                h.send_response(200)
                h.send_header("Content-Type", "multipart/x-mixed-replace; boundary=gapmapframe")
                h.end_headers()
                t0 = time.monotonic()
                try:
                    for k, data in enumerate(frames):
                        if fps:
                            time.sleep(max(0.0, t0 + k / fps - time.monotonic()))
                        h.wfile.write(b"--gapmapframe\r\nContent-Type: image/jpeg\r\n"
                                      + f"Content-Length: {len(data)}\r\n\r\n".encode() + data + b"\r\n")
                        h.wfile.flush()
                        server.sent += 1
                    if cut:
                        h.wfile.write(b"--gapmapframe\r\nContent-Type: image/jpeg\r\nContent-Length: 99999\r\n\r\n"
                                      + frames[0][:500])
                        h.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    pass

        server = self
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/stream.mjpg"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()

"""The live view of a mapping run: ``gapmap run ... --live [PORT]`` serves a page on 127.0.0.1 that follows the map
while it is made (the mosaic so far, the trajectory with its uncertainty, links and gaps, the pieces, the coverage,
the newest frame, the counters) and keeps showing the final map after the run.

`LiveServer` (the web server, `_server`), `LiveState` (what the page shows, `_state`), `LiveCanvas` (the tiles of the
live mosaic, `_canvas`). The map updates come from `gapmap.OnlineMapper.subscribe`, which a Python user can read
directly to drive a display of their own; `read_events` follows a running view's event stream from Python.
"""

from ._canvas import TILE, LiveCanvas
from ._client import read_events
from ._server import LiveServer
from ._state import LiveState

__all__ = ["LiveCanvas", "LiveServer", "LiveState", "TILE", "read_events"]

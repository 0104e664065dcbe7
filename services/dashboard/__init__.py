"""`dcmg dashboard`: the live web page of a running grid (services/dashboard/server.py).

`state` holds the control side's view of the grid and builds the page's frames (pure
Python); `server` is the zenoh client and the HTTP server; `static/` the page itself
(hand-written HTML, JavaScript and CSS, shipped as package data)."""

from .server import add_parser, main, run  # noqa: F401 (the `dcmg dashboard` subcommand)

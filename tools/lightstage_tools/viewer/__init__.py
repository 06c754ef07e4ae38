"""``lightstage view``: the lighting TD's interactive relight tool, a local web app.

:mod:`.session` holds the one in-memory USD stage (the asset, a camera, a DomeLight), its
scene reader and renderer, and what the page asks of them; :mod:`.server` serves the page
(``static/``: plain HTML, JavaScript and CSS, no build step, nothing from the network) and a
small API. See docs/view.md.
"""

from .server import ViewServer, serve, start
from .session import ViewSession, ViewState

__all__ = ["ViewServer", "ViewSession", "ViewState", "serve", "start"]

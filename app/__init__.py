"""polarmpc's browser app on viser: drag the target, tune the MPC, watch the robot drive there.

Start it with ``polarmpc app`` or ``python -m app`` (see :func:`app.server.main`), or
programmatically with :func:`app.server.start`. Modules, one concept each:

- :mod:`~app.server`: command line, viser server (127.0.0.1, share button hidden), start/stop
- :mod:`~app.state`: the request types and the single simulation loop that owns the state
- :mod:`~app.scene`: robot model, gizmos (``/robot``, ``/start``, ``/target``), trail, ghosts, preview
- :mod:`~app.panel`: tuning panel and run controls (callbacks -> validated requests)
- :mod:`~app.plots`: uPlot charts
- :mod:`~app.sim`: sample-by-sample closed loop and horizon prediction (no viser)
- :mod:`~app.presets`, :mod:`~app.validate`, :mod:`~app.geometry`: small pure helpers
- ``app._testing`` (a websocket client that acts like a browser tab) and ``app._browser``
  (headless Chromium, ``python -m app._browser docs/app.png``): test and docs tools only
"""

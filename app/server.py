"""Entry point of the browser app: ``polarmpc app`` / ``python -m app``.

:func:`start` builds everything (viser server on 127.0.0.1 by default, scene, panel,
plots, the simulation loop) and returns an :class:`AppHandle` with ``.stop()``;
:func:`main` parses the command line, prints the URL and runs until Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import ipaddress
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence, TextIO

import viser

from polarmpc_core import MPCConfig
from polarmpc_core.scenarios import MAX_FILE_BYTES

from ._memory import fix_mmap_threshold, freeze_startup_objects, limit_arenas
from ._viser_guard import guard_message_events
from .geometry import Pose
from .panel import ControlPanel
from .plots import LivePlots
from .presets import SolverName, check_representable, load_config_file, load_presets
from .scene import SceneView
from .state import DEFAULT_START, DEFAULT_TARGETS, AppLoop, Request

__all__ = ["AppHandle", "start", "main", "is_loopback", "find_free_port"]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
_PORT_TRIES = 100


@dataclass
class AppHandle:
    """A running app.

    Attributes:
        server: The viser server.
        loop: The simulation loop (owner of the app state).
        panel: GUI handles.
        scene: Scene handles.
        plots: uPlot handles.
        host: Bound host.
        port: Bound port.
    """

    server: viser.ViserServer
    loop: AppLoop
    panel: ControlPanel
    scene: SceneView
    plots: LivePlots
    host: str
    port: int
    _stopped: bool = field(default=False, repr=False)

    @property
    def url(self) -> str:
        """The address to open in a browser."""
        host = "localhost" if self.host in ("0.0.0.0", "::", "") else self.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}"

    def stop(self) -> None:
        """Stop the loop, the preview worker and the server (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        self.loop.stop()
        self.server.stop()

    def __enter__(self) -> AppHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class _LateSubmit:
    """Forwards requests to the loop; buffers the few a fast client sends before it exists."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._target: Callable[[Request], None] | None = None
        self._early: list[Request] = []

    def __call__(self, request: Request) -> None:
        with self._lock:
            target = self._target
            if target is None:
                self._early.append(request)
                return
        target(request)

    def connect(self, target: Callable[[Request], None]) -> None:
        with self._lock:
            self._target = target
            early, self._early = self._early, []
        for r in early:
            target(r)


def is_loopback(host: str) -> bool:
    """True when every address ``host`` resolves to is a loopback address.

    Raises:
        ValueError: If ``host`` does not resolve.
    """
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise ValueError(f"cannot resolve host {host!r}: {exc}") from None
    addrs = {info[4][0] for info in infos}
    return bool(addrs) and all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addrs)


def _port_free(host: str, port: int) -> bool:
    # Bind as asyncio's server will (SO_REUSEADDR, every resolved address).
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror:
        return False
    for family, kind, proto, _, addr in infos:
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(addr)
            except OSError:
                return False
    return True


def find_free_port(host: str, port: int, tries: int = _PORT_TRIES) -> int:
    """``port`` if it is free on ``host``, else the next free one.

    Raises:
        OSError: If none of ``tries`` ports is free.
    """
    if port == 0:
        return 0
    for p in range(port, min(65536, port + tries)):
        if _port_free(host, p):
            return p
    raise OSError(f"no free port in {port}-{min(65535, port + tries - 1)} on {host}")


def start(
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    *,
    config: MPCConfig | None = None,
    solver: SolverName | None = None,
    presets_dir: str | Path | None = None,
    start_pose: Pose = DEFAULT_START,
    targets: Sequence[Pose] = DEFAULT_TARGETS,
    preview_duration: float = 30.0,
    frame_rate: float = 30.0,
    out: TextIO | None = None,
) -> AppHandle:
    """Start the app and return at once (the server and loop run in threads).

    Args:
        host: Interface to bind; 127.0.0.1 unless you mean to expose the app (it has no
            authentication). A non-loopback host prints a warning.
        port: Port; a busy one is replaced by the next free port (said on ``out``);
            0 picks any free port.
        config: Initial configuration (default: the paper's, SPEC §6).
        solver: Initial solver (default ``"exact"``).
        presets_dir: Where the preset dropdown's files are (default ``assets/presets``).
        start_pose: Initial start pose.
        targets: Initial targets.
        preview_duration: Seconds of closed loop in the path preview.
        frame_rate: Render rate while playing.
        out: Where messages go (default: stdout); the URL is printed by :func:`main`.

    Raises:
        ValueError: Bad host, or a configuration the panel cannot show.
        OSError: No free port.
    """
    say = (lambda msg: print(msg, file=out if out is not None else sys.stdout, flush=True))
    config = MPCConfig() if config is None else config
    check_representable(config)
    solver = solver or "exact"
    if not is_loopback(host):
        say(f"WARNING: polarmpc app is listening on {host} (not loopback). It has no authentication: "
            f"anyone who can reach this machine on that port can view and control it.")
    fix_mmap_threshold()  # tabs connecting all day must not creep the heap (see app._memory)
    limit_arenas()
    chosen = find_free_port(host, port)
    if chosen != port:
        say(f"polarmpc app: port {port} is busy; using port {chosen} instead.")
    # viser prints its own banner on construction; main() prints one clear URL line instead.
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host=host, port=chosen, verbose=False)
    try:
        actual = server.get_port()
        if chosen not in (0, actual):
            say(f"polarmpc app: port {chosen} was taken meanwhile; using port {actual} instead.")
        server.gui.configure_theme(show_share_button=False, control_width="large")
        guard_message_events(server)  # viser's event set from the loop thread (see app._viser_guard)
        presets = load_presets(presets_dir)
        late = _LateSubmit()
        panel = ControlPanel(server, late, presets, (config, solver))
        scene = SceneView(server, panel.on_gizmo, start_pose, targets)
        plots = LivePlots(server)
        loop = AppLoop(server, scene, panel, plots, config=config, solver=solver, start=start_pose,
                       targets=targets, preview_duration=preview_duration, frame_rate=frame_rate)
        late.connect(loop.submit)
        loop.start()
        freeze_startup_objects()  # short full GC passes under load (see app._memory)
    except BaseException:
        server.stop()
        raise
    return AppHandle(server, loop, panel, scene, plots, host, actual)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="polarmpc app",
        description="Interactive browser app: drag the target, tune the MPC, watch the robot drive there.",
    )
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="interface to bind (default 127.0.0.1; anything else exposes an app without authentication)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help="port (default 8080; the next free one is used when it is busy; 0 = any)")
    p.add_argument("--config", metavar="FILE.json",
                   help="initial configuration: an MPCConfig dictionary or a preset file {\"config\": {...}}")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the app until Ctrl-C. Returns the exit status (2 for bad arguments or files)."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    err = lambda msg: print(f"polarmpc app: error: {msg}", file=sys.stderr)  # noqa: E731
    if not 0 <= args.port <= 65535:
        err(f"--port must be in 0-65535, got {args.port}")
        return 2
    config: MPCConfig | None = None
    solver: SolverName | None = None
    if args.config:
        try:
            size = Path(args.config).stat().st_size
        except OSError:
            size = 0  # load_config_file reports the missing or unreadable file
        if size > MAX_FILE_BYTES:
            err(f"config file {args.config!r} is larger than {MAX_FILE_BYTES // (1024 * 1024)} MiB")
            return 2
        try:
            config, solver = load_config_file(args.config)
        except ValueError as exc:
            err(" ".join(str(exc).split()))
            return 2
        except RecursionError:  # json.loads on deeply nested lists (the parser recurses)
            err(f"config file {args.config!r} is nested too deeply")
            return 2
    try:
        handle = start(args.host, args.port, config=config, solver=solver)
    except (ValueError, OSError) as exc:
        err(str(exc))
        return 2
    except KeyboardInterrupt:  # Ctrl-C while starting: start() has already cleaned up
        return 130
    previous = None
    try:
        # SIGTERM (e.g. from a process manager) shuts down as cleanly as Ctrl-C.
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGTERM, _interrupt)
        # Printed inside the try: a Ctrl-C right after the URL appears is still clean.
        print(f"polarmpc app running at {handle.url}  (Ctrl-C to stop)", flush=True)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        print("\npolarmpc app: stopping…", flush=True)
    finally:
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped" line
            handle.stop()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    raise SystemExit(main())

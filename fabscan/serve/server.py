"""Run ``fabscan serve``: the app of :mod:`fabscan.serve.app` under uvicorn, the address printed."""

from __future__ import annotations

import logging
import socket

from calib.errors import FabScanError
from fabscan.serve.app import ServeConfig, create_app


def url_of(config: ServeConfig, port: int | None = None) -> str:
    """The address to open: ``http://HOST:PORT/`` with ``?token=...`` when a token is needed."""
    host = config.host
    if host in ("0.0.0.0", "::"):
        host = socket.gethostname()
    if ":" in host:
        host = f"[{host}]"
    url = f"http://{host}:{port or config.port}/"
    return url + (f"?token={config.token}" if config.token else "")


def serve(config: ServeConfig, print_url=print) -> None:
    """Serve until Ctrl-C. A port already taken or an address that cannot be bound is one line."""
    import uvicorn

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    app = create_app(config)
    try:  # a taken port is said in one line before uvicorn starts
        with socket.socket(socket.AF_INET6 if ":" in config.host else socket.AF_INET) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((config.host, config.port))
    except OSError as e:
        raise FabScanError(f"cannot listen on {config.host}:{config.port}: {e.strerror or e}") from None
    print_url(f"fabscan serve: {config.device} device, work folder {app.state.work.root}")
    print_url(f"open {url_of(config)}")
    if config.token:
        print_url("the server listens beyond this machine: every request needs the token in that address")
    uvicorn.Server(uvicorn.Config(app, host=config.host, port=config.port, log_level="warning",
                                  ws_max_size=1 << 20)).run()


class BackgroundServer:
    """The app served by uvicorn in a thread of this process (tests, benchmarks, notebooks).

    ``with BackgroundServer(config) as srv: srv.url`` — the port is the config's, or a free one when it is 0.
    """

    def __init__(self, config: ServeConfig) -> None:
        import threading

        import uvicorn

        self.app = create_app(config)
        self.config = config
        self.server = uvicorn.Server(uvicorn.Config(self.app, host=config.host, port=config.port,
                                                    log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, name="fabscan-serve", daemon=True)

    def __enter__(self) -> "BackgroundServer":
        import time

        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise FabScanError("the server did not start")
            time.sleep(0.05)
        self.port = self.server.servers[0].sockets[0].getsockname()[1]
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "127.0.0.1"
        self.base = f"http://{host}:{self.port}"
        self.url = self.base + "/" + (f"?token={self.config.token}" if self.config.token else "")
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(60)

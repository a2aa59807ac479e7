"""``ferl serve bridge``: the teaching page on a local web server, talking to the services over the bus.

Serves the page of ``ferl teach`` (:mod:`.web`) and keeps the teaching state from the bus
(:mod:`.teaching`): a person moves the arm, records, saves, discards and deletes traces, trains and
sees the learned field, and (``--online``) starts the robot's task, pushes it and answers its
query, all in the browser. Its URL is in its status (``info.url``) and on stdout.

Safe by default: it listens on ``127.0.0.1``. Another address needs ``--allow-remote`` and a
``--token`` of at least 16 characters, which every request must carry.
"""

from __future__ import annotations

import asyncio
import ipaddress
import secrets
import socket
import sys
import threading
from dataclasses import dataclass, field

from ..common.options import ConfigError, add_options, from_args, option
from ..common.service import ServiceContext, run_service

SERVICE = "bridge"
MIN_TOKEN = 16


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class BridgeConfig:
    """Options of the bridge (each a ``ferl serve bridge`` option)."""

    host: str = "127.0.0.1"
    """Address the page is served on (loopback; anything else needs --allow-remote and --token)."""
    port: int = 8765
    """TCP port of the page (0: a free one)."""
    allow_remote: bool = False
    """Allow a --host other than loopback (then --token is required)."""
    token: str = ""
    """Secret every request must carry (?token=, X-Ferl-Token, or the page's cookie); 'auto': a random one."""
    features: tuple[str, ...] = field(default=("laptop", "table"), metadata=option(metavar="F1,F2"))
    """Features offered on the page (a person can name others)."""
    online: bool = False
    """The online scenario: the robot's task, pushes and its queries on the page."""
    viewer_url: str = ""
    """URL of a Rerun web viewer to embed beside the controls ('' none)."""

    def __post_init__(self) -> None:
        from ..common.keys import check_name

        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ConfigError(f"expected 0-65535, got {self.port!r}", field="port")
        for f in self.features:
            check_name("features", f)
        if self.token == "auto":
            object.__setattr__(self, "token", secrets.token_urlsafe(24))
        if self.token and len(self.token) < MIN_TOKEN:
            raise ConfigError(f"expected at least {MIN_TOKEN} characters, got {len(self.token)}", field="token")
        if not _is_loopback(self.host):
            if not self.allow_remote:
                raise ConfigError(f"{self.host!r} is not loopback: other machines could move the arm; "
                                  "add --allow-remote and a --token to mean it", field="host")
            if not self.token:
                raise ConfigError(f"serving on {self.host!r} needs a --token (at least {MIN_TOKEN} characters, "
                                  "or 'auto')", field="token")
        if self.viewer_url and not self.viewer_url.startswith(("http://", "https://")):
            raise ConfigError(f"expected an http(s):// URL, got {self.viewer_url!r}", field="viewer_url")

    @property
    def hosts(self) -> set[str]:
        """What a request's Host header may name."""
        hosts = {self.host, "127.0.0.1", "localhost", "::1"} if _is_loopback(self.host) else {self.host}
        if self.host in ("0.0.0.0", "::"):
            hosts |= {socket.gethostname(), socket.getfqdn()}
            try:
                hosts |= set(socket.gethostbyname_ex(socket.gethostname())[2])
            except OSError:
                pass
        return hosts


def add_arguments(p) -> None:
    add_options(p, BridgeConfig)


def configure(args) -> BridgeConfig:
    return from_args(BridgeConfig, args)


def page_url(host: str, port: int, token: str) -> str:
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/" + (f"?token={token}" if token else "")


class BridgeService:
    """The bridge: the teaching state on the bus and the web server, until stopped."""

    def __init__(self, ctx: ServiceContext):
        from .teaching import Teaching, field_configs

        self.ctx, self.cfg = ctx, ctx.config
        self.teaching = Teaching(ctx.bus, features=self.cfg.features, online=self.cfg.online, log=ctx.log)
        threading.Thread(target=field_configs, name="field-configs", daemon=True).start()  # the first field is quick

    async def serve(self) -> int:
        from aiohttp import web

        from .web import make_app

        cfg, ctx = self.cfg, self.ctx
        page = {"viewer_url": cfg.viewer_url, "online": cfg.online, "session": ctx.options.session}
        app = make_app(self.teaching, hosts=cfg.hosts, token=cfg.token, page=page, log=ctx.log)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        site = web.TCPSite(runner, cfg.host, cfg.port)
        try:
            await site.start()
        except OSError as exc:
            await runner.cleanup()
            raise ConfigError(f"cannot listen on {cfg.host}:{cfg.port}: {exc.strerror or exc}", field="--port") from None
        port = site._server.sockets[0].getsockname()[1]  # the real one when --port 0
        shown = {"localhost": "127.0.0.1", "0.0.0.0": socket.gethostname(), "::": socket.gethostname()}.get(cfg.host, cfg.host)
        url = page_url(shown, port, cfg.token)
        ctx.info.update({"url": url, "host": cfg.host, "port": port, "remote": not _is_loopback(cfg.host)})
        ctx.log.info("serving", url=url.split("?")[0], token=bool(cfg.token))
        print(f"ferl bridge: open {url}", flush=True)
        ctx.ready()
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, self.teaching.catch_up, 5.0)
        try:
            while not ctx.stop.is_set():
                await asyncio.sleep(0.1)
        finally:
            await runner.cleanup()
            self.teaching.close()
        return 0

    def run(self) -> int:
        return asyncio.run(self.serve())


def main(argv: list[str] | None = None) -> int:
    return run_service(SERVICE, argv, description="the teaching page: a local web server on the bus",
                       add_arguments=add_arguments, configure=configure,
                       body=lambda ctx: BridgeService(ctx).run())


if __name__ == "__main__":
    sys.exit(main())

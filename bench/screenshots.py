"""Screenshots of a session's recordings in Rerun's web viewer, one per blueprint tab, as a person opens them.

    python bench/screenshots.py --session recordings/<session>   # an existing session
    python bench/screenshots.py --run                            # a fresh `ferl up --quick` first
    python bench/screenshots.py --run --scenario online

For each tab of the session's blueprint (``services.common.viz.tab_names``, or the online
scenario's) it writes that blueprint with the tab active to a ``.rbl``, starts the ``rerun`` binary
of the installed rerun-sdk serving the session's ``.rrd`` files and the ``.rbl`` (``--serve-web``,
loopback only), opens the web viewer in Debian's headless Chromium (SwiftShader for WebGL, a fresh
profile, no network beyond loopback) and saves ``<out>/viewer_<scenario>_<tab>.png``. Nothing is
clicked: what the PNG shows is what the recording shows when it opens.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from urllib.parse import quote
from urllib.request import urlopen

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
                  "--hide-scrollbars", "--mute-audio")


def rerun_binary() -> Path:
    """The ``rerun`` executable shipped inside the installed rerun-sdk (not the python wrapper)."""
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / "rerun"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: the rerun-sdk wheel has no rerun binary")
    return path


def chromium_binary() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    raise FileNotFoundError("chromium: not installed (apt-get install -y chromium)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout:.0f} s")


def session_layout(session: Path) -> tuple[str, tuple[str, ...]]:
    """(``default`` or ``online``, the features with field views) of a session folder."""
    from services.common.rrd import read_session

    summary = read_session(session)
    online = sorted({e.split("/")[3] for e in summary.under("/online/features") if e.count("/") >= 3})
    if summary.under("/online"):
        return "online", tuple(online)
    return "default", tuple(sorted({e.split("/")[2] for e in summary.under("/features") if e.count("/") >= 3}))


def blueprint_for(kind: str, features: tuple[str, ...], tab: str):
    if kind == "online":
        from services.reward_learner import viz_online

        return viz_online.blueprint(features, active_tab=tab)
    from services.common import viz

    return viz.blueprint(features, active_tab=tab)


def tabs_for(kind: str, features: tuple[str, ...]) -> list[str]:
    if kind == "online":
        from services.reward_learner import viz_online

        return viz_online.tab_names(features)
    from services.common import viz

    return viz.tab_names(features)


class Chromium:
    """Headless Chromium driven over the DevTools protocol (loopback): navigate, wait, capture."""

    def __init__(self, width: int, height: int, log: Path) -> None:
        self.port = free_port()
        self._profile = tempfile.TemporaryDirectory(prefix="ferl-chromium-")
        self._err = open(log, "ab")
        self.proc = subprocess.Popen(
            [chromium_binary(), *CHROMIUM_FLAGS, f"--user-data-dir={self._profile.name}", f"--window-size={width},{height}",
             f"--remote-debugging-port={self.port}", "--remote-debugging-address=127.0.0.1", "about:blank"],
            stdout=self._err, stderr=self._err)
        wait_port(self.port, 60)
        self._id = 0
        self.ws = self._connect()

    def _connect(self):
        from websockets.sync.client import connect

        deadline = time.monotonic() + 30
        while True:
            with urlopen(f"http://127.0.0.1:{self.port}/json/list") as r:
                pages = [t for t in json.load(r) if t.get("type") == "page"]
            if pages or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        if not pages:
            raise RuntimeError("chromium: no page target")
        warnings.filterwarnings("ignore", message=r"connect\(\) must be used as a context manager")
        return connect(pages[0]["webSocketDebuggerUrl"], max_size=64 * 2**20, open_timeout=30)

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=120))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"chromium {method}: {msg['error']}")
                return msg.get("result", {})

    def shoot(self, url: str, png: Path, min_wait: float, max_wait: float, width: int, height: int) -> float:
        """Load ``url``; once the page below the top bar (whose latency counter always changes) looks
        the same twice in a row, 5 s apart (after ``min_wait``, at most ``max_wait``), save ``png``.
        Returns the seconds it took to settle."""
        self.call("Page.enable")
        t0 = time.monotonic()
        self.call("Page.navigate", url=url)
        time.sleep(min_wait)
        clip = {"x": 0, "y": 40, "width": width, "height": height - 40, "scale": 1}
        previous = None
        while True:
            current = self.call("Page.captureScreenshot", format="png", clip=clip)["data"]
            if current == previous or time.monotonic() - t0 > max_wait:
                break
            previous = current
            time.sleep(5.0)
        data = self.call("Page.captureScreenshot", format="png")["data"]
        png.write_bytes(base64.b64decode(data))
        return time.monotonic() - t0

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
            self._err.close()
            self._profile.cleanup()


def screenshot(browser: Chromium, rrds: list[Path], rbl: Path, png: Path, *, min_wait: float, max_wait: float,
               size: tuple[int, int], log: Path) -> float:
    """Serve ``rrds`` + ``rbl`` with the rerun binary, load the web viewer until it settles, save ``png``."""
    grpc, web = free_port(), free_port()
    cmd = [str(rerun_binary()), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc), "--web-viewer-port", str(web),
           "--hide-welcome-screen", *map(str, rrds), str(rbl)]
    with open(log, "ab") as err:
        server = subprocess.Popen(cmd, stdout=err, stderr=err)
        try:
            wait_port(web, 30)
            wait_port(grpc, 30)
            url = (f"http://127.0.0.1:{web}/?renderer=webgl&url=" + quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe=""))
            return browser.shoot(url, png, min_wait, max_wait, *size)
        finally:
            server.terminate()
            try:
                server.wait(10)
            except subprocess.TimeoutExpired:
                server.kill()


def run_session(recordings: Path, scenario: str) -> Path:
    """A fresh ``ferl up --quick`` session under ``recordings``."""
    name = f"screenshots-{scenario}"
    cmd = [sys.executable, "-m", "ferl.cli.main", "up", "--quick", "--scenario", scenario, "--session", name,
           "--recordings", str(recordings)]
    print("running:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    return recordings / name


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--session", type=Path, help="an existing session folder (recordings/<session>)")
    src.add_argument("--run", action="store_true", help="run `ferl up --quick` first (in a temporary folder)")
    p.add_argument("--scenario", default="default", choices=("default", "online"), help="scenario of --run")
    p.add_argument("--recordings", type=Path, help="keep the session of --run under this folder (default: a temporary one)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "figures", help="folder of the PNGs")
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--min-wait", type=float, default=90.0, help="seconds the viewer gets to load before it is watched")
    p.add_argument("--max-wait", type=float, default=180.0, help="the longest wait for the viewer to settle (s)")
    p.add_argument("--keep-log", action="store_true", help="keep the viewer's and Chromium's log in --out/viewer.log")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="ferl-screenshots-") as tmp:
        session = args.session or run_session(args.recordings or Path(tmp) / "recordings", args.scenario)
        rrds = sorted(Path(session).glob("*.rrd"))
        if not rrds:
            p.error(f"--session: no .rrd files in {session}")
        kind, features = session_layout(Path(session))
        args.out.mkdir(parents=True, exist_ok=True)
        log = args.out / "viewer.log" if args.keep_log else Path(tmp) / "viewer.log"
        browser = Chromium(args.width, args.height, log)
        try:
            for tab in tabs_for(kind, features):
                rbl = Path(tmp) / f"{slug(tab)}.rbl"
                blueprint_for(kind, features, tab).save("ferl", rbl)
                png = args.out / f"viewer_{kind}_{slug(tab)}.png"
                settled = screenshot(browser, rrds, rbl, png, min_wait=args.min_wait, max_wait=args.max_wait,
                                     size=(args.width, args.height), log=log)
                print(f"{png.relative_to(ROOT) if png.is_relative_to(ROOT) else png}: tab {tab!r} "
                      f"(settled after {settled:.0f} s)", flush=True)
        except BaseException:
            print(log.read_text(errors="replace")[-3000:], file=sys.stderr)
            raise
        finally:
            browser.close()
    return 0


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # stop the viewer and Chromium on the way out
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())

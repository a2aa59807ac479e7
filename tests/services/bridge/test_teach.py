"""``ferl teach`` as a person uses it: a real browser (Debian's chromium, driven by Playwright) on the page
of a real ``ferl teach`` (sim, capture, feature-learner, bridge as processes on zenoh).

The person jogs the arm with the keyboard, records, saves, discards and deletes traces and trains;
the test checks on the session's bus that capture stored and announced each trace with the labels
set on the page's sliders, that a discarded one was never stored, and that the learned field is
drawn. Each step leaves a screenshot in ``docs/figures/teach_*.png`` (the README shows them).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from ferl.state import EE_POSITION
from services.common.bus import Bus, BusConfig
from services.common.supervisor import Collector, wait_until

ROOT = Path(__file__).resolve().parents[3]
FIGURES = ROOT / "docs" / "figures"


def chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _skip_reason() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[dev]')"
    if chromium() is None:
        return "no chromium on this machine (apt-get install -y chromium; .ci/run tries it)"
    return None


browser = pytest.mark.skipif(_skip_reason() is not None, reason=_skip_reason() or "")


@pytest.mark.parametrize("kw, field", [
    ({"host": "0.0.0.0"}, "host"), ({"host": "0.0.0.0", "allow_remote": True}, "token"),
    ({"scenario": "offline"}, "--scenario"), ({"rerun": "connect"}, "--rerun"), ({"features": ("a b",)}, "--feature"),
])
def test_ferl_teach_checks_its_options_before_starting_anything(kw, field):
    from services.bridge.teach import TeachConfig
    from ferl.errors import FerlError

    with pytest.raises(FerlError) as e:
        TeachConfig(**kw)
    assert e.value.field == field


@pytest.mark.slow
def test_ferl_teach_refuses_a_public_address_without_the_flag_and_a_token(tmp_path):
    r = subprocess.run([sys.executable, "-m", "ferl.cli.main", "teach", "--host", "0.0.0.0", "--recordings", str(tmp_path)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "host: '0.0.0.0' is not loopback" in r.stderr
    assert not any(tmp_path.iterdir())  # nothing started, nothing written


@pytest.mark.slow
def test_ferl_teach_embeds_a_local_rerun_web_viewer(tmp_path):
    from urllib.request import urlopen
    import json

    t = Teach(tmp_path, rerun="viewer")
    try:
        with urlopen(t.url + "api/state", timeout=20) as r:
            viewer = json.loads(r.read())["config"]["viewer_url"]
        assert viewer.startswith("http://127.0.0.1:") and "url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in viewer
        with urlopen(viewer, timeout=20) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
    finally:
        assert t.stop() == 0, t.stderr()
    assert (tmp_path / t.session / "logs" / "rerun-viewer.stderr").exists()


class Teach:
    """One ``ferl teach`` process, its page's URL and a bus peer on its session."""

    def __init__(self, recordings: Path, *args: str, rerun: str = "off"):
        self.session = f"teach{uuid.uuid4().hex[:6]}"
        self.session_dir = recordings / self.session
        self.err_path = recordings / f"{self.session}.stderr"
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ferl.cli.main", "teach", "--session", self.session, "--recordings", str(recordings),
             "--port", "0", "--rerun", rerun, "--quick", "--epochs", "40", *args],
            stdout=subprocess.PIPE, stderr=open(self.err_path, "wb"), text=True, env=env, cwd=ROOT)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        assert wait_until(lambda: self.url is not None or self.proc.poll() is not None, 120), self.stderr()
        assert self.url is not None, self.stderr()
        endpoint = re.search(r"zenoh on (\S+)", self.stderr()).group(1)
        self.bus = Bus(BusConfig(connect=(endpoint,)), self.session, "person")
        self.traces = Collector()
        self.acks = Collector()
        self.bus.subscribe(self.bus.keys.traces_pattern, "trace", self.traces)
        self.bus.subscribe(self.bus.keys.capture_ack, "trace-ack", self.acks)

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def url(self) -> str | None:
        for line in self.lines:
            m = re.match(r"ferl teach: open (\S+)", line)
            if m:
                return m.group(1)
        return None

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def events(self, event: str) -> list[dict]:
        return [a.fields for a in self.acks.messages if a.fields["event"] == event]

    def stop(self) -> int:
        self.bus.close()
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return -9


@pytest.fixture
def teach(tmp_path):
    t = Teach(tmp_path)
    yield t
    if t.proc.poll() is None:
        t.stop()


@pytest.fixture
def page():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium(), args=["--no-sandbox", "--use-angle=swiftshader",
                                                                     "--enable-unsafe-swiftshader"])
        pg = browser.new_page(viewport={"width": 1320, "height": 1000})
        yield pg
        browser.close()


def shoot(page, name: str) -> None:
    FIGURES.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(FIGURES / f"teach_{name}.png"), full_page=True)


def hold(page, keys: str, seconds: float) -> None:
    """Hold jog keys together as a person does (the page jogs every 100 ms while they are down)."""
    for k in keys:
        page.keyboard.down(k)
    time.sleep(seconds)
    for k in keys:
        page.keyboard.up(k)


N_TRACES = 10
"""Traces of laptop the person keeps (the paper's 10); one more is taken and deleted."""
MOTIONS = ("d", "q", "wq", "aq", "dq", "wd", "wa", "a", "w")
"""Keys held for traces 2-10, each from the start above the laptop outwards (W +x, A +y, D -y, Q +z)."""


def state(page) -> dict:
    return page.evaluate("S")


def settle(page, seconds: float = 0.8) -> None:
    """Wait until the arm has stopped (the last jog moves it for 0.2 s) and the servos settled."""
    time.sleep(seconds)


@pytest.mark.slow
@browser
def test_a_person_teaches_laptop_in_the_browser(teach, page):
    page.goto(teach.url)
    page.wait_for_function("S && S.arm && document.getElementById('conn').textContent === 'connected'", timeout=30_000)
    page.wait_for_function("document.getElementById('truth').dataset.drawn > 0", timeout=60_000)  # familiarisation
    shoot(page, "1_open")

    # record a trace by jogging with the keyboard, with the labels set on the sliders
    page.locator("#v0").fill("0.9")
    page.locator("#vn").fill("0.1")
    page.wait_for_function("S.v0 === 0.9 && S.vn === 0.1", timeout=10_000)
    page.locator("body").click(position={"x": 5, "y": 5})  # the keys go to the page, not the slider
    page.keyboard.press("r")
    page.wait_for_function("S.recording", timeout=10_000)
    start = np.array(state(page)["arm"]["ee"])
    hold(page, "w", 1.5)   # +x: away from the laptop
    hold(page, "a", 1.0)   # +y
    settle(page)
    page.wait_for_function("S.live.length > 10", timeout=10_000)
    shoot(page, "2_recording")
    page.keyboard.press("Enter")
    assert teach.traces.wait(1, timeout=30), teach.stderr()
    t = teach.traces.messages[0]
    f = t.fields
    assert (f["feature"], f["source"], f["v0"], f["vn"]) == ("laptop", "explicit", 0.9, 0.1)
    assert (teach.session_dir / f["path"]).is_file()
    ee = t.arrays["states"][:, EE_POSITION]
    assert ee[-1][0] - ee[0][0] > 0.08 and ee[-1][1] - ee[0][1] > 0.04  # the path the keys drove
    assert np.linalg.norm(ee[0] - start) < 0.03
    assert wait_until(lambda: teach.events("stored"), 10)  # the ack may come after the trace
    stored = teach.events("stored")
    assert [a["id"] for a in stored] == [f["id"]]
    page.wait_for_function(f"[...document.querySelectorAll('#traces li')].some(li => li.dataset.id === '{f['id']}')",
                           timeout=10_000)
    shoot(page, "3_saved")

    # undo the move, then take one and discard it: nothing is stored
    page.keyboard.press("z")
    page.keyboard.press("z")
    settle(page, 2.5)
    assert np.linalg.norm(np.array(state(page)["arm"]["ee"]) - start) < 0.03
    page.keyboard.press("r")
    page.wait_for_function("S.recording", timeout=10_000)
    hold(page, "d", 1.0)
    page.keyboard.press("Escape")
    assert wait_until(lambda: teach.events("discarded"), 10)
    page.wait_for_function("!S.recording", timeout=10_000)
    time.sleep(1.0)
    assert len(teach.traces) == 1 and len(list((teach.session_dir / "traces").glob("*.npz"))) == 1

    # nine more from the laptop outwards, each from the start (undo brings the hand back): ten in all
    for keys in MOTIONS:
        page.keyboard.press("z")
        settle(page, 2.0)
        page.keyboard.press("r")
        page.wait_for_function("S.recording", timeout=10_000)
        hold(page, keys, 1.2)
        settle(page)
        page.keyboard.press("Enter")
        page.wait_for_function("!S.recording", timeout=10_000)
    assert teach.traces.wait(N_TRACES, timeout=30)
    assert {m.fields["v0"] for m in teach.traces.messages} == {0.9}

    # one more, deleted from the list
    page.keyboard.press("r")
    page.wait_for_function("S.recording", timeout=10_000)
    hold(page, "w", 0.8)
    page.keyboard.press("Enter")
    assert teach.traces.wait(N_TRACES + 1, timeout=30)
    extra = teach.traces.messages[N_TRACES].fields["id"]
    page.locator(f"[data-delete='{extra}']").click()
    assert wait_until(lambda: teach.events("deleted"), 10)
    assert teach.events("deleted")[0]["id"] == extra
    page.wait_for_function(f"!S.traces.some(t => t.id === '{extra}')", timeout=10_000)
    assert sorted(p.stem for p in (teach.session_dir / "traces").glob("*.npz")) == \
        sorted(m.fields["id"] for m in teach.traces.messages[:N_TRACES])

    # drag the hand up in the side view (a move_to through the IK), then a gamepad's stick pushes it along +x
    before = np.array(state(page)["arm"]["ee"])
    box = page.locator("#side").bounding_box()
    x, y = page.evaluate("toCanvas($('side'), VIEW.side, S.arm.ee)")
    page.mouse.move(box["x"] + x, box["y"] + y)
    page.mouse.down()
    page.mouse.move(box["x"] + x, box["y"] + y - 25, steps=5)  # 25 px = 0.1 m up
    page.mouse.up()
    settle(page, 2.5)
    moved = np.array(state(page)["arm"]["ee"])
    assert moved[2] - before[2] == pytest.approx(0.1, abs=0.02) and np.linalg.norm(moved[:2] - before[:2]) < 0.02
    page.evaluate("""() => { const pad = {axes: [0, -1, 0, 0], buttons: Array(16).fill({pressed: false})};
                              navigator.getGamepads = () => [pad]; }""")
    time.sleep(1.0)
    page.evaluate("() => { navigator.getGamepads = () => []; }")
    settle(page)
    pushed = np.array(state(page)["arm"]["ee"])
    assert pushed[0] - moved[0] > 0.05  # left stick forward: +x

    # train: the learned field appears beside the ground truth, trained on the ten kept traces
    page.keyboard.press("t")
    page.wait_for_function("document.getElementById('learned').dataset.drawn > 0", timeout=240_000)
    model = state(page)["models"]["laptop"]
    assert sorted(model["trace_ids"]) == sorted(m.fields["id"] for m in teach.traces.messages[:N_TRACES])
    print(f"laptop from {N_TRACES} traces taught in the browser: MSE_norm {model['mse_norm']:.3f}")
    assert "MSE_norm" in page.inner_text("#model")
    shoot(page, "4_field")
    assert teach.stop() == 0, teach.stderr()


@pytest.fixture
def online(tmp_path):
    t = Teach(tmp_path, "--scenario", "online")
    yield t
    if t.proc.poll() is None:
        t.stop()


PUSH_AWAY = """() => {  // the push button that points most directly away from the laptop
  const e = S.arm.ee, l = S.arm.objects.laptop, d = [e[0] - l[0], e[1] - l[1]];
  let best = null, score = -1e9;
  for (const b of document.querySelectorAll('[data-push]')) {
    const v = b.dataset.push.split(',').map(Number), s = v[0] * d[0] + v[1] * d[1];
    if (s > score) { score = s; best = b.dataset.push; }
  }
  return best;
}"""


@pytest.mark.slow
@browser
def test_a_person_pushes_the_robot_and_answers_its_query_on_the_page(online, page):
    page.goto(online.url)
    page.wait_for_function("S && S.arm && S.online && document.getElementById('conn').textContent === 'connected'",
                           timeout=30_000)
    page.locator("#start-task").click()
    page.wait_for_function("S.reward && S.reward.phase === 'executing'", timeout=240_000)
    page.wait_for_function("Math.hypot(S.arm.ee[0] - S.arm.objects.laptop[0], S.arm.ee[1] - S.arm.objects.laptop[1]) < 0.15",
                           timeout=120_000, polling=50)
    page.locator(f"[data-push='{page.evaluate(PUSH_AWAY)}']").click()
    page.wait_for_selector("#query:not([hidden])", timeout=120_000)
    text = page.inner_text("#query-text")
    assert "Please teach me the feature you meant" in text
    shoot(page, "5_query")
    n = state(page)["query"]["n_traces"]
    page.locator("body").click(position={"x": 5, "y": 5})
    for i in range(n):
        page.keyboard.press("r")
        page.wait_for_function("S.recording", timeout=10_000)
        hold(page, "wasd"[i % 4], 1.2)
        settle(page)
        page.keyboard.press("Enter")
        page.wait_for_function("!S.recording", timeout=10_000)
        page.keyboard.press("z")
        settle(page, 2.0)
    assert online.traces.wait(n, timeout=30)
    page.wait_for_function("S.query && !S.query.open && S.reward.features.includes('laptop')", timeout=300_000)
    page.wait_for_function("document.getElementById('learned').dataset.drawn > 0", timeout=120_000)
    assert [m.fields["feature"] for m in online.traces.messages] == ["laptop"] * n
    shoot(page, "6_answered")
    assert online.stop() == 0, online.stderr()

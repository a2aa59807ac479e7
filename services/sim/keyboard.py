"""Teaching keys of the MuJoCo desktop viewer (``ferl serve sim --viewer on``) and its status line.

The viewer calls ``key_callback(keycode)`` (GLFW key codes: printable keys are their upper-case ASCII
code) on its own thread; :meth:`ViewerKeys.press` turns a key into a capture command and sends it on
the bus, the same commands as the page of ``ferl teach``; :meth:`ViewerKeys.on_ack` follows capture's
acknowledgements, and :attr:`ViewerKeys.status` is the line shown over the scene. No window is
needed to use or test it.

Keys (the navigation block, away from the letters the viewer binds to render flags; not tried with a
display here, where there is none): ``Insert`` record, ``End`` stop and save, ``Delete`` discard, ``Page Up``/``Page Down`` previous/next
feature, ``Home`` start value ``v0`` steps 1.0 -> 0.9 -> ... -> 0.5 -> 1.0.
"""

from __future__ import annotations

import threading
from typing import Any, Callable

KEY_INSERT, KEY_DELETE, KEY_PAGE_UP, KEY_PAGE_DOWN, KEY_HOME, KEY_END = 260, 261, 266, 267, 268, 269
"""GLFW key codes."""
KEYS = {KEY_INSERT: "record", KEY_END: "stop", KEY_DELETE: "discard", KEY_PAGE_UP: "previous feature",
        KEY_PAGE_DOWN: "next feature", KEY_HOME: "start value"}
HELP = "Ins record  End save  Del discard  PgUp/PgDn feature  Home v0"


class ViewerKeys:
    """Key handling and status line of the desktop viewer (see the module docstring).

    ``send(fields)`` puts one ``capture-command`` (``{"action": ..., "id": ..., ...}``) on the bus.
    """

    def __init__(self, features: tuple[str, ...], send: Callable[[dict[str, Any]], None]):
        if not features:
            raise ValueError("features: expected at least one feature to teach")
        self.features = list(features)
        self.index = 0
        self.send = send
        self.v0, self.vn = 1.0, 0.0
        self.recording = False
        self.last = ""
        self.stored = 0
        self._id = 0
        self._lock = threading.Lock()

    @property
    def feature(self) -> str:
        return self.features[self.index]

    def _command(self, action: str, **fields: Any) -> dict[str, Any]:
        self._id += 1
        cmd = {"action": action, "id": self._id, **fields}
        self.send(cmd)
        return cmd

    def press(self, keycode: int) -> dict[str, Any] | None:
        """Handle one key; returns the capture command sent (None for a key that sends none)."""
        what = KEYS.get(keycode)
        with self._lock:
            if what == "record":
                if self.recording:
                    self.last = "already recording"
                    return None
                self.last = "record sent"
                return self._command("record", feature=self.feature, v0=self.v0, vn=self.vn)
            if what == "stop":
                if not self.recording:
                    self.last = "not recording"
                    return None
                return self._command("stop", v0=self.v0, vn=self.vn)
            if what == "discard":
                return self._command("discard")
            if what in ("previous feature", "next feature"):
                if self.recording:
                    self.last = "stop or discard first"
                    return None
                self.index = (self.index + (1 if what == "next feature" else -1)) % len(self.features)
                self.last = f"feature {self.feature}"
                return self._command("configure", feature=self.feature)
            if what == "start value":
                self.v0 = round(self.v0 - 0.1, 1) if self.v0 > 0.55 else 1.0
                self.last = f"v0 {self.v0:.1f}"
            return None

    def on_ack(self, fields: dict[str, Any]) -> None:
        """Follow one ``trace-ack`` from capture."""
        ev = fields.get("event")
        with self._lock:
            if ev == "recording":
                self.recording, self.last = True, "recording"
            elif ev == "stored":
                self.recording = False
                self.stored += 1
                self.last = f"stored {fields.get('id', '')}"
            elif ev == "discarded":
                self.recording, self.last = False, "discarded"
            elif ev == "rejected":
                self.recording = False
                self.last = f"refused: {fields.get('reason', '')[:60]}"

    @property
    def status(self) -> str:
        """The status line over the scene."""
        with self._lock:
            state = "REC" if self.recording else "ready"
            return (f"[{state}] feature {self.feature} ({self.index + 1}/{len(self.features)})  v0 {self.v0:.1f} "
                    f"vn {self.vn:.1f}  stored {self.stored}  {self.last}")

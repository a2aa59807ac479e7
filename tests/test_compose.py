"""compose.yaml and the Dockerfile: a router + one client-mode container per service, commands that exist."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FERL_SERVICES = ("sim", "capture", "feature-learner", "reward-learner", "teacher", "recorder")


# --- a parser for the YAML subset compose.yaml keeps to -----------------------------------------
class YamlSubsetError(ValueError):
    pass


def _scalar(text: str, where: int):
    s = text.strip()
    if s[:1] in "[{\"":
        try:
            return json.loads(s)
        except json.JSONDecodeError as exc:
            raise YamlSubsetError(f"line {where}: not a JSON-style flow value: {s!r} ({exc})") from None
    if s[:1] == "'" and s.endswith("'"):
        return s[1:-1]
    if re.fullmatch(r"-?\d+", s):
        return int(s)
    return s


def parse_yaml_subset(text: str) -> dict:
    """Block mappings, ``- scalar`` block lists, JSON-style flow lists/maps and quoted/plain scalars."""
    lines = [(i + 1, len(l) - len(l.lstrip(" ")), l.strip()) for i, l in enumerate(text.splitlines())
             if l.strip() and not l.lstrip().startswith("#")]
    for no, _, l in lines:
        if "\t" in l:
            raise YamlSubsetError(f"line {no}: tabs are not allowed")

    def block(k: int, indent: int):
        if lines[k][2].startswith("- "):
            out = []
            while k < len(lines) and lines[k][1] == indent and lines[k][2].startswith("- "):
                out.append(_scalar(lines[k][2][2:], lines[k][0]))
                k += 1
            return out, k
        out: dict = {}
        while k < len(lines) and lines[k][1] == indent:
            no, _, l = lines[k]
            m = re.fullmatch(r"([A-Za-z0-9_.\-]+):(?:\s+(.*))?", l)
            if not m:
                raise YamlSubsetError(f"line {no}: expected 'key: value' or 'key:', got {l!r}")
            key, rest = m.group(1), m.group(2)
            if key in out:
                raise YamlSubsetError(f"line {no}: duplicate key {key!r}")
            if rest is not None:
                out[key] = _scalar(rest, no)
                k += 1
            else:
                if k + 1 >= len(lines) or lines[k + 1][1] <= indent:
                    raise YamlSubsetError(f"line {no}: {key!r} has no value")
                out[key], k = block(k + 1, lines[k + 1][1])
        if k < len(lines) and lines[k][1] > indent:
            raise YamlSubsetError(f"line {lines[k][0]}: unexpected indentation")
        return out, k

    doc, end = block(0, 0)
    if end != len(lines):
        raise YamlSubsetError(f"line {lines[end][0]}: unexpected content")
    return doc


def interpolate(arg: str) -> str:
    """Compose's ``${VAR:-default}`` with the defaults (the environment of a plain ``docker compose up``)."""
    return re.sub(r"\$\{[A-Za-z_][A-Za-z0-9_]*:-([^}]*)\}", r"\1", arg)


@pytest.fixture(scope="module")
def compose() -> dict:
    return parse_yaml_subset((ROOT / "compose.yaml").read_text())


# --- the tests ------------------------------------------------------------------------------------
def test_the_subset_parser_reads_what_it_claims_and_refuses_the_rest():
    doc = parse_yaml_subset('a:\n  b: [1, "x"]\n  c:\n    - "7447:7447"\n    - plain\n  d: {}\ne: 3\n')
    assert doc == {"a": {"b": [1, "x"], "c": ["7447:7447", "plain"], "d": {}}, "e": 3}
    for bad in ("a: 1\na: 2\n", "a:\n", "a: [1,\n", "a: 1\n   b: 2\n", "x <<: *y\n"):
        with pytest.raises(YamlSubsetError):
            parse_yaml_subset(bad)


def test_a_zenoh_router_from_the_official_image_without_multicast_scouting(compose):
    router = compose["services"]["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert "--no-multicast-scouting" in router["command"]
    listen = router["command"][router["command"].index("--listen") + 1]
    assert listen == "tcp/0.0.0.0:7447" and "7447:7447" in router["ports"]


def test_one_client_mode_container_per_service_through_the_router_with_recordings_on_a_volume(compose):
    services = compose["services"]
    assert set(services) == {"router", *FERL_SERVICES}
    built = [s for s in FERL_SERVICES if "build" in services[s]]
    assert built == ["sim"] and services["sim"]["build"] == "."
    images = {services[s]["image"] for s in FERL_SERVICES}
    assert len(images) == 1  # all run the image built from the Dockerfile
    for name in FERL_SERVICES:
        s = services[name]
        cmd = [interpolate(a) for a in s["command"]]
        assert cmd[:2] == ["serve", name]
        opt = {cmd[i]: cmd[i + 1] for i in range(2, len(cmd) - 1) if cmd[i].startswith("--")}
        assert opt["--mode"] == "client" and opt["--connect"] == "tcp/router:7447"
        assert "--multicast-scouting" not in cmd and "--listen" not in cmd
        assert opt["--session"] == "demo" and opt["--recordings"] == "/recordings"
        assert "recordings:/recordings" in s["volumes"]
        assert s["stop_signal"] == "SIGINT"  # services flush and close their files on SIGINT
        assert "router" in s["depends_on"] or name == "teacher"
    assert "recordings" in compose["volumes"]


@pytest.mark.slow
def test_every_service_command_exists_and_starts_with_help(compose):
    """Each container's command (after the image's ENTRYPOINT ``ferl``) runs here with ``--help``."""
    procs = {}
    for name in FERL_SERVICES:
        cmd = [interpolate(a) for a in compose["services"][name]["command"]]
        procs[name] = (cmd, subprocess.Popen([sys.executable, "-m", "ferl.cli.main", *cmd, "--help"],
                                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    for name, (cmd, p) in procs.items():
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, f"{name}: {err}"
        assert f"usage: ferl serve {name}" in out
        for option in (a for a in cmd if a.startswith("--")):
            assert re.search(rf"{re.escape(option)}\b", out), f"{name}: {option} is not an option of the service"


def test_the_dockerfile_installs_the_pinned_project_and_runs_ferl():
    text = (ROOT / "Dockerfile").read_text()
    python = re.search(r"^FROM python:(\d+\.\d+)", text, re.M)
    assert python and python.group(1) == "3.11"
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"].startswith(">=3.11")
    for part in ("ferl", "services", "schemas"):
        assert re.search(rf"^COPY {part} \./{part}$", text, re.M), part
    assert "pyproject.toml" in text and "pip install" in text
    assert re.search(r'^ENTRYPOINT \["ferl"\]$', text, re.M)
    assert re.search(r"^VOLUME \[\"/recordings\"\]$", text, re.M)


def test_the_secure_variant_runs_the_router_with_tls_and_acls_and_each_service_with_its_session_config():
    secure = parse_yaml_subset((ROOT / "compose.secure.yaml").read_text())
    services = secure["services"]
    assert set(services) == {"router", *FERL_SERVICES}
    router = services["router"]
    assert router["command"] == ["-c", "/config/router.json5"]
    assert "./deploy/router.json5:/config/router.json5:ro" in router["volumes"]
    import zenoh

    config = zenoh.Config.from_file(str(ROOT / "deploy" / "router.json5"))
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == "/config/certs/users.txt"
    for name in FERL_SERVICES:
        cmd = [interpolate(a) for a in services[name]["command"]]
        opt = {cmd[i]: cmd[i + 1] for i in range(2, len(cmd) - 1) if cmd[i].startswith("--")}
        assert opt["--connect"] == "tls/router:7447" and opt["--mode"] == "client"
        assert opt["--zenoh-config"] == f"/config/certs/client-{opt['--session']}.json5"
        assert "./deploy/certs:/config/certs:ro" in services[name]["volumes"]
        rule = {r["id"]: r for r in acl["rules"]}[f"session-{opt['--session']}"]
        assert rule["key_exprs"] == [f"ferl/{opt['--session']}/**"]

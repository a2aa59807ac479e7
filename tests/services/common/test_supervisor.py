"""services/common/supervisor.py: the process supervisor used by tests, benchmarks and ``ferl up``."""

from __future__ import annotations

import pytest

from services.common.bus import Bus, BusConfig, loopback_endpoint
from services.common.supervisor import LocalSession, ServiceFailed, ServiceGroup, wait_up


@pytest.fixture()
def bus():
    ep = loopback_endpoint()
    b = Bus(BusConfig(listen=(ep,)), "sup1", "tester")
    yield b, ep
    b.close()


@pytest.mark.slow
def test_a_service_that_dies_while_starting_is_reported_at_once_with_its_error(bus, tmp_path):
    b, ep = bus
    with ServiceGroup() as group:
        ok = group.start("sim", "--session", "sup1", "--connect", ep, "--rerun", "off", "--recordings", str(tmp_path))
        dead = group.start("capture", "--session", "sup1", "--connect", ep, "--rerun", "off",
                           "--recordings", str(tmp_path), "--listen", "localhost")  # a bad endpoint: exits 2
        with pytest.raises(ServiceFailed) as info:
            wait_up(b, {"sim": ok, "capture": dead}, timeout=120)
        msg = str(info.value)
        assert "capture exited with code 2 while starting" in msg  # not the timeout's message
        assert "endpoint like" in msg  # the service's own error, from its stderr


@pytest.mark.slow
def test_services_that_come_up_pass_and_a_silent_one_times_out(bus, tmp_path):
    b, ep = bus
    with ServiceGroup() as group:
        sim = group.start("sim", "--session", "sup1", "--connect", ep, "--rerun", "off", "--recordings", str(tmp_path))
        wait_up(b, {"sim": sim}, timeout=120)
        other_session = group.start("capture", "--session", "sup2", "--connect", ep, "--rerun", "off",
                                    "--recordings", str(tmp_path))  # alive, but in another session
        with pytest.raises(ServiceFailed, match="capture did not come up within 3 s"):
            wait_up(b, {"capture": other_session}, timeout=3)


def test_a_local_session_names_its_folder_and_gives_every_service_the_same_options(tmp_path):
    s = LocalSession.create("up", None, tmp_path)
    assert s.name.startswith("up-") and s.logs.is_dir() and s.dir == tmp_path / s.name
    assert s.endpoint.startswith("tcp/127.0.0.1:")
    assert LocalSession.create("up", None, tmp_path).name != s.name
    named = LocalSession.create("teach", "mine", tmp_path)
    assert named.name == "mine" and (tmp_path / "mine" / "logs").is_dir()
    assert named.service_args() == ["--session", "mine", "--connect", named.endpoint, "--recordings", str(tmp_path)]
    assert named.service_args("off", "rerun+http://x", "z.json")[-6:] == [
        "--rerun", "off", "--rerun-url", "rerun+http://x", "--zenoh-config", "z.json"]

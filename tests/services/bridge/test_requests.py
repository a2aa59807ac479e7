"""The page's requests, checked field by field before anything reaches the bus."""

from __future__ import annotations

import math

import pytest

from services.bridge.requests import REQUESTS, BadRequest, parse


def test_every_request_of_the_page_parses_to_its_checked_fields():
    assert parse({"action": "jog", "v": [1, 0, -0.5]}) == ("jog", {"v": [1.0, 0.0, -0.5]})
    assert parse({"action": "jog", "w": [0, 0, 1], "fine": True}) == ("jog", {"w": [0.0, 0.0, 1.0], "fine": True})
    assert parse({"action": "labels", "v0": 1, "vn": 0}) == ("labels", {"v0": 1.0, "vn": 0.0})
    assert parse({"action": "joint", "index": 6, "value": -1.5}) == ("joint", {"index": 6, "value": -1.5})
    assert parse({"action": "delete", "trace": "0012-laptop"}) == ("delete", {"trace": "0012-laptop"})
    assert parse({"action": "record"}) == ("record", {})
    assert set(REQUESTS) >= {"jog", "joint", "move_to", "undo", "feature", "labels", "record", "stop", "discard",
                             "delete", "train", "start_task", "push"}


@pytest.mark.parametrize("body, field", [
    (None, "request"), ("record", "request"), ({}, "action"), ({"action": 3}, "action"),
    ({"action": "jog", "v": [math.nan, 0, 0]}, "v[0]"), ({"action": "jog", "v": [0, 0, 1e9]}, "v[2]"),
    ({"action": "jog", "v": "up"}, "v"), ({"action": "joint", "index": 1.0, "value": 0}, "index"),
    ({"action": "joint", "index": True, "value": 0}, "index"), ({"action": "joint", "index": 0}, "value"),
    ({"action": "move_to", "x": 0, "y": 0}, "z"), ({"action": "feature", "name": "-x"}, "name"),
    ({"action": "feature", "name": "x" * 65}, "name"), ({"action": "feature", "name": "a\n"}, "name"),
    ({"action": "delete", "trace": ""}, "trace"), ({"action": "push", "direction": [1, 0], "force": 500}, "force"),
    ({"action": "stop", "v0": 1}, "v0"),
])
def test_a_bad_request_names_its_field(body, field):
    with pytest.raises(BadRequest) as e:
        parse(body)
    assert e.value.field == field and str(e.value).startswith(f"{field}: ")

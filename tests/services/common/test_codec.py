"""The wire format: every schema round-trips, arrays travel as binary, bad messages are rejected by reason."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from ferl.sim import EEVelocity, ExecuteTrajectory, Push, Simulator
from ferl.features.traces import FeatureTrace
from ferl.state import make_states
from services.common import codec, messages
from services.common.codec import (
    CodecError,
    MalformedMessage,
    SchemaViolation,
    UnknownSchema,
    UnsupportedVersion,
    WrongSchema,
    decode,
    encode,
)
from services.common.keys import KEY_TABLE, BadName, Keys

SCHEMA_DIR = Path(__file__).resolve().parents[3] / "schemas"


def _header(payload: bytes) -> dict:
    (hlen,) = struct.unpack_from("<I", payload, 8)
    return json.loads(payload[12:12 + hlen])


def _reframe(payload: bytes, header: dict | None, raw: bytes | None = None) -> bytes:
    """The same array data behind a modified header (or ``raw`` header bytes; padding recomputed)."""
    (hlen,) = struct.unpack_from("<I", payload, 8)
    start = 12 + hlen + (-(12 + hlen)) % 8
    text = raw if raw is not None else json.dumps(header).encode()
    return payload[:8] + struct.pack("<I", len(text)) + text + bytes((-(12 + len(text))) % 8) + payload[start:]


@pytest.fixture(scope="module")
def state_payload() -> bytes:
    return messages.encode_state(Simulator().state(), 3, "sim-1", rate=100.0, physics_rate=500.0)


def test_every_schema_file_is_named_and_versioned():
    files = sorted(p.stem for p in SCHEMA_DIR.glob("*.json"))
    assert files == sorted(codec.schemas())
    for name in ("state", "command", "trace", "trace-ack", "learned-feature", "training-progress", "service-status"):
        assert name in files
    for s in codec.schemas().values():
        assert s.document["$schema"].startswith("https://json-schema.org/draft/2020-12")
        assert s.document["properties"]["schema"] == {"const": s.name}


def test_readme_lists_every_key_and_schema():
    readme = (SCHEMA_DIR / "README.md").read_text()
    for key, schema, _, _ in KEY_TABLE:
        assert f"| `{key}` | {schema} |" in readme
    for name in codec.schemas():
        assert f"[`{name}`]({name}.json)" in readme


def test_state_round_trip_keeps_every_array_bit_exact(state_payload):
    sim = Simulator()
    s = sim.state()
    msg = decode(state_payload, "state")
    assert (msg.schema, msg.version) == ("state", codec.schema("state").version)
    assert msg.fields["seq"] == 3 and msg.fields["instance"] == "sim-1"
    back = messages.sim_state(msg)
    for name in ("q", "dq", "tau", "tau_ext", "fingers", "rot", "pos", "objects"):
        np.testing.assert_array_equal(getattr(back, name), getattr(s, name))
    np.testing.assert_allclose(messages.state_vector(msg), make_states(s.q, s.objects), atol=1e-12)


def test_arrays_travel_as_binary_not_json(state_payload):
    header = _header(state_payload)
    assert header["arrays"]["rot"] == {"dtype": "<f8", "shape": [7, 3, 3], "offset": header["arrays"]["rot"]["offset"]}
    text = json.dumps(header)
    assert "0.77905" not in text  # no float of the state in the header
    n_floats = 7 * 4 + 3 + 63 + 21 + 6
    assert len(state_payload) < n_floats * 8 + len(text) + 12 + 8 * 9  # raw buffers + header, nothing more


def test_decoded_arrays_are_read_only_copies(state_payload):
    msg = decode(state_payload)
    with pytest.raises(ValueError):
        msg.arrays["q"][0] = 1.0


@pytest.mark.parametrize("command", [
    EEVelocity(v=(0.0, 0.1, 0.0), w=(0.0, 0.0, 0.5), duration=0.2),
    ExecuteTrajectory(waypoints=np.tile(np.arange(7.0), (4, 1)), times=(0.5, 1.0, 1.5, 2.0)),
    Push(force=(5.0, 0.0, 0.0), duration=0.3, mode="spring"),
])
def test_commands_round_trip(command):
    back, cmd_id = messages.command(decode(messages.encode_command(command, 12), "command"))
    assert cmd_id == 12 and type(back) is type(command)
    for name in command.parts()[1]:
        np.testing.assert_array_equal(getattr(back, name), getattr(command, name))
    assert command.parts()[0] == back.parts()[0]


def test_trace_round_trip_keeps_order_values_and_provenance():
    q = np.linspace(np.zeros(7), np.full(7, 0.5), 30) + 3.0
    tr = FeatureTrace(make_states(q, np.zeros(6)), v0=0.8, vn=0.1, feature="laptop", name="0001-laptop",
                      timestamps=np.linspace(0, 2, 30), provenance={"source": "auto", "gaps": [], "start_seq": 4})
    back = messages.trace(decode(messages.encode_trace(tr, "0001-laptop", "traces/0001-laptop.npz"), "trace"))
    np.testing.assert_array_equal(back.states, tr.states)
    np.testing.assert_array_equal(back.timestamps, tr.timestamps)
    assert (back.v0, back.vn, back.feature) == (0.8, 0.1, "laptop")
    assert back.provenance["start_seq"] == 4 and back.provenance["path"] == "traces/0001-laptop.npz"


@pytest.mark.parametrize("name, fields, arrays, broken", [
    ("trace-ack", {"event": "stored", "id": "0001-x", "by": "capture"}, {}, {"event": "eaten"}),
    ("training-progress", {"name": "laptop", "phase": "training", "epoch": 3, "epochs": 100, "loss": 0.2}, {},
     {"epoch": "three"}),
    ("learned-feature", {"name": "laptop", "version": 1, "subspace": "27d", "n_traces": 10,
                         "path": "features/laptop.safetensors", "format": "safetensors"},
     {"model": np.frombuffer(b"\x00\x01\x02", dtype=np.uint8)}, {"version": -1}),
    ("service-status", {"service": "sim", "instance": "a", "session": "s", "pid": 1, "state": "ready",
                        "counters": {"rejected.malformed": 2}}, {}, {"state": "asleep"}),
    ("capture-command", {"action": "configure", "auto": False}, {}, {"action": "explode"}),
])
def test_other_message_types_round_trip_and_their_schema_is_enforced(name, fields, arrays, broken):
    back = decode(encode(name, fields, arrays), name)
    assert back.schema == name and back.version == codec.schema(name).version
    assert {k: back.fields[k] for k in fields} == fields
    assert set(back.arrays) == set(arrays)
    for k, a in arrays.items():
        assert back.arrays[k].dtype == a.dtype
        np.testing.assert_array_equal(back.arrays[k], a)
    with pytest.raises(SchemaViolation, match=next(iter(broken))):
        encode(name, {**fields, **broken}, arrays)


@pytest.mark.parametrize("payload, error", [
    (b"", MalformedMessage),
    (b"garbage", MalformedMessage),
    (b"NOPE" + bytes(8), MalformedMessage),
    (b"FERL\x01\x00\x00\x00" + struct.pack("<I", 10_000) + b"{}", MalformedMessage),
    (b"FERL\x01\x00\x00\x00" + struct.pack("<I", 3) + b"{x}", MalformedMessage),
    (b"FERL\x09\x00\x00\x00" + struct.pack("<I", 2) + b"{}", UnsupportedVersion),
])
def test_malformed_frames_are_rejected(payload, error):
    with pytest.raises(error) as info:
        decode(payload)
    assert isinstance(info.value, CodecError)


def test_unknown_major_version_is_rejected_but_a_newer_minor_is_accepted(state_payload):
    h = _header(state_payload)
    with pytest.raises(UnsupportedVersion, match="version '2.0'") as info:
        decode(_reframe(state_payload, dict(h, version="2.0")))
    assert info.value.reason == "version"
    newer = dict(h, version="1.7", fields=dict(h["fields"], new_field="ignored"))
    msg = decode(_reframe(state_payload, newer), "state")
    assert msg.version == "1.7" and msg.fields["new_field"] == "ignored"


def test_schema_violations_name_the_field(state_payload):
    h = _header(state_payload)
    no_seq = dict(h, fields={k: v for k, v in h["fields"].items() if k != "seq"})
    with pytest.raises(SchemaViolation, match="missing required 'seq'"):
        decode(_reframe(state_payload, no_seq))
    bad_shape = json.loads(json.dumps(h))
    bad_shape["arrays"]["q"]["shape"] = [6]
    with pytest.raises(SchemaViolation, match=r"arrays\.q\.shape"):
        decode(_reframe(state_payload, bad_shape))
    with pytest.raises(SchemaViolation, match=r"fields\.seq"):
        encode("state", dict(h["fields"], seq=-1))


def test_arrays_past_the_end_or_non_finite_are_malformed(state_payload):
    with pytest.raises(MalformedMessage, match="past the end"):
        decode(state_payload[:-100])
    s = Simulator().state()
    fields = _header(messages.encode_state(s, 0, "x"))["fields"]
    arrays = {k: getattr(s, k) for k in ("q", "dq", "tau", "tau_ext", "fingers", "rot", "pos", "objects")}
    arrays["dq"] = np.full(7, np.nan)
    with pytest.raises(MalformedMessage, match="NaN"):
        decode(encode("state", fields, arrays))


def test_unknown_and_unexpected_schemas_are_rejected(state_payload):
    h = _header(state_payload)
    with pytest.raises(UnknownSchema):
        decode(_reframe(state_payload, dict(h, schema="weather")))
    with pytest.raises(WrongSchema, match="expected a command message, got 'state'"):
        decode(state_payload, "command")
    with pytest.raises(UnknownSchema):
        encode("weather", {})


def test_command_schema_requires_the_arrays_of_each_kind():
    with pytest.raises(SchemaViolation, match="missing required 'force'"):
        encode("command", {"kind": "push", "duration": 1.0})
    with pytest.raises(SchemaViolation, match="kind"):
        encode("command", {"kind": "teleport"})
    with pytest.raises(SchemaViolation):
        encode("command", {"kind": "ee_velocity"}, {"v": np.zeros(4)})


def test_keys_follow_the_documented_space():
    k = Keys("demo")
    assert k.sim_state == "ferl/demo/sim/state"
    assert k.trace("0003-laptop") == "ferl/demo/capture/trace/0003-laptop"
    assert k.feature_model("laptop") == "ferl/demo/feature/laptop/model"
    assert k.status("capture") == "ferl/demo/status/capture"
    assert k.alive("sim", "host-1") == "ferl/demo/alive/sim/host-1"
    for bad in ("", "a/b", "*", "x y", "-x"):
        with pytest.raises(BadName):
            Keys(bad)


# --- limits: nothing in a frame raises anything but a CodecError, nothing is allocated for it --------
def test_names_are_matched_whole_with_a_maximum_length():
    """Defect 5: ``^...$`` let "laptop\\n" through (``$`` matches before a final newline)."""
    for bad in ("laptop\n", "a" * 65, "", "-a", "a b"):
        with pytest.raises(BadName):
            Keys("s").feature_cmd(bad)
        with pytest.raises(SchemaViolation):
            encode("capture-command", {"action": "record", "feature": bad})
    assert Keys("s").feature_cmd("a" * 64).endswith("a" * 64 + "/cmd")


def test_trailing_bytes_oversized_frames_deep_headers_huge_integers_and_nan_are_malformed(state_payload):
    h = _header(state_payload)
    with pytest.raises(MalformedMessage, match="bytes after the last array"):
        decode(state_payload + bytes(16))
    with pytest.raises(codec.TooLarge):
        decode(state_payload + bytes(1 << 20))
    deep = b"[" * 100_000 + b"]" * 100_000
    with pytest.raises(MalformedMessage):
        decode(state_payload[:8] + struct.pack("<I", len(deep)) + deep)
    with pytest.raises(MalformedMessage, match="nests deeper"):
        decode(_reframe(state_payload, dict(h, fields=dict(h["fields"], cmd_kind="hold", x=[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]))))
    text = json.dumps(h).encode()
    for bad in (text.replace(b'"cmd_id": -1', b'"cmd_id": ' + b"9" * 5000),
                text.replace(b'"wall_time": ', b'"wall_time": NaN, "w": '),
                text.replace(b'"wall_time": ', b'"wall_time": 1e999, "w": ')):
        assert bad != text
        with pytest.raises(MalformedMessage):
            decode(_reframe(state_payload, None, raw=bad))


def test_random_corruptions_never_raise_anything_but_a_codec_error(state_payload):
    rng = np.random.default_rng(0)
    for _ in range(2000):
        b = bytearray(state_payload)
        for i in rng.integers(0, len(b), rng.integers(1, 8)):
            b[i] = rng.integers(0, 256)
        cut = int(rng.integers(0, len(b) + 1)) if rng.random() < 0.2 else len(b)
        try:
            decode(bytes(b[:cut]))
        except CodecError:
            pass


def test_array_dimensions_are_bounded_by_the_schema():
    states = np.zeros((messages.MAX_TRACE_STATES + 1, 97))
    with pytest.raises(SchemaViolation, match="maximum"):
        encode("trace", {"id": "0001-x", "feature": "x", "name": "n", "v0": 1.0, "vn": 0.0, "source": "file",
                         "n": len(states), "path": "traces/0001-x.npz"}, {"states": states})


# --- the codec's validator against the standard one (jsonschema, draft 2020-12) ------------------
def _valid_messages() -> dict[str, bytes]:
    """One valid message of every schema, made by the code that sends it where there is one."""
    from ferl.sim.interaction import Interaction, InteractionConfig, InteractionEvent
    from services.sim.interaction import encode_interaction

    m = 4
    it = Interaction(3, 7, 20, np.linspace(0, 0.03, m), np.arange(m, dtype=np.int64), np.ones((m, 7)),
                     np.zeros((m, 7)), np.zeros((m, 7)), np.zeros((m, 3)), np.zeros((m, 3)), 0.04)
    q = np.linspace(np.zeros(7), np.full(7, 0.5), 30) + 3.0
    tr = FeatureTrace(make_states(q, np.zeros(6)), v0=0.8, vn=0.1, feature="laptop", name="0001-laptop",
                      timestamps=np.linspace(0, 2, 30), provenance={"source": "auto", "gaps": []})
    plan = np.zeros((10, 7))
    out = {
        "state": messages.encode_state(Simulator().state(), 3, "sim-1", rate=100.0, physics_rate=500.0,
                                       boot="0123456789abcdef"),
        "command": messages.encode_command(ExecuteTrajectory(waypoints=np.zeros((5, 7)), times=np.linspace(0, 1, 5)), 2),
        "trace": messages.encode_trace(tr, "0001-laptop", "traces/0001-laptop.npz", stored_at=1.0),
        "interaction": encode_interaction(InteractionEvent("end", it), "sim-1", InteractionConfig()),
        "capture-command": encode("capture-command", {"action": "record", "feature": "laptop", "v0": 1.0, "id": 1}),
        "feature-command": encode("feature-command", {"action": "configure", "options": {"epochs": 3}, "id": 2}),
        "feature-query": encode("feature-query", {"id": 1, "action": "teach", "n_traces": 3, "feature": "laptop",
                                                  "epsilon": 0.1, "known": ["table"]}),
        "reward-command": encode("reward-command", {"action": "start", "id": 1}),
        "reward-state": encode("reward-state", {"seq": 0, "phase": "planning", "features": ["table"], "weights": [1.0], "plan_id": 1,
                                                "epsilon": 0.1, "sim_time": 0.0, "wall_time": 1.0, "info": {}},
                               {"plan": plan, "times": np.linspace(0, 1, 10)}),
        "trace-ack": encode("trace-ack", {"event": "stored", "id": "0001-laptop", "by": "capture", "cmd_id": 1}),
        "trace-index": encode("trace-index", {"traces": [{"id": "0001-laptop", "feature": "laptop", "source": "auto",
                                                          "n": 30, "path": "traces/0001-laptop.npz", "v0": 1.0,
                                                          "vn": 0.0, "stored_at": 1.0}]}),
        "training-progress": encode("training-progress", {"name": "laptop", "phase": "training", "epoch": 3,
                                                          "epochs": 100, "loss": 0.2}),
        "learned-feature": encode("learned-feature", {"name": "laptop", "version": 1, "subspace": "27d", "n_traces": 10,
                                                      "path": "features/laptop.safetensors", "format": "safetensors"},
                                  {"model": np.frombuffer(b"\x00\x01\x02", dtype=np.uint8)}),
        "service-status": encode("service-status", {"service": "sim", "instance": "a", "session": "s", "pid": 1,
                                                    "state": "ready", "counters": {"rejected.malformed": 2}}),
    }
    return out


_WRONG = (None, True, 0, -1, 2.5, 1e12, "x", "laptop\n", "a" * 300, [], [1.0] * 7, {}, {"x": 1})


def _mutations(h: dict) -> list[tuple[str, dict]]:
    """Headers next to a valid one: each field removed or replaced, one added, each array descriptor
    bent, the schema name and version wrong."""
    import copy

    out = []

    def edit(what: str, fn) -> None:
        m = copy.deepcopy(h)
        fn(m)
        out.append((what, m))

    for k in list(h["fields"]):
        edit(f"fields.{k} removed", lambda m, k=k: m["fields"].pop(k))
        for v in _WRONG:
            edit(f"fields.{k} = {v!r:.20}", lambda m, k=k, v=v: m["fields"].__setitem__(k, v))
    edit("unexpected field", lambda m: m["fields"].__setitem__("zz_unexpected", 1))
    for k, d in h["arrays"].items():
        edit(f"arrays.{k} removed", lambda m, k=k: m["arrays"].pop(k))
        edit(f"arrays.{k} dtype", lambda m, k=k: m["arrays"][k].__setitem__("dtype", "<i4"))
        edit(f"arrays.{k} one more dimension", lambda m, k=k: m["arrays"][k]["shape"].append(2))
        edit(f"arrays.{k} offset", lambda m, k=k: m["arrays"][k].__setitem__("offset", -8))
        for i in range(len(d["shape"])):
            for v in (0, 96, 7, 3, 10**6):
                edit(f"arrays.{k}.shape[{i}] = {v}", lambda m, k=k, i=i, v=v: m["arrays"][k]["shape"].__setitem__(i, v))
    edit("unexpected array", lambda m: m["arrays"].__setitem__("zz", {"dtype": "<f8", "shape": [1], "offset": 0}))
    edit("schema name", lambda m: m.__setitem__("schema", "other"))
    edit("version", lambda m: m.__setitem__("version", "x.1"))
    return out


def _stricter_by_design(header: dict) -> bool:
    """Whether ``header`` has a value the codec must reject although JSON Schema allows it: a name
    ending in a newline (``pattern`` searches and ``$`` matches before a final newline; the codec
    matches names whole) or an integral float where an integer is expected (``1e12`` is an
    ``integer`` to JSON Schema; to the codec only an integer literal is)."""
    return any(isinstance(v, str) and v.endswith("\n") or isinstance(v, float) and v.is_integer()
               for v in header["fields"].values())


def test_the_codecs_validator_agrees_with_jsonschema_on_every_schema():
    """Same verdict as the standard validator on a valid message of every schema and on hundreds of
    invalid neighbours; the codec is stricter only where it must be (:func:`_stricter_by_design`)."""
    jsonschema = pytest.importorskip("jsonschema")
    valid = _valid_messages()
    assert set(valid) == set(codec.schemas()), "a valid message of every schema"
    checked = 0
    for name, payload in valid.items():
        sch = codec.schema(name)
        std = jsonschema.Draft202012Validator(sch.document)
        h = _header(payload)
        assert decode(payload, name).schema == name and std.is_valid(h), name
        for what, m in _mutations(h):
            try:
                sch.validate(m)
                ours = True
            except SchemaViolation:
                ours = False
            theirs = std.is_valid(m)
            if theirs and not ours:
                assert _stricter_by_design(m), f"{name}, {what}: only the codec rejects it"
            else:
                assert ours == theirs, f"{name}, {what}: codec {'accepts' if ours else 'rejects'}, jsonschema does not"
            checked += 1
    assert checked > 1000

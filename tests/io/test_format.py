"""Trace/trajectory files and the dataset importer: round trips, and bad input refused cleanly."""

from __future__ import annotations

import json
import pickle
import zipfile

import numpy as np
import pytest

from ferl.cli.main import main
from ferl.features.traces import FeatureTrace, InvalidTrace
from ferl.io.dataset import import_dataset, read_dataset_demos, read_dataset_traces
from ferl.io.format import BadFile, load_trace, load_traces, load_trajectories, save_trace
from ferl.io.safe_pickle import UnsafePickle, load_restricted
from ferl.state import make_states


def _trace(n=5, **kw):
    q = np.linspace(0, 1, n)[:, None] * np.ones(7)
    return FeatureTrace(make_states(q, np.zeros(6)), **kw)


def test_trace_round_trip(tmp_path):
    t = _trace(v0=0.8, vn=0.1, feature="laptop", name="t1", timestamps=np.arange(5.0), provenance={"who": "test"})
    back = load_trace(save_trace(tmp_path / "t1.npz", t))
    assert np.array_equal(back.states, t.states) and np.array_equal(back.timestamps, t.timestamps)
    assert (back.v0, back.vn, back.feature, back.name) == (0.8, 0.1, "laptop", "t1")
    assert back.provenance["who"] == "test"
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temporary


@pytest.mark.parametrize(
    "kw,field",
    [(dict(v0=1.2), "v0"), (dict(vn=-0.1), "vn"), (dict(v0=0.3, vn=0.5), "vn"), (dict(v0=float("nan")), "v0")],
)
def test_invalid_relative_values_name_the_field(kw, field):
    with pytest.raises(InvalidTrace, match=f"trace 'x': {field}"):
        _trace(name="x", **kw)


def test_too_short_or_nan_trace_rejected():
    with pytest.raises(InvalidTrace, match="at least 2"):
        _trace(n=1)
    s = _trace().states.copy()
    s[2, 5] = np.nan
    with pytest.raises(InvalidTrace, match="non-finite"):
        FeatureTrace(s, name="nan")


def test_truncated_file_is_rejected_with_its_name(tmp_path):
    p = save_trace(tmp_path / "t.npz", _trace())
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(BadFile, match="t.npz: truncated"):
        load_trace(p)


def test_wrong_version_is_rejected(tmp_path):
    p = save_trace(tmp_path / "t.npz", _trace())
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes())
    meta["schema_version"] = "2.0"
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(p, **arrays)
    with pytest.raises(BadFile, match="schema_version '2.0' is not supported"):
        load_trace(p)


def test_nan_and_wrong_shape_in_file_rejected(tmp_path):
    p = save_trace(tmp_path / "t.npz", _trace())
    for bad, match in [(np.full((3, 97), np.nan), "NaN"), (np.zeros((3, 90)), r"\(n, 97\)")]:
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["states"] = bad
        np.savez(tmp_path / "bad.npz", **arrays)
        with pytest.raises(BadFile, match=match):
            load_trace(tmp_path / "bad.npz")


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_malicious_pickle_refused_and_nothing_written(tmp_path):
    p = tmp_path / "traces_laptop.p"
    p.write_bytes(pickle.dumps([_Evil(), np.zeros((3, 97))]))
    with pytest.raises(UnsafePickle, match="builtins.print"):
        load_restricted(p)
    out = tmp_path / "out"
    assert main(["dataset", "import", str(p), "--feature", "laptop", "--out", str(out)]) == 1
    assert not out.exists()


def test_importer_round_trip_reverses_to_high_to_low(dataset_dir, tmp_path):
    files = import_dataset(dataset_dir / "traces_laptop.p", tmp_path, "laptop")
    raw = load_restricted(dataset_dir / "traces_laptop.p")
    traces = load_traces(tmp_path)
    assert len(files) == len(traces) == 20 and sum(len(t) for t in traces) == 603
    assert np.array_equal(traces[3].states, raw[3][::-1])
    assert traces[3].feature == "laptop" and traces[3].provenance["reversed"] is True
    # object positions are kept per state (10 traces hold a different human after row 0)
    assert np.allclose(traces[0].states[:-1, 91:94], (-0.6, -0.55, 0.0))


def test_demos_import_with_fk_states(dataset_dir, tmp_path):
    demos = read_dataset_demos(dataset_dir / "demos_tablelaptop_case1.p")
    assert len(demos) == 20 and demos[0].states.shape == (28, 97)
    import_dataset(dataset_dir / "demos_tablelaptop_case1.p", tmp_path)
    back = load_trajectories(tmp_path)
    assert np.array_equal(back[0].states, demos[0].states)
    assert np.allclose(back[0].q, load_restricted(dataset_dir / "demos_tablelaptop_case1.p")[0])


def test_read_dataset_traces_names_feature_from_file(dataset_dir):
    assert read_dataset_traces(dataset_dir / "traces_coffee.p")[0].feature == "coffee"


def test_cli_lists_subcommands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "dataset" in capsys.readouterr().out


def test_a_billion_laughs_pickle_is_refused_quickly_by_the_item_budget(tmp_path):
    """Defect 4: 12 KB of nested shared references used to make the checker walk 8e9 items."""
    level = [1.0] * 300
    for _ in range(3):
        level = [level] * 300
    p = tmp_path / "traces_laptop.p"
    p.write_bytes(pickle.dumps(level))
    assert p.stat().st_size < 20_000
    with pytest.raises(UnsafePickle, match="more than 1000000 objects"):
        load_restricted(p)
    assert main(["dataset", "import", str(p), "--feature", "laptop", "--out", str(tmp_path / "out")]) == 1


def _npz_with(path, meta, states_npy: bytes | None = None):
    import io

    buf = io.BytesIO()
    np.save(buf, np.frombuffer(meta if isinstance(meta, bytes) else json.dumps(meta).encode(), np.uint8))
    st = io.BytesIO()
    np.save(st, np.zeros((3, 97)))
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("meta.npy", buf.getvalue())
        z.writestr("states.npy", states_npy if states_npy is not None else st.getvalue())
    return path


def test_hostile_trace_files_are_bad_files_never_other_errors(tmp_path):
    """Defect 2: a deep meta, provenance: 5, feature: 5, an npy header claiming 1e9 rows."""
    import io

    base = {"format": "ferl.trace", "schema_version": "1.0", "order": "high_to_low"}
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**9, 97)})
    cases = {"deep": (b"[" * 100_000 + b"]" * 100_000, None, "meta is not valid JSON"),
             "list": ([1, 2], None, "must be a JSON object"),
             "prov": ({**base, "provenance": 5}, None, "provenance must be an object"),
             "feat": ({**base, "feature": 5}, None, "feature must be a string"),
             "huge": (base, header.getvalue() + bytes(800), "declares")}
    for name, (meta, states, match) in cases.items():
        with pytest.raises(BadFile, match=match):
            load_trace(_npz_with(tmp_path / f"{name}.npz", meta, states))

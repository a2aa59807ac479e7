"""``ferl`` itself: --help without the command modules, --version, defaults in help, exit codes, old spellings."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ferl.cli.main import COMMANDS, build_parser, main, package_version


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_help_lists_every_command_without_importing_torch_or_any_command_module():
    r = _run("import sys\nfrom ferl.cli.main import main\n"
             "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
             "heavy = [m for m in ('torch', 'zenoh', 'rerun', *[f'ferl.cli.{c}' for c in %r]) if m in sys.modules]\n"
             "print('HEAVY', heavy)" % (list(COMMANDS),))
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout
    for name in (*COMMANDS, "up", "serve", "session"):
        assert f"    {name}" in r.stdout, name


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"ferl {package_version()}"


def test_help_shows_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["reward", "eval", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: 10000)" in text and "--gt GT" in text


def test_usage_errors_exit_2_and_runtime_errors_exit_1(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--no-such-option"])
    assert exc.value.code == 2
    assert main([]) == 2
    assert main(["feature", "predict", str(tmp_path / "missing.safetensors"), "--states", "x.npz", "--out", "y.npy"]) == 1
    assert "error" in capsys.readouterr().err


@pytest.mark.parametrize("argv, dest, value", [
    (["up", "--traces", "4"], "traces", 4), (["up", "--n-traces", "5"], "traces", 5),
    (["reward", "demos", "--gt", "gt:table=1", "--out", "d", "--n", "3"], "n", 3),
    (["reward", "demos", "--gt", "gt:table=1", "--out", "d", "--n-demos", "2"], "n", 2),
    (["experiment", "features", "--workers", "3"], "jobs", 3), (["experiment", "features", "--jobs", "2"], "jobs", 2),
    (["plan", "--reward", "gt:table=1", "--start", "0", "--goal", "0", "--scene", "between"], "scene", "between-objects"),
])
def test_old_spellings_still_parse_beside_the_one_documented_name(argv, dest, value):
    assert getattr(build_parser(argv[0]).parse_args(argv), dest) == value

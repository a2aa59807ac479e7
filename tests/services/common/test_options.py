"""services/common/options.py: config dataclasses generate their CLI options (defaults stated once)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Literal

import pytest

from ferl.capture import CaptureConfig
from ferl.errors import FerlError
from services.common.options import ConfigError, add_options, field_docs, from_args, option


@dataclass(frozen=True)
class Demo:
    rate: float = 100.0
    """States per second (Hz, 100 %)."""
    n: int = 3
    mode: Literal["drop", "block"] = "drop"
    """What a stalled subscriber gets."""
    realtime: bool = field(default=True, metadata=option("as fast as possible", flag="--fast"))
    verbose: bool = False
    hidden: tuple[int, ...] = (64, 64)
    """Layer sizes."""
    names: tuple[str, ...] = field(default=(), metadata=option("a name (repeatable)", flag="--name", repeat=True))
    internal: int = field(default=7, metadata=option(cli=False))

    def __post_init__(self) -> None:
        if self.n < 0:
            raise FerlError(f"expected n >= 0, got {self.n}", field="Demo.n")


def parse(cls, argv, **kw):
    p = argparse.ArgumentParser(prog="t")
    add_options(p, cls, **kw)
    return p, p.parse_args(argv)


def test_defaults_come_from_the_dataclass():
    _, args = parse(Demo, [])
    assert from_args(Demo, args) == Demo()


def test_each_field_is_a_kebab_case_option_of_its_type():
    _, args = parse(Demo, ["--rate", "50", "--n", "2", "--mode", "block", "--fast", "--verbose", "--hidden", "8,4",
                           "--name", "a", "--name", "b"])
    assert from_args(Demo, args) == Demo(rate=50.0, n=2, mode="block", realtime=False, verbose=True, hidden=(8, 4),
                                         names=("a", "b"))
    with pytest.raises(SystemExit):
        parse(Demo, ["--internal", "3"])  # not an option
    with pytest.raises(SystemExit):
        parse(Demo, ["--mode", "stall"])  # choices from the Literal


def test_help_is_the_field_docstring_with_the_default():
    p, _ = parse(Demo, [])
    text = " ".join(p.format_help().split())
    assert "States per second (Hz, 100 %). (default: 100)" in text
    assert "Layer sizes. (default: 64,64)" in text and "What a stalled subscriber gets. (default: drop)" in text
    assert "--fast as fast as possible" in text
    assert field_docs(CaptureConfig)["n_states"].startswith("States per trace after resampling")


def test_errors_name_the_flag():
    _, args = parse(Demo, ["--n", "-1"])
    with pytest.raises(ConfigError) as info:
        from_args(Demo, args)
    assert (info.value.field, str(info.value)) == ("--n", "--n: expected n >= 0, got -1")
    _, args = parse(Demo, ["--hidden", "8,x"])
    with pytest.raises(ConfigError, match=r"^--hidden: expected comma-separated integers, got '8,x'$"):
        from_args(Demo, args)
    _, args = parse(Demo, ["--rate", "fast"])
    with pytest.raises(ConfigError, match=r"^--rate: expected a number, got 'fast'$"):
        from_args(Demo, args)


def test_a_library_config_with_a_prefix_and_a_subset():
    only = ("n_states", "rest_speed", "move_speed")
    _, args = parse(CaptureConfig, ["--cap-rest-speed", "0.01"], prefix="cap-", only=only)
    assert from_args(CaptureConfig, args, prefix="cap-", only=only) == CaptureConfig(rest_speed=0.01)
    _, args = parse(CaptureConfig, ["--cap-move-speed", "0.001"], prefix="cap-", only=only)
    with pytest.raises(ConfigError) as info:
        from_args(CaptureConfig, args, prefix="cap-", only=only)
    assert info.value.field == "--cap-move-speed"


def test_items_parsed_by_a_hook_and_defaults_from_a_nested_config():
    from ferl.planning import PlannerConfig

    @dataclass(frozen=True)
    class Outer:
        pairs: tuple[tuple[str, str], ...] = field(default=(("a", "b"),), metadata=option(
            "NAME=VALUE (repeatable)", flag="--pair", repeat=True, parse=lambda t: tuple(t.split("=", 1))))

    _, args = parse(Outer, [])
    assert from_args(Outer, args) == Outer()  # a repeated option never given: the field's default
    _, args = parse(Outer, ["--pair", "x=1", "--pair", "y=2"])
    assert from_args(Outer, args).pairs == (("x", "1"), ("y", "2"))
    nested = PlannerConfig(table_margin=0.15)
    p, args = parse(PlannerConfig, [], only=("table_margin",), defaults=nested)
    assert "(default: 0.15)" in p.format_help()
    assert from_args(PlannerConfig, args, only=("table_margin",), defaults=nested, seed=3) == PlannerConfig(
        table_margin=0.15, seed=3)

"""The command-line grammar of `unlight capture`: -o/--out on every command that writes,
help text on every option, repeated values one way."""

from __future__ import annotations

import argparse

import pytest

from capture import cli


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="unlight")
    cli.register(p.add_subparsers(dest="command"))
    return p


def subcommands(p: argparse.ArgumentParser):
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                yield name, sp
                yield from ((f"{name} {n}", s) for n, s in subcommands(sp))


@pytest.mark.parametrize("argv", [
    ["capture", "shoot", "virtual://a", "-o", "D"],
    ["capture", "shoot", "virtual://a", "--out", "D"],
    ["capture", "shoot", "virtual://a", "--output", "D"],   # the old spelling still works
    ["capture", "run", "--rig", "r.toml", "-o", "D"],
    ["capture", "run", "--rig", "r.toml", "--out", "D"],
])
def test_writers_take_o_and_out(argv):
    assert parser().parse_args(argv).out == "D"


def test_every_option_has_help_and_the_old_alias_is_hidden():
    seen = 0
    for name, sp in subcommands(parser()):
        for a in sp._actions:
            if not a.option_strings or isinstance(a, argparse._HelpAction):
                continue
            seen += 1
            if a.option_strings == ["--output"]:
                assert a.help == argparse.SUPPRESS
            else:
                assert a.help and a.help != argparse.SUPPRESS, f"capture {name}: {a.option_strings}"
    assert seen > 20
    shoot = dict(subcommands(parser()))["capture shoot"].format_help()
    assert "-o DIR, --out DIR" in shoot and "--output" not in shoot


def test_exposure_is_repeated():
    args = parser().parse_args(["capture", "shoot", "virtual://a", "-o", "D",
                                "--exposure", "1/125", "--exposure", "1/30"])
    assert args.exposure == ["1/125", "1/30"]

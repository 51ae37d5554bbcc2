"""One command-line grammar for every ``unlight`` command (issue 18, item 8).

The whole argparse tree of ``unlight`` is walked, so a command added later is checked too:

- every option and argument has help text (a hidden alias, ``help=SUPPRESS``, is allowed only
  when it shares its destination with a visible option: an old spelling kept working);
- every command that writes files takes ``-o`` and ``--out`` as one option (the list of
  writing commands is explicit below: a new writing command must be added to it);
- an option that takes several values accumulates them when repeated
  (``--exposure 1/125 --exposure 1/30``), so repetition never silently drops values;
- the README's command list, ``unlight --help`` and the parser tree name the same commands,
  and every option the README shows exists on its command;
- a bad option value is one line on stderr and exit status 2 (rigs.errors.UsageError).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from unlight_cli import build_parser, main

# every command that writes files: each must take -o/--out
WRITING = [
    ("demo",), ("capture", "run"), ("capture", "shoot"), ("calibrate", "hdr"),
    ("calibrate", "session"), ("calibrate", "lighting"), ("solve",), ("relight",),
    ("sim", "bracket"), ("sim", "boards"), ("sim", "gcp"),
    ("calibrate", "intrinsics"), ("calibrate", "colour"),
    ("scene", "unwrap"), ("scene", "poses"), ("scene", "import"), ("scene", "build"),
]


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The sub-parsers of ``parser`` by name (aliases dropped)."""
    out: dict[str, argparse.ArgumentParser] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            seen: set[int] = set()
            for name, sub in action.choices.items():
                if id(sub) not in seen:
                    seen.add(id(sub))
                    out[name] = sub
    return out


def _walk(parser, path=()):
    """Yield (path, parser) for every parser in the tree, the root first."""
    yield path, parser
    for name, sub in _subcommands(parser).items():
        yield from _walk(sub, path + (name,))


TREE = dict(_walk(build_parser()))
LEAVES = {p: q for p, q in TREE.items() if p and not _subcommands(q)}


def _own_actions(parser):
    """The parser's options and arguments, without --help, --version and sub-parser sets."""
    return [a for a in parser._actions
            if not isinstance(a, (argparse._HelpAction, argparse._VersionAction,
                                  argparse._SubParsersAction))]


def _ids(paths):
    return [" ".join(p) or "unlight" for p in paths]


@pytest.mark.parametrize("path", list(TREE), ids=_ids(TREE))
def test_every_option_has_help(path):
    parser = TREE[path]
    visible = {a.dest for a in _own_actions(parser) if a.help != argparse.SUPPRESS}
    missing, orphans = [], []
    for a in _own_actions(parser):
        name = "/".join(a.option_strings) or a.dest
        if a.help == argparse.SUPPRESS:
            if a.dest not in visible:   # hidden, and not an alias of anything shown
                orphans.append(name)
        elif not (a.help or "").strip():
            missing.append(name)
    assert not missing, f"unlight {' '.join(path)}: no help text for {missing}"
    assert not orphans, f"unlight {' '.join(path)}: hidden options that alias nothing: {orphans}"


def test_writing_list_is_complete():
    assert set(WRITING) <= set(LEAVES), sorted(set(WRITING) - set(LEAVES))


@pytest.mark.parametrize("path", WRITING, ids=_ids(WRITING))
def test_writing_commands_take_o_and_out(path):
    parser = LEAVES[path]
    both = [a for a in parser._actions if {"-o", "--out"} <= set(a.option_strings)]
    assert both, (f"unlight {' '.join(path)}: no option spelled both -o and --out "
                  f"(has {sorted(s for a in parser._actions for s in a.option_strings)})")
    assert both[0].help != argparse.SUPPRESS


@pytest.mark.parametrize("path", list(LEAVES), ids=_ids(LEAVES))
def test_multi_value_options_accumulate_when_repeated(path):
    single = [a.option_strings[-1] for a in _own_actions(LEAVES[path])
              if a.option_strings and a.nargs in ("+", "*", argparse.REMAINDER)
              and not isinstance(a, (argparse._ExtendAction, argparse._AppendAction))]
    assert not single, (f"unlight {' '.join(path)}: {single} take several values but repeating "
                        "the option would drop the earlier ones (use action='extend')")


def _readme_commands(repo_root: Path) -> dict[tuple[str, ...], list[str]]:
    """The README's "The command line" block: command path → the options its line shows."""
    text = (repo_root / "README.md").read_text(encoding="utf-8")
    block = re.search(r"## The command line\s+```\n(.*?)```", text, re.DOTALL)
    assert block, "README.md: no '## The command line' code block"
    commands: dict[tuple[str, ...], list[str]] = {}
    for line in block.group(1).splitlines():
        line = re.split(r"\s{2,}", line.strip())[0]   # the command, without its description
        words = line.split()
        if not words or words[0] != "unlight":
            continue
        path = []
        for w in words[1:]:
            if not re.fullmatch(r"[a-z][a-z-]*", w):
                break
            path.append(w)
        options = [m.group(0) for m in re.finditer(r"(?<![\w-])--?[a-z][a-z-]*", line)]
        commands[tuple(path)] = options
    return commands


def test_readme_lists_every_command(repo_root):
    readme = _readme_commands(repo_root)
    assert set(readme) == set(LEAVES), (
        f"README only: {sorted(set(readme) - set(LEAVES))}; "
        f"parser only: {sorted(set(LEAVES) - set(readme))}")


def test_readme_options_exist(repo_root):
    wrong = []
    for path, options in _readme_commands(repo_root).items():
        parser = LEAVES.get(path)
        if parser is None:
            continue   # reported by test_readme_lists_every_command
        known = {s for a in parser._actions for s in a.option_strings}
        wrong += [f"unlight {' '.join(path)} {o}" for o in options if o not in known]
    assert not wrong, f"README.md shows options the commands do not take: {wrong}"


def test_top_level_help_matches_readme(repo_root, capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    # the COMMAND section lists one command per line: "  name   help"
    section = out.split("COMMAND\n", 1)[1].split("\n\n", 1)[0]
    listed = {m.group(1) for m in re.finditer(r"^ {4}([a-z][a-z-]*)\s", section, re.MULTILINE)}
    assert listed == {p[0] for p in _readme_commands(repo_root)}, (listed, out)


@pytest.mark.parametrize("argv, message", [
    (["calibrate", "hdr", "a.dng", "-o", "x.exr", "--ratio-tolerance", "nan"],
     "--ratio-tolerance: expected a finite number >= 0, got nan"),
    (["calibrate", "hdr", "a.dng", "-o", "x.exr", "--ratio-tolerance", "-0.1"],
     "--ratio-tolerance: expected a finite number >= 0, got -0.1"),
    (["calibrate", "hdr", "a.dng", "-o", "x.exr", "--f-number", "-8"],
     "--f-number: expected a finite number > 0, got -8.0"),
    (["calibrate", "hdr", "a.dng", "-o", "x.exr", "--iso", "inf"],
     "--iso: expected a finite number > 0, got inf"),
    (["calibrate", "hdr", "a.dng", "-o", "x.exr", "--gain", "0"],
     "--gain: expected a finite number > 0, got 0.0"),
    (["calibrate", "hdr", "a.dng", "-o", "x.exr", "--nd", "nan"],
     "--nd nan: optical density must be a finite number"),
    (["calibrate", "hdr", "a.dng", "b.dng", "c.dng", "-o", "x.exr", "--exposure", "1/10",
      "--exposure", "1/20"], "--exposure: give one value or one per RAW (3), got 2"),
    (["calibrate", "session", "S", "--ratio-tolerance", "nan"],
     "--ratio-tolerance: expected a finite number >= 0, got nan"),
    (["calibrate", "session", "S", "--ratio-tolerance", "-1"],
     "--ratio-tolerance: expected a finite number >= 0, got -1.0"),
    (["calibrate", "lighting", "p.exr", "--rig", "r.toml", "--camera", "c.json", "-o", "D",
      "--width", "15"], "--width: expected an even number >= 16, got 15"),
    (["calibrate", "lighting", "p.exr", "--rig", "r.toml", "--camera", "c.json", "-o", "D",
      "--time", "2004-06-15T16:30:00"], "needs a UTC offset"),
    (["relight", "s.json", "--albedo", "a.exr", "--camera", "c.json", "-o", "x.exr"],
     "relight: give --env, --sun, or both"),
    (["relight", "s.json", "--albedo", "a.exr", "--env", "e.exr", "--camera", "c.json",
      "-o", "x.png"], "relight: -o must name an .exr file"),
    (["relight", "s.json", "--albedo", "a.exr", "--env", "e.exr", "--camera", "c.json",
      "-o", "x.exr", "--max-depth", "0"], "--max-depth: expected an integer >= 2 (or -1), got 0"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_bad_option_values_are_one_line_exit_2(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)   # nothing named exists: the values are checked before any file
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("unlight: error: ") and err.count("\n") == 1, err
    assert message in err, err

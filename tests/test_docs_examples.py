"""The examples of README.md and docs/*.md run as written.

* The ``python`` blocks of each file run in order, in one namespace, in a fresh working
  directory; a file whose blocks read ``../shared/maps/`` skips when it is absent.
* Every ``skylanes`` command in a ``console`` block names a subcommand that exists and
  only options that its ``--help`` lists.
* The commands of a console block preceded by ``<!-- run -->`` run, after the file's
  Python blocks and in the same directory, and exit 0.
* A block preceded by ``<!-- no-test -->`` is left alone (its commands are still checked
  against ``--help``), and so are inline commands such as ``skylanes simulate --clocks pareto``
  in the prose.
* The ``toml`` blocks are valid experiment definitions.
* Relative links of README.md (which mkdocs does not build) point at files that exist.
"""

from __future__ import annotations

import contextlib
import io
import re
import shlex
import tomllib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

from skylanes.cli import main
from skylanes.experiments import parse_config

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NO_TEST = "<!-- no-test -->"
RUN = "<!-- run -->"
FENCE = re.compile(r"^```(\w*)\s*$")
OPTION = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")


@dataclass(frozen=True)
class Block:
    """One fenced block of a Markdown file."""

    path: Path
    line: int
    lang: str
    text: str
    marker: str | None

    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def blocks(path: Path) -> list[Block]:
    """The fenced blocks of ``path``, with the marker comment just before each."""
    out: list[Block] = []
    lines = path.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start = i
        before = [ln.strip() for ln in lines[:start] if ln.strip()]
        marker = before[-1] if before and before[-1] in {NO_TEST, RUN} else None
        i += 1
        body: list[str] = []
        while i < len(lines) and lines[i].rstrip() != "```":
            body.append(lines[i])
            i += 1
        if i == len(lines):
            msg = f"{path}:{start + 1}: unclosed code fence"
            raise AssertionError(msg)
        out.append(Block(path, start + 1, m.group(1), "\n".join(body) + "\n", marker))
        i += 1
    return out


def commands(block: Block) -> list[list[str]]:
    """The ``skylanes`` command lines of a console block, as argument lists.

    When the block shows prompts (``$ ``), only prompted lines (and their continuations)
    are commands; the rest is output.
    """
    raw = block.text.splitlines()
    prompted = any(ln.startswith("$ ") for ln in raw)
    joined: list[str] = []
    carry: str | None = None
    for ln in raw:
        if carry is not None:
            line = carry + " " + ln.strip()
        elif prompted:
            if not ln.startswith("$ "):
                continue
            line = ln[2:]
        else:
            line = ln
        if line.rstrip().endswith("\\"):
            carry = line.rstrip()[:-1]
            continue
        carry = None
        joined.append(line)
    # only skylanes lines: curl & co. have quotes that span lines
    return [shlex.split(ln, comments=True)[1:] for ln in joined if ln.split()[:1] == ["skylanes"]]


@cache
def help_text(*path: str) -> str:
    """``skylanes PATH --help``, as printed."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as exit_info:
        main([*path, "--help"])
    assert exit_info.value.code == 0, f"skylanes {' '.join(path)} --help failed"
    return buf.getvalue()


def subcommands(*path: str) -> set[str]:
    """The subcommands that ``skylanes PATH --help`` lists (argparse's indented rows)."""
    return set(re.findall(r"^ {4}([a-z][a-z0-9-]*)(?:\s|$)", help_text(*path), re.M))


def check_command(argv: list[str], where: str, *, whole: bool = True) -> None:
    """Fail unless ``skylanes ARGV``'s subcommands and options exist.

    ``whole``: the command must be complete (prose may name a group, ``skylanes operators``).
    """
    path: list[str] = []
    words = list(argv)
    while words and not words[0].startswith("-") and words[0] in subcommands(*path):
        path.append(words.pop(0))
    assert path, f"{where}: `skylanes {' '.join(argv)}`: no such command"
    assert not whole or not subcommands(*path), (
        f"{where}: `skylanes {' '.join(argv)}`: `{' '.join(path)}` needs one of "
        f"{sorted(subcommands(*path))}"
    )
    known = set(OPTION.findall(help_text(*path)))
    for word in words:
        for option in OPTION.findall(word.split("=", 1)[0]):
            assert option in known, (
                f"{where}: `skylanes {' '.join(argv)}`: {option} is not an option of "
                f"`skylanes {' '.join(path)}`"
            )


def _ids(paths: list[Path]) -> list[str]:
    return [str(p.relative_to(ROOT)) for p in paths]


def _runnable(block: Block) -> bool:
    return block.marker != NO_TEST and (
        block.lang == "python" or (block.lang == "console" and block.marker == RUN)
    )


EXAMPLE_FILES = [p for p in DOC_FILES if any(_runnable(b) for b in blocks(p))]
INLINE = re.compile(r"`(skylanes [^`]+)`")


def test_the_docs_have_examples_of_each_kind() -> None:
    # the tests below would pass vacuously if the fences were not found
    assert {p.name for p in EXAMPLE_FILES} >= {"README.md", "planning.md", "delivery.md"}
    every = [b for p in DOC_FILES for b in blocks(p)]
    assert sum(b.lang == "python" and b.marker != NO_TEST for b in every) >= 5
    assert sum(b.lang == "console" and b.marker == RUN for b in every) >= 2
    assert any(commands(b) for b in every if b.lang == "console")


@pytest.mark.parametrize("path", DOC_FILES, ids=_ids(DOC_FILES))
def test_console_commands_exist(path: Path) -> None:
    for block in blocks(path):
        if block.lang == "console":
            for argv in commands(block):
                check_command(argv, block.where())


@pytest.mark.parametrize("path", DOC_FILES, ids=_ids(DOC_FILES))
def test_inline_commands_exist(path: Path) -> None:
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        for span in INLINE.findall(line):
            argv = shlex.split(span)[1:]
            if argv and re.fullmatch(r"[a-z][a-z-]*", argv[0]):  # not `skylanes COMMAND`
                check_command(argv, f"{path.relative_to(ROOT)}:{n}", whole=False)


@pytest.mark.parametrize("path", EXAMPLE_FILES, ids=_ids(EXAMPLE_FILES))
def test_examples_run(
    path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    todo = [b for b in blocks(path) if _runnable(b)]
    python = [b for b in todo if b.lang == "python"]
    run = [b for b in todo if b.lang == "console"]
    if any("../shared/" in b.text for b in python + run) and not (SHARED / "maps").is_dir():
        pytest.skip(f"{path.name}'s examples read ../shared/maps/, not found at {SHARED}")
    # a working directory whose ../shared is the shared data, as from the repository root
    work = tmp_path / "work"
    work.mkdir()
    if SHARED.is_dir():
        (tmp_path / "shared").symlink_to(SHARED, target_is_directory=True)
    monkeypatch.chdir(work)
    namespace: dict[str, object] = {"__name__": "__docs__"}
    for block in python:
        code = compile(block.text, block.where(), "exec")
        exec(code, namespace)  # the docs' own examples
    for block in run:
        for argv in commands(block):
            code = main(argv)
            out = capsys.readouterr()
            assert code == 0, f"{block.where()}: `skylanes {' '.join(argv)}` -> {code}: {out.err}"


def test_readme_links_point_at_files() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    local = [link for link in links if "://" not in link]
    assert local, "README.md links to no doc"
    missing = [link for link in local if not (ROOT / link).exists()]
    assert not missing, f"README.md links to missing files: {missing}"


def test_the_parser_of_this_test_finds_what_it_checks(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text(
        "text\n\n<!-- no-test -->\n```python\nraise SystemExit\n```\n\n"
        "```console\n$ skylanes graph-stats grid:2x2:10 --json   # a comment\n"
        '{"unit_edges": 16}\n$ skylanes simulate MAP --rate 1 \\\n    --out DIR\n```\n',
        encoding="utf-8",
    )
    found = blocks(doc)
    assert [(b.lang, b.marker) for b in found] == [("python", NO_TEST), ("console", None)]
    assert commands(found[1]) == [
        ["graph-stats", "grid:2x2:10", "--json"],
        ["simulate", "MAP", "--rate", "1", "--out", "DIR"],
    ]
    check_command(["operators", "add", "acme", "--admin"], "here")
    with pytest.raises(AssertionError, match="--no-such-flag is not an option"):
        check_command(["graph-stats", "helsinki", "--no-such-flag"], "here")
    with pytest.raises(AssertionError, match="no such command"):
        check_command(["graph-statz", "helsinki"], "here")
    with pytest.raises(AssertionError, match="needs one of"):
        check_command(["operators"], "here")


def test_toml_examples_are_valid_definitions() -> None:
    found = [b for p in DOC_FILES for b in blocks(p) if b.lang == "toml"]
    assert found, "the docs show no experiment definition"
    for block in found:
        raw = tomllib.loads(block.text)
        for quick in (False, True):
            config = parse_config(raw, quick=quick, source=block.where())
            assert config.name == raw["name"]

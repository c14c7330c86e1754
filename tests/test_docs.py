"""The README and docs/ stay true to the code: every ``probeflow-eval`` command line in their code blocks names
a real command and only flags it has, and every relative link points at a file of the checkout."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer

from probeflow_eval.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def _command_lines(text: str) -> list[str]:
    """``probeflow-eval ...`` lines of the bash blocks, continuations joined, comments dropped."""
    lines = []
    for lang, block in FENCE.findall(text):
        if lang not in ("bash", "sh", ""):
            continue
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.split("  #")[0].strip()
            if re.match(r"^(\S*/)?probeflow-eval\s", line):
                lines.append(line)
    return lines


def _documented() -> list[tuple[str, str]]:
    return [(doc.relative_to(ROOT).as_posix(), line) for doc in DOCS for line in _command_lines(doc.read_text())]


def _is_group(command: object) -> bool:
    return hasattr(command, "commands")  # typer vendors its own click: no isinstance against click.Group


def _resolve(words: list[str]) -> tuple[object, list[str]]:
    """The (click) command a command line names, and the words after it."""
    command = typer.main.get_command(app)
    rest = list(words)
    while _is_group(command) and rest and rest[0] in command.commands:
        command = command.commands[rest.pop(0)]
    return command, rest


def test_the_docs_hold_command_lines():
    assert len(_documented()) >= 20  # the check below must have something to check


@pytest.mark.parametrize(("doc", "line"), _documented(), ids=lambda v: v[:60])
def test_every_documented_command_line_names_a_real_command_and_its_flags(doc, line):
    words = shlex.split(line.replace("...", ""))[1:]
    command, rest = _resolve(words)
    assert not _is_group(command), f"{doc}: `{line}` names no command of {command.name}"
    flags = {opt for p in command.params for opt in (*p.opts, *p.secondary_opts)}
    unknown = [w.split("=")[0] for w in rest if w.startswith("--") and w.split("=")[0] not in flags]
    assert not unknown, f"{doc}: `{line}`: {command.name} has no {', '.join(unknown)}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_points_at_a_file(doc):
    missing = [
        target for target in LINK.findall(doc.read_text()) if "://" not in target and not (doc.parent / target).exists()
    ]
    assert not missing, f"{doc.relative_to(ROOT)} links to missing {missing}"


def test_the_readme_is_a_front_door():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 180
    assert readme.split("\n```bash\n", 1)[1].startswith("make run ")  # the two set-up commands come first
    for doc in DOCS[1:]:
        assert f"(docs/{doc.name})" in readme, f"the README does not link docs/{doc.name}"

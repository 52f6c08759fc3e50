"""The README works as written: its commands exist with the options it gives, its paths exist.

Cheap checks only: every `companion ...` command in a fenced shell block is parsed by the real
command-line parser (no command is run), every `companion SUBCOMMAND` named in the text exists and
answers --help, and every repository path the README names is there.
"""

import contextlib
import io
import pathlib
import re
import shlex

import pytest

from companion import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
TOP_LEVEL = {p.name for p in ROOT.iterdir()} - {".git", ".venv"}


def shell_commands(text: str) -> list[str]:
    """The commands of the fenced bash/sh blocks: continuation lines joined, comments dropped,
    `a && b`, `a; b` and `a | b` split."""
    commands = []
    for lang, body in FENCE.findall(text):
        if lang not in ("bash", "sh", "shell", "console"):
            continue
        for line in body.replace("\\\n", " ").splitlines():
            line = re.sub(r"\$\([^)]*\)", "X", line)  # $(date +%F) -> one word
            line = re.sub(r"(^|\s)#.*$", "", line).strip()
            commands += [c.strip() for c in re.split(r"&&|;|\|", line) if c.strip()]
    return commands


def companion_argv(command: str) -> list[str] | None:
    """The arguments of a command that runs `companion` (any path to it, or `python -m companion`,
    after any VAR=value assignments), else None."""
    words = shlex.split(command)
    while words and re.fullmatch(r"[A-Za-z_]\w*=\S*", words[0]):
        words = words[1:]
    if words and pathlib.PurePath(words[0]).name == "companion":
        return words[1:]
    if words and pathlib.PurePath(words[0]).name.startswith("python") and words[1:3] == ["-m", "companion"]:
        return words[3:]
    return None


COMMANDS = [argv for c in shell_commands(README) if (argv := companion_argv(c)) is not None]
INLINE = sorted(set(re.findall(r"`companion ([a-z][\w-]*)[^`]*`", README)))


def parse(argv: list[str]) -> int:
    """Exit status of the real parser on argv (0 when it parses); nothing is run."""
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            cli.build_parser(cli._command_in(argv)).parse_args(argv)
    except SystemExit as exc:
        return 0 if exc.code in (0, None) else int(exc.code or 1)
    return 0


def test_the_readme_has_commands_to_check():
    assert len(COMMANDS) >= 10 and "demo" in {argv[0] for argv in COMMANDS}
    assert {"config", "service"} <= set(INLINE)


@pytest.mark.parametrize("argv", COMMANDS, ids=[" ".join(a)[:60] for a in COMMANDS])
def test_every_companion_command_parses_as_written(argv):
    assert argv and argv[0] in cli.COMMANDS, f"`companion {' '.join(argv)}`: no such subcommand"
    assert parse(argv) == 0, f"`companion {' '.join(argv)}` does not parse"


@pytest.mark.parametrize("name", INLINE)
def test_every_subcommand_named_in_the_text_exists(name):
    assert name in cli.COMMANDS, f"`companion {name}` is not a subcommand"
    assert parse([name, "--help"]) == 0


def repo_paths(text: str) -> set[str]:
    """Repository paths in inline code, code blocks and relative links (not ../, /, URLs)."""
    words = re.findall(r"`([^`\n]+)`", text) + re.findall(r"\]\(([^)#\s]+)", text)
    words += [w for _, body in FENCE.findall(text) for w in body.split()]
    paths = set()
    for chunk in words:
        for word in re.split(r"[\s,=]+", chunk):
            word = word.strip("`'\"();:")
            if ("/" in word or "." in word) and word.split("/")[0] in TOP_LEVEL and not word.startswith(("../", "/")):
                paths.add(word)
    return paths


def test_every_repository_path_the_readme_names_exists():
    paths = repo_paths(README)
    assert {"config.yaml", "docs/method.md", "systemd/coastal-companion.service"} <= paths
    missing = [p for p in sorted(paths) if not (list(ROOT.glob(p)) if "*" in p else (ROOT / p).exists())]
    assert not missing, f"the README names paths that do not exist: {missing}"


def test_the_readme_is_a_product_page():
    lines = README.splitlines()
    assert len(lines) <= 250
    assert [n for n, line in enumerate(lines, 1) if len(line) > 100] == []
    assert not re.search(r"(this|previous|latest) round", README, re.I)

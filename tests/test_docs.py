"""Every code snippet of the README and docs/ runs or parses as written, so the documentation
cannot drift from the code.

* Python blocks run, each document's blocks in order in one namespace (a later block may use
  an earlier one's names), on a smaller budget where ``SHRINK`` says so. The README's
  quickstart and agent swap are checked in more detail by ``tests/test_readme.py``.
* Shell blocks and inline code: every ``python recipes/X.py ...`` command is parsed by that recipe's own
  command line (``make_parser``: torch-free, so this is cheap) and must be accepted; for a
  script without ``make_parser`` (benchmarks, compare, merge, report, sweep) the script must
  exist and every ``--option`` given must be one it defines; options after ``--`` (a sweep's)
  are parsed by the recipe the command names.
"""

from __future__ import annotations

import importlib
import re
import shlex
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RECIPES = ROOT / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))

DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
PYTHON = re.compile(r"^(?:\S*/)?python3?$")
# the README's two Python blocks are tested in detail (and shrunk) by tests/test_readme.py
TESTED_ELSEWHERE = ("README.md", 0), ("README.md", 1)
# per document: text replaced in its Python blocks so that they run in seconds
SHRINK: dict[str, dict[str, str]] = {}


def blocks(path: Path, languages: tuple[str, ...]) -> list[str]:
    """The code blocks of a markdown file in the given languages."""
    return [code for lang, code in BLOCK.findall(path.read_text()) if lang in languages]


def shell_commands(code: str) -> list[list[str]]:
    """The commands of a shell block: continuation lines joined, comments dropped, split at
    ``;``, ``&&``, ``||``, ``&`` and ``|``, each as its words."""
    commands = []
    for line in code.replace("\\\n", " ").splitlines():
        words = shlex.split(line, comments=True)
        current: list[str] = []
        for word in [*words, ";"]:
            if word in (";", "&&", "||", "&", "|") or word.endswith(";"):
                if word.endswith(";") and word != ";":
                    current.append(word[:-1])
                if current:
                    commands.append(current)
                current = []
            else:
                current.append(word)
    return commands


INLINE = re.compile(r"(?<!`)`((?:\S*/)?python3? (?:recipes|benchmarks)/[^`]+)`(?!`)")


def script_commands() -> list[tuple[str, list[str]]]:
    """Every ``python <script>.py ARGS`` of the documents' shell blocks and inline code spans
    (e.g. a results table's command column), as (where, words)."""
    found = []
    for path in DOCUMENTS:
        inline = "\n".join(span.replace("\n", " ") for span in INLINE.findall(BLOCK.sub("", path.read_text())))
        for code in [*blocks(path, ("bash", "sh", "shell", "console")), inline]:
            for words in shell_commands(code):
                for i, word in enumerate(words[:-1]):
                    if PYTHON.match(word) and words[i + 1].endswith(".py"):
                        found.append((f"{path.name}: {' '.join(words)}", words[i + 1:]))
                        break
    return found


COMMANDS = script_commands()


def test_the_documents_have_commands_to_check():
    assert len(COMMANDS) >= 10, [where for where, _ in COMMANDS]


@pytest.mark.parametrize("where,words", COMMANDS, ids=[where[:90] for where, _ in COMMANDS])
def test_documented_command_is_accepted(where, words):
    script, args = ROOT / words[0], words[1:]
    assert script.is_file(), f"{where}: no such script"
    module = importlib.import_module(script.stem) if script.parent == RECIPES else None
    if module is not None and hasattr(module, "make_parser"):
        if "--resume" in args:  # the folder exists only after a run
            args = args[:args.index("--resume")]
        try:
            module.make_parser().parse_args(args)
        except SystemExit as exit_:
            pytest.fail(f"{where}: the recipe's command line refuses it (exit {exit_.code})")
        return
    if "--" in args:  # a driver's (sweep.py's) options, then those of the recipe it names
        args, passed = args[:args.index("--")], args[args.index("--") + 1:]
        named = [a for a in args if not a.startswith("-") and (RECIPES / f"{a}.py").is_file()]
        assert named, f"{where}: options after -- but no recipe named"
        test_documented_command_is_accepted(where, [f"recipes/{named[0]}.py", *passed])
    source = script.read_text()
    for arg in args:
        option = arg.split("=", 1)[0]
        if option.startswith("--") and f'"{option}"' not in source:
            pytest.fail(f"{where}: {script.name} has no option {option}")


PYTHON_BLOCKS = [(path, i, code) for path in DOCUMENTS for i, code in enumerate(blocks(path, ("python",)))]


@pytest.mark.parametrize("path", sorted({p for p, _, _ in PYTHON_BLOCKS}), ids=lambda p: p.name)
def test_python_blocks_run_in_order(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # snippets write under runs/
    namespace: dict = {}
    for doc, i, code in PYTHON_BLOCKS:
        if doc != path:
            continue
        if (doc.name, i) in TESTED_ELSEWHERE:
            continue
        for old, new in SHRINK.get(doc.name, {}).items():
            code = code.replace(old, new)
        exec(compile(code, f"{doc.name} python block {i}", "exec"), namespace)

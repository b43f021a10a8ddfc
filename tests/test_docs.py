"""The documentation: every relative link resolves, and README stays a first read.

README.md and docs/*.md are parsed with markdown-it-py (CommonMark plus GitHub's tables),
so links inside code spans and code blocks are not links, as on GitHub. A link's
``#anchor`` must name a heading of the target page under GitHub's heading-slug rules
(those of github-slugger, which GitHub's renderer follows): the heading's plain text in
lower case, every character dropped that is not a letter, a combining mark, a decimal
or letter number, connector punctuation (``_``), a space or a hyphen; then each space
becomes a hyphen; a slug seen before on the page gets ``-1``, ``-2``, ... appended.
"""

from __future__ import annotations

import functools
import re
import unicodedata
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest
from markdown_it import MarkdownIt
from markdown_it.token import Token

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
DOCS_INDEX = DOCS / "README.md"
PAGES = [README, *sorted(DOCS.glob("*.md"))]
README_MAX_LINES = 300

_MD = MarkdownIt("commonmark").enable("table")

# Unicode categories github-slugger keeps: letters, Mn/Mc marks, Nd/Nl numbers, Pc.
_SLUG_KEEP_CATEGORIES = frozenset({"Lu", "Ll", "Lt", "Lm", "Lo", "Mn", "Mc", "Nd", "Nl", "Pc"})


def github_slug(text: str) -> str:
    """The anchor GitHub gives a heading whose plain text is ``text`` (before dedup)."""
    kept = "".join(
        c for c in text.lower() if c in " -" or unicodedata.category(c) in _SLUG_KEEP_CATEGORIES
    )
    return kept.replace(" ", "-")


@functools.cache
def _tokens(page: Path) -> tuple[Token, ...]:
    return tuple(_MD.parse(page.read_text(encoding="utf-8")))


def _plain_text(inline: Token) -> str:
    """The text of an inline token as GitHub renders it, without markup."""
    return "".join(c.content for c in inline.children or () if c.type in ("text", "code_inline"))


def _heading_texts(page: Path) -> Iterator[str]:
    tokens = _tokens(page)
    for i, token in enumerate(tokens):
        if token.type == "heading_open":
            yield _plain_text(tokens[i + 1])


@functools.cache
def heading_slugs(page: Path) -> frozenset[str]:
    """Every heading anchor of ``page``, with GitHub's ``-1``, ``-2`` for repeats."""
    slugs: set[str] = set()
    for text in _heading_texts(page):
        base = slug = github_slug(text)
        n = 0
        while slug in slugs:
            n += 1
            slug = f"{base}-{n}"
        slugs.add(slug)
    return frozenset(slugs)


def links(page: Path) -> Iterator[tuple[int, str]]:
    """(line number, target) of every link and image of ``page``."""
    for block in _tokens(page):
        line = block.map[0] + 1 if block.map else 0
        for child in block.children or ():
            if child.type == "link_open":
                yield line, str(child.attrs["href"])
            elif child.type == "image":
                yield line, str(child.attrs["src"])


def broken_links(page: Path, root: Path) -> list[str]:
    """One line per relative link of ``page`` that does not resolve inside ``root``.

    A link resolves when its file or directory exists (relative to the page, inside
    ``root``) and its anchor, if any, is a heading of that markdown page. Links with a
    scheme (``https:``, ``mailto:``) are not checked.
    """
    problems = []
    for line, target in links(page):
        parts = urlsplit(target)
        if parts.scheme or parts.netloc:
            continue
        where = f"{page.relative_to(root)}:{line}: {target}"
        path = page if not parts.path else (page.parent / unquote(parts.path)).resolve()
        if not path.is_relative_to(root.resolve()):
            problems.append(f"{where}: points outside the repository")
        elif not path.exists():
            problems.append(f"{where}: no such file")
        elif parts.fragment:
            if path.suffix != ".md":
                problems.append(f"{where}: anchor into a file that is not markdown")
            elif unquote(parts.fragment) not in heading_slugs(path):
                problems.append(f"{where}: no heading with that anchor in {path.name}")
    return problems


def _fenced_lines(page: Path) -> list[str]:
    return [
        line.strip()
        for token in _tokens(page)
        if token.type == "fence"
        for line in token.content.splitlines()
    ]


def _ci_commands() -> list[str]:
    """The lines of .ci/run that are commands (stripped, no comments, no blank lines)."""
    lines = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    return [s for s in map(str.strip, lines) if s and not s.startswith("#")]


def _ci_test_command() -> str:
    """The command of .ci/run that installs the test extra and runs the whole suite."""
    commands = [c for c in _ci_commands() if "pytest" in c and "&&" in c]
    assert len(commands) == 1, f".ci/run should run README's test command once: {commands}"
    return commands[0]


# -- the checker itself --------------------------------------------------------------


@pytest.mark.parametrize(
    ("heading", "slug"),
    [
        ("Preflight: `hil doctor`", "preflight-hil-doctor"),
        ("`[[encoders]]`: one per card axis in use", "encoders-one-per-card-axis-in-use"),
        ("Why 50× is not reached", "why-50-is-not-reached"),
        ("η sweep (not in the paper)", "η-sweep-not-in-the-paper"),
        ("Fig. 3(a): single pendulum, LQR vs PIDNNC", "fig-3a-single-pendulum-lqr-vs-pidnnc"),
        ("`--controller lqr|pidnnc` and_more", "--controller-lqrpidnnc-and_more"),
        ("8 Bus load at 200 Hz", "8-bus-load-at-200-hz"),
    ],
)
def test_github_slug(heading: str, slug: str) -> None:
    heading_open, inline, _ = _MD.parse(f"# {heading}\n")
    assert heading_open.type == "heading_open"
    assert github_slug(_plain_text(inline)) == slug


def test_broken_links_are_found(tmp_path: Path) -> None:
    (tmp_path / "other.md").write_text("# Other page\n\n## Same\n\n## Same\n", encoding="utf-8")
    (tmp_path / "dir").mkdir()
    page = tmp_path / "page.md"
    page.write_text(
        "# Top\n\n"
        "[ok](other.md) [ok](other.md#other-page) [ok](other.md#same-1) [ok](#top) [ok](dir/)\n"
        "[web](https://example.com/missing) `[code](missing.md)`\n\n"
        "```\n[fenced](missing.md)\n```\n\n"
        "| a | b |\n| --- | --- |\n| [bad](gone.md) | ![img](gone.png) |\n\n"
        "[bad](other.md#same-2) [bad](#nowhere) [bad](../outside.md) [bad](dir/#x)\n",
        encoding="utf-8",
    )
    problems = broken_links(page, tmp_path)
    assert [p.split(": ", 1)[1] for p in problems] == [
        "gone.md: no such file",
        "gone.png: no such file",
        "other.md#same-2: no heading with that anchor in other.md",
        "#nowhere: no heading with that anchor in page.md",
        "../outside.md: points outside the repository",
        "dir/#x: anchor into a file that is not markdown",
    ]


# -- the documentation ---------------------------------------------------------------


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page: Path) -> None:
    assert broken_links(page, ROOT) == []


def test_readme_is_a_first_read() -> None:
    n_lines = len(README.read_text(encoding="utf-8").splitlines())
    assert n_lines <= README_MAX_LINES, (
        f"README.md has {n_lines} lines (at most {README_MAX_LINES}): move detail to docs/"
    )


def test_readme_shows_the_test_command_ci_runs() -> None:
    assert _ci_test_command() in _fenced_lines(README)


def test_ci_runs_each_pass_in_a_virtual_environment_it_makes() -> None:
    """Issue #20: README's command in a fresh venv at the newest versions, then a cheap pass
    in another fresh venv at the lower bounds; both check the reproduction's pages."""
    commands = _ci_commands()
    text = "\n".join(commands)
    body = text.split("fresh_env() {", 1)[1].split("}", 1)[0]
    assert 'python -m venv "$ENVS/$1"' in body and 'source "$ENVS/$1/bin/activate"' in body
    assert 'ENVS="$(mktemp -d' in text  # a new directory on every run, never reused
    newest = commands.index("fresh_env newest")
    lowest = commands.index("fresh_env lowest")
    readme = commands.index(_ci_test_command())
    assert newest < readme < lowest
    assert _ci_test_command() == 'python -m pip install -e ".[test]" && python -m pytest'
    low_install = next(c for c in commands[lowest:] if "pip install" in c)
    assert "-c .ci/constraints-lowest.txt" in low_install and '-e ".[test]"' in low_install
    for start, end in ((newest, lowest), (lowest, len(commands))):
        section = commands[start:end]
        assert any(c.startswith("hil experiment paper --check docs") for c in section)
    low_tests = " ".join(commands[lowest:])
    for path in ("tests/hil/run/test_reference_run.py", "tests/hil/control"):
        assert path in low_tests
    # the linters and the firmware's steps are still there
    for step in ("tools/cross_compile.sh", "npm ci --prefix tests/js", "ruff check .", "mypy"):
        assert any(c.startswith(step) for c in commands), step


def test_the_lowest_constraints_pin_every_lower_bound_of_pyproject() -> None:
    """.ci/constraints-lowest.txt is exactly the lower bounds of pyproject.toml's
    dependencies and test extra, each pinned with ``==``."""
    import tomllib

    from packaging.requirements import Requirement
    from packaging.version import Version

    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    bounds: dict[str, Version] = {}
    for spec in [*project["dependencies"], *project["optional-dependencies"]["test"]]:
        req = Requirement(spec)
        (lower,) = [Version(s.version) for s in req.specifier if s.operator == ">="]
        bounds[req.name.lower()] = lower
        if "distributed" in req.extras:  # dask[distributed]: distributed has the same bound
            bounds["distributed"] = lower
    pins: dict[str, Version] = {}
    for line in (ROOT / ".ci" / "constraints-lowest.txt").read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            pins[name.lower()] = Version(version)
    assert pins == bounds


def test_readme_quickstart_installs_and_runs_the_simulated_rig() -> None:
    quickstarts = [
        parts
        for parts in (line.split(" && ") for line in _fenced_lines(README))
        if len(parts) == 2 and parts[1] == "hil run --backend vcan"
    ]
    assert quickstarts, "README shows no `... && hil run --backend vcan` command"
    assert all(parts[0].startswith("python -m pip install -e .") for parts in quickstarts)


def test_every_docs_page_is_in_the_index() -> None:
    linked = {
        (DOCS_INDEX.parent / unquote(urlsplit(target).path)).resolve()
        for _, target in links(DOCS_INDEX)
        if not urlsplit(target).scheme
    }
    pages = {page.resolve() for page in DOCS.glob("*.md")} - {DOCS_INDEX.resolve()}
    assert sorted(p.name for p in pages - linked) == []


def test_readme_exit_code_table_is_the_cli_s() -> None:
    """Every code of :class:`hil.errors.ExitCode` is in README's table, and no other."""
    from hil.errors import ExitCode

    text = README.read_text(encoding="utf-8")
    section = text.split("## Exit codes", 1)[1].split("\n## ", 1)[0]
    codes = {int(m) for m in re.findall(r"^\| (\d+) \|", section, flags=re.MULTILINE)}
    assert codes == {int(c) for c in ExitCode}

"""The repository speaks of itself only.

- Every markdown link and image in a tracked ``*.md`` file resolves to a tracked file (or
  folder) inside the repository, and every ``#anchor`` to a heading of its target; web links
  fail, since a reader with only the repository could not follow them.
- No tracked text file points at material outside the repository (a sibling ``shared`` folder,
  a ``.briefs`` folder, ``spec/algorithm.md`` or ``spec/tasks.md``): the method and the tasks
  are described in ``docs/``.
- No tracked text file talks about how it was developed rather than about the product (the
  patterns are in WORDS below). (TensorBoard's ``SessionLog`` and ``session_log`` are identifiers and do not
  count; a profiler's time on the accelerator must be written in other words than "device
  time".)

Files come from ``git ls-files``; a file with a NUL byte or that is not UTF-8 is binary and
skipped. This module itself is the only file exempt from the text rules (it has to name what
it forbids). Pure Python: no JAX, well under a second.
"""

from __future__ import annotations

import functools
import pathlib
import re
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
THIS_FILE = pathlib.Path(__file__).resolve().relative_to(ROOT).as_posix()

# Paths that point outside the repository (case-sensitive: they are paths).
OUTSIDE_REFERENCES = re.compile(r"\.\./shared|shared/spec/|/work/shared|\.briefs"
                                r"|spec/algorithm\.md|spec/tasks\.md")

# How the project was developed, not what it is (case-insensitive).
DEVELOPMENT_WORDS = {
    # "session", "sessions", "GPU session"; not the identifiers SessionLog / session_log
    "session": r"\bsessions?\b",
    # the word itself and its compounds and record keys; not words that merely contain it
    "lent machine": r"\blent(?![a-z])",
    # the word followed by a unit of time or a budget; not its plural or "device busy"
    "device time": r"\bdevice[ _-]?(?:time|minutes?|hours?|seconds?|budget)s?\b",
    # the lending tool's own words
    "lending tool": r"\bbudget_left|\bcan_start_another\b",
    # the word followed by a number, with or without "#" or "-"
    "issue number": r"\bissues?[ -]?#?\d+",
    # "(#7)" and "PR #3", "fixes #12"; not hex colours such as "#333333"
    "issue reference": r"\(#\d+\)|\b(?:prs?|pull|fix(?:es|ed)?|close[sd]?|see|ticket)\s+#\d+",
}
DEVELOPMENT_PATTERN = re.compile("|".join(f"(?P<w{i}>{p})" for i, p in
                                          enumerate(DEVELOPMENT_WORDS.values())), re.IGNORECASE)

FENCE = re.compile(r"^ {0,3}(```|~~~).*?^ {0,3}\1[^\n]*$", re.MULTILINE | re.DOTALL)
CODE_SPAN = re.compile(r"(`+)(?!`).*?(?<!`)\1(?!`)", re.DOTALL)
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+[\"'(][^)]*)?\)")
REFERENCE_DEFINITION = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s|$)", re.MULTILINE)
AUTOLINK = re.compile(r"<((?:https?|ftp|mailto):[^>\s]+)>", re.IGNORECASE)
HEADING = re.compile(r"^ {0,3}#{1,6}\s+(.*?)\s*#*\s*$", re.MULTILINE)


# --------------------------------------------------------------------------------------------
# Reading the repository
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def tracked_files() -> tuple[str, ...]:
    try:
        listing = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                                 check=True).stdout
    except (OSError, subprocess.CalledProcessError) as error:
        pytest.skip(f"needs a git checkout to list the tracked files ({error})")
    return tuple(sorted(path for path in listing.decode().split("\0") if path))


@functools.lru_cache(maxsize=None)
def read_text(path: str) -> str | None:
    """The file's text, or None for a binary file (or one deleted but not yet staged)."""
    try:
        data = (ROOT / path).read_bytes()
    except OSError:
        return None
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def text_files() -> list[tuple[str, str]]:
    """(path, text) of every tracked text file but this one."""
    return [(path, text) for path in tracked_files() if path != THIS_FILE
            and (text := read_text(path)) is not None]


def tracked_folders() -> set[str]:
    folders = set()
    for path in tracked_files():
        parts = path.split("/")[:-1]
        folders.update("/".join(parts[:i]) for i in range(1, len(parts) + 1))
    return folders


# --------------------------------------------------------------------------------------------
# Markdown
# --------------------------------------------------------------------------------------------


def blank_code(markdown: str) -> str:
    """``markdown`` with fenced blocks and code spans blanked (their text is not a link), line
    breaks kept so that line numbers stay right."""
    def blank(match):
        return re.sub(r"[^\n]", " ", match.group(0))
    return CODE_SPAN.sub(blank, FENCE.sub(blank, markdown))


def link_targets(markdown: str) -> list[tuple[int, str]]:
    """(line number, target) of every inline link or image, reference definition and
    autolink outside code."""
    text = blank_code(markdown)
    found = []
    for pattern in (INLINE_LINK, REFERENCE_DEFINITION, AUTOLINK):
        for match in pattern.finditer(text):
            found.append((text.count("\n", 0, match.start()) + 1, match.group(1)))
    return sorted(found)


def heading_anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, markup and punctuation dropped (letters,
    digits, "_", "-" and spaces stay), spaces become hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)   # a link keeps its text
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    """Every heading anchor of a markdown text, with GitHub's -1, -2 … for repeats."""
    seen: dict[str, int] = {}
    result = set()
    for match in HEADING.finditer(blank_code(markdown)):
        # Found in the blanked text, read from the original: code spans count in anchors.
        line = markdown[match.start():match.end()]
        anchor = heading_anchor(HEADING.match(line).group(1))
        count = seen.get(anchor, 0)
        seen[anchor] = count + 1
        result.add(anchor if count == 0 else f"{anchor}-{count}")
    return result


def link_problem(source: str, target: str) -> str | None:
    """Why ``target``, linked from the tracked markdown file ``source``, does not resolve to
    something inside the repository (None if it does)."""
    if re.match(r"[a-z][a-z0-9+.-]*:", target, re.IGNORECASE) or target.startswith("//"):
        return "links outside the repository"
    path, _, anchor = target.partition("#")
    if not path:
        resolved = source
    else:
        if path.startswith("/"):
            return "absolute path; use a path relative to the file"
        full = (ROOT / source).parent / path
        try:
            resolved = full.resolve().relative_to(ROOT).as_posix()
        except ValueError:
            return "points outside the repository"
        if resolved not in tracked_files() and resolved not in tracked_folders():
            return f"{resolved} is not a tracked file or folder"
    if anchor and resolved.endswith(".md"):
        text = read_text(resolved) or ""
        if anchor not in anchors(text):
            return f"{resolved} has no heading with anchor #{anchor}"
    return None


# --------------------------------------------------------------------------------------------
# Rules, as functions of a file's text (tested on their own below)
# --------------------------------------------------------------------------------------------


def outside_references(text: str) -> list[tuple[int, str]]:
    return [(number, line.strip()) for number, line in enumerate(text.splitlines(), 1)
            if OUTSIDE_REFERENCES.search(line)]


def development_words(text: str) -> list[tuple[int, str, str]]:
    """(line number, rule, matched text) of every mention of how the project was developed."""
    names = list(DEVELOPMENT_WORDS)
    hits = []
    for number, line in enumerate(text.splitlines(), 1):
        for match in DEVELOPMENT_PATTERN.finditer(line):
            rule = names[int(match.lastgroup[1:])]
            hits.append((number, rule, match.group(0)))
    return hits


def _report(hits: list[str]) -> str:
    return f"{len(hits)} problem(s):\n" + "\n".join(hits)


# --------------------------------------------------------------------------------------------
# The repository's files
# --------------------------------------------------------------------------------------------


def test_markdown_links_resolve_inside_the_repository():
    hits = []
    markdown = [path for path in tracked_files() if path.endswith(".md")]
    assert "README.md" in markdown and "docs/algorithm.md" in markdown
    for path in markdown:
        for number, target in link_targets(read_text(path) or ""):
            problem = link_problem(path, target)
            if problem:
                hits.append(f"{path}:{number}: ({target}) {problem}")
    assert not hits, _report(hits)


def test_no_file_points_outside_the_repository():
    hits = [f"{path}:{number}: {line}" for path, text in text_files()
            for number, line in outside_references(text)]
    assert not hits, _report(hits)


def test_no_file_talks_about_how_the_project_was_developed():
    hits = [f"{path}:{number}: [{rule}] {found!r}" for path, text in text_files()
            for number, rule, found in development_words(text)]
    assert not hits, _report(hits)


# --------------------------------------------------------------------------------------------
# The rules themselves, on known text
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("line", [
    "the third session ran out", "Sessions in a row", "one GPU session", "a lent machine",
    "each lent-machine call", '"lent_call": "short"', "device time left", "90 s of device time",
    "30 device minutes", "shared its device budget", "issue 7", "issue #12", "the issue-4 runs",
    "issues 5 and 4", "fixed (#7)", "see #12", "PR #3", "budget_left_s was 225",
])
def test_development_words_are_caught(line):
    assert development_words(line), line


@pytest.mark.parametrize("line", [
    "e.HasField('session_log')", "event_pb2.SessionLog.START", "a silent failure",
    "--devices=4 shards the seeds", "device busy vs wall time", "jax.devices()[0].device_kind",
    "this issues a warning", "an issue with the solver", "colour #333333", "# 3 updates",
    "the time on the accelerator", "excellent", "relentless",
])
def test_legitimate_words_pass(line):
    assert not development_words(line), development_words(line)


def test_outside_references_are_caught():
    for line in ("see ../shared/spec/tasks.md", "contract: .briefs/agent_api.md",
                 "from spec/algorithm.md §4", "/work/shared/paper"):
        assert outside_references(line), line
    for line in ("docs/algorithm.md §4.2", "docs/tasks.md §5.1", "shared compiled functions",
                 "the ObsSpec of the task"):
        assert not outside_references(line), line


def test_link_targets_skip_code_and_find_every_form():
    markdown = "\n".join([
        "[a](docs/x.md#y) and ![img](curves.png 'title')",
        "`[not](a link)` and", "```", "[also not](inside a fence)", "```",
        "[ref]: https://example.com", "<https://example.org>", "[b](../up.md)",
    ])
    assert link_targets(markdown) == [(1, "curves.png"), (1, "docs/x.md#y"),
                                      (6, "https://example.com"), (7, "https://example.org"),
                                      (8, "../up.md")]


def test_heading_anchors_follow_github():
    markdown = ("# Title\n## 11. Per-task settings\n### 5.4 Replay\n"
                "## `blind_pick`: Blind Pick\n## Title\n```\n# not a heading\n```\n")
    assert anchors(markdown) == {"title", "11-per-task-settings", "54-replay",
                                 "blind_pick-blind-pick", "title-1"}


def test_link_problems_name_what_is_wrong():
    assert link_problem("README.md", "docs/algorithm.md#11-per-task-settings") is None
    assert link_problem("docs/tasks.md", "algorithm.md#54-replay") is None
    assert link_problem("README.md", "#setup-one-command") is None
    assert "outside the repository" in link_problem("README.md", "https://example.com")
    assert "outside the repository" in link_problem("README.md", "../shared/spec/tasks.md")
    assert "not a tracked" in link_problem("README.md", "docs/missing.md")
    assert "no heading" in link_problem("README.md", "docs/algorithm.md#no-such-section")


def test_the_cuda_extras_install_the_pinned_jax():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    pinned = next(d for d in project["dependencies"] if d.startswith("jax=="))
    extras = project["optional-dependencies"]
    for cuda in ("cuda12", "cuda13"):
        assert extras[cuda] == [pinned.replace("jax==", f"jax[{cuda}]==")]


def test_setup_refuses_an_unknown_option_with_exit_2():
    result = subprocess.run(["bash", str(ROOT / "scripts" / "setup.sh"), "--gpu"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "--gpu" in result.stderr and "--cuda" in result.stderr


def test_the_package_names_its_version_and_licence():
    import tomllib

    import scaffolder_jax

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert scaffolder_jax.__version__ == project["version"]
    assert project["license"] == "Apache-2.0" and project["license-files"] == ["LICENSE"]
    assert (ROOT / "LICENSE").read_text().split()[:4] == ["Apache", "License", "Version", "2.0,"]


def test_the_first_two_bash_blocks_of_the_readme_are_the_setup_and_test_commands():
    # CI runs exactly these two blocks (.ci/run), so no other bash block may come before them
    blocks = re.findall(r"^```bash\n(.*?)^```$", (ROOT / "README.md").read_text(), re.M | re.S)
    assert blocks[0].strip() == "bash scripts/setup.sh"
    assert blocks[1].strip().startswith(".venv/bin/python -m pytest")

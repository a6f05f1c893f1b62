"""The documentation stays true to the tree: the architecture page names every module and command
that exists (and nothing that does not), the home page links every page of the site's nav, no
page dates a figure by an internal run number, and the code cites the model by sections of
docs/ that exist (never by the section numbers of a spec outside the repository)."""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ARCHITECTURE = REPO / "docs" / "architecture.md"
# The folders whose every module and package the architecture page's layout names.
LAYOUT_DIRS = ("runtime/", "runtime/apps/", "runtime/viz/", "runtime/sim/", "export/")
# A file or folder in the layout's name column: `engine.py`, `apps/`, `models/default/`.
LAYOUT_NAME = re.compile(r"[\w.]+\.py|(?:[\w.]+/)+")
# An internal run number ("stop 18", "Stop 26", "session 14"): a reader gets a date and a CPU class.
RUN_NUMBER = re.compile(r"\b(?:stops?|sessions?) [0-9]+\b", re.IGNORECASE)
# The code that cites the model: its comments and docstrings point into docs/.
CODE_DIRS = ("runtime", "export", "benchmarks", "tests")
# A citation of the re-implementation spec by section (the word spec, then a section sign and a number): the
# spec is not in the repository.
SPEC_SECTION = re.compile(r"spec\s*§|§\s*[0-9]")
# A link into the docs from the code: "docs/model.md#the-instance-bank".
DOCS_LINK = re.compile(r"\bdocs/([\w./-]+\.md)#([\w-]+)")
HEADING = re.compile(r"^(#{1,6})\s+(.+?)\s*#*\s*$")
EXPLICIT_ID = re.compile(r"\s*\{[^}]*#([\w-]+)[^}]*\}\s*$")  # attr_list: "## Title { #id }"


def layout_block(page: str) -> str:
    """The code block of the page's "## Layout" section."""
    assert "## Layout" in page, "docs/architecture.md has no '## Layout' section"
    return page.split("## Layout", 1)[1].split("```\n", 1)[1].split("\n```", 1)[0]


def layout_paths(block: str) -> set[str]:
    """The repository paths the layout names. A line of the tree is indented by 2 per level and
    starts with its name column (names separated by one space, then two or more spaces and the
    description); a description's continuation lines are indented further and name nothing."""
    paths: set[str] = set()
    parents: dict[int, str] = {}
    for number, line in enumerate(block.splitlines(), 1):
        indent = len(line) - len(line.lstrip(" "))
        if not line.strip() or indent % 2 or indent > 8:
            continue
        column = line[indent:].split("  ", 1)[0].split(" ")
        if not LAYOUT_NAME.fullmatch(column[0]):
            continue
        bad = [token for token in column if not LAYOUT_NAME.fullmatch(token)]
        assert not bad, f"layout line {number}: {bad} in the name column are not file or folder names: {line!r}"
        assert indent == 0 or indent - 2 in parents, f"layout line {number} is indented under no folder: {line!r}"
        parent = parents.get(indent - 2, "")
        for name in column:
            paths.add(parent + name)
        if column[-1].endswith("/"):
            parents[indent] = parent + column[-1]
        parents = {k: v for k, v in parents.items() if k <= indent}
    return paths


def test_the_layout_parser_reads_the_tree_by_indentation():
    block = "a/        the a\n  x.py y.py   two\n  b/      the b\n    z.py    deep\n                 more x.py\n  w.py    w\n"
    assert layout_paths(block) == {"a/", "a/x.py", "a/y.py", "a/b/", "a/b/z.py", "a/w.py"}


def test_the_architecture_layout_names_every_module_and_package():
    named = layout_paths(layout_block(ARCHITECTURE.read_text()))
    missing = []
    for folder in LAYOUT_DIRS:
        entries = sorted((REPO / folder).iterdir())
        expected = [p.name for p in entries if p.suffix == ".py" and p.name != "__init__.py"]
        expected += [p.name + "/" for p in entries if p.is_dir() and (p / "__init__.py").is_file()]
        missing += [folder + name for name in expected if folder + name not in named]
    assert not missing, (
        f"docs/architecture.md's layout does not name {', '.join(missing)}: add a line for each under its folder"
    )


def test_every_name_in_the_architecture_layout_exists():
    named = layout_paths(layout_block(ARCHITECTURE.read_text()))
    assert "runtime/engine.py" in named and "runtime/apps/run.py" in named, sorted(named)
    absent = sorted(p for p in named if not (REPO / p).exists())
    assert not absent, f"docs/architecture.md's layout names {', '.join(absent)}, which the tree does not have"


def test_the_architecture_page_lists_every_console_script():
    tomllib = pytest.importorskip("tomllib", reason="Python 3.11+ reads pyproject.toml")
    scripts = set(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"])
    page = ARCHITECTURE.read_text()
    lines = [line for line in page.splitlines() if line.startswith("The console scripts:")]
    assert len(lines) == 1, "docs/architecture.md has one paragraph starting 'The console scripts:'"
    listed = set(re.findall(r"`(sparse4d-[\w-]+)`", lines[0]))
    missing, extra = sorted(scripts - listed), sorted(listed - scripts)
    assert not missing, f"docs/architecture.md's console scripts leave out {', '.join(missing)} ([project.scripts])"
    assert not extra, f"docs/architecture.md's console scripts name {', '.join(extra)}, not in [project.scripts]"


def nav_pages(mkdocs_yml: str) -> list[str]:
    """The pages of mkdocs.yml's nav, in order ("- Title: page.md" entries, nested sections included)."""
    nav = mkdocs_yml.split("\nnav:\n", 1)[1]
    nav = re.split(r"\n(?=\S)", nav, maxsplit=1)[0]  # up to the next top-level key
    return re.findall(r"^\s+- (?:[^:\n]+: )?(\S+\.md)\s*$", nav, re.M)


def test_the_home_page_links_every_page_of_the_nav():
    pages = nav_pages((REPO / "mkdocs.yml").read_text())
    assert "index.md" in pages and "architecture.md" in pages and "api/runtime.md" in pages, pages
    home = (REPO / "docs" / "index.md").read_text()
    linked = {link.split("#", 1)[0] for link in re.findall(r"\]\(([^)\s]+)\)", home)}
    missing = [p for p in pages if p != "index.md" and p not in linked]
    assert not missing, f"docs/index.md does not link {', '.join(missing)} (pages of mkdocs.yml's nav)"


def test_no_page_dates_a_figure_by_an_internal_run_number():
    pages = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
    hits = [
        f"{page.relative_to(REPO)}:{number}: {match.group(0)!r}"
        for page in pages
        for number, line in enumerate(page.read_text().splitlines(), 1)
        for match in RUN_NUMBER.finditer(line)
    ]
    assert len(pages) > 10
    assert not hits, "internal run numbers mean nothing to a reader (give the date and the CPU class): " + "; ".join(
        hits
    )


def code_files() -> list[Path]:
    return sorted(p for d in CODE_DIRS for p in (REPO / d).rglob("*.py"))


def slugify(heading: str) -> str:
    """The anchor mkdocs' toc gives a heading (Python-Markdown's default slugify on its text):
    code spans and links keep their text, accents are dropped, then lowercase, punctuation
    dropped, runs of spaces and hyphens to one '-'."""
    text = re.sub(r"`([^`]*)`", r"\1", heading)
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def heading_anchors(page: str) -> list[str]:
    """The anchors of a page's headings, in order (fenced code skipped; a repeated slug gets
    _1, _2, ... as toc numbers it; an attr_list id wins)."""
    anchors: list[str] = []
    fence = None
    for line in page.splitlines():
        marker = re.match(r"^\s*(```|~~~)", line)
        if marker:
            fence = None if fence == marker.group(1) else (fence or marker.group(1))
            continue
        m = None if fence else HEADING.match(line)
        if not m:
            continue
        text = m.group(2)
        explicit = EXPLICIT_ID.search(text)
        anchor = explicit.group(1) if explicit else slugify(text)
        base, n = anchor, 0
        while anchor in anchors:
            n += 1
            anchor = f"{base}_{n}"
        anchors.append(anchor)
    return anchors


def test_the_slug_rule_gives_mkdocs_anchors():
    assert slugify("The encoder (ResNet + FPN)") == "the-encoder-resnet-fpn"
    assert slugify("The sin/cos swap") == "the-sincos-swap"
    assert slugify("The kernel's strict border") == "the-kernels-strict-border"
    assert slugify("The `fc_after` residual") == "the-fc_after-residual"
    assert slugify("The ROS 2 node (AVX-512+BF16/VNNI, idle machine, 2026-12-24)") == (
        "the-ros-2-node-avx-512bf16vnni-idle-machine-2026-12-24"
    )
    page = "# A\n\n## Twice\n\n```\n# not a heading\n```\n\n## Twice\n\n### Named { #own-id }\n"
    assert heading_anchors(page) == ["a", "twice", "twice_1", "own-id"]


def test_the_slug_rule_is_the_one_markdown_applies():
    markdown = pytest.importorskip("markdown", reason="the docs extra (mkdocs) brings Python-Markdown")
    for name in ("model.md", "performance.md", "reliability.md"):
        page = (REPO / "docs" / name).read_text()
        md = markdown.Markdown(extensions=["toc", "attr_list", "fenced_code", "tables"])
        md.convert(page)
        ids: list[str] = []
        stack = list(md.toc_tokens)
        while stack:
            token = stack.pop(0)
            ids.append(token["id"])
            stack[0:0] = token["children"]
        assert heading_anchors(page) == ids, f"docs/{name}: the test's slug rule differs from Python-Markdown's"


def test_no_code_cites_the_spec_by_section_number():
    files = code_files()
    assert len(files) > 50, [str(p) for p in files[:5]]
    hits = [
        f"{path.relative_to(REPO)}:{number}: {line.strip()}"
        for path in files
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if SPEC_SECTION.search(line) and not (path.parts[-2] == "tests" and "README §" in line)
    ]  # the tests may cite the golden data's own README (in the shared folder they read), by section
    assert not hits, (
        "the spec is not in the repository: cite a section of docs/model.md (a link to one of its headings) or a "
        "paper section instead of " + "; ".join(hits)
    )


def test_every_docs_anchor_the_code_cites_exists():
    cited: dict[tuple[str, str], list[str]] = {}
    for path in code_files():
        for number, line in enumerate(path.read_text().splitlines(), 1):
            for m in DOCS_LINK.finditer(line):
                cited.setdefault((m.group(1), m.group(2)), []).append(f"{path.relative_to(REPO)}:{number}")
    model_anchors = {anchor for page, anchor in cited if page == "model.md"}
    assert len(model_anchors) >= 30, f"the code cites only {len(model_anchors)} sections of docs/model.md"
    anchors: dict[str, set[str]] = {}
    missing = []
    for (page, anchor), where in sorted(cited.items()):
        file = REPO / "docs" / page
        if not file.is_file():
            missing.append(f"docs/{page} (no such page, cited at {where[0]})")
            continue
        if page not in anchors:
            anchors[page] = set(heading_anchors(file.read_text()))
        if anchor not in anchors[page]:
            missing.append(f"docs/{page}#{anchor} (cited at {', '.join(where)})")
    assert not missing, "the code cites sections that docs/ lacks: " + "; ".join(missing)

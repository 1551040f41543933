"""README.md and docs/*.md: every relative link (images included) reaches an existing file, and an
anchor an existing heading of it; every `python sfm.py / eval.py / train.py ...` command line the
pages show composes with Hydra (nothing runs); docs/README.md lists every page."""

import re
import shlex
from pathlib import Path

import pytest
from hydra.core.override_parser.overrides_parser import OverridesParser

from test_help import PLACEHOLDER, ROOT, compose_config, has_key

pytestmark = pytest.mark.filterwarnings("ignore:(?s).*validated against ConfigStore schema:UserWarning")  # joblib
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
FENCE = re.compile(r"^ {0,3}(```|~~~)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
INLINE_CODE = re.compile(r"(`+)(.+?)\1", re.S)
# `python sfm.py ...`, `.venv/bin/python eval.py ...`, or `train.py ...` on its own in inline code
COMMAND = re.compile(r"^(?:\S*python3?\s+)?(sfm|eval|train)\.py(?=\s|$)(.*)$", re.S)
# Hydra's own flags: those that take a value, and those that do not
FLAGS_WITH_VALUE = {"--cfg", "-c", "--package", "-p", "--config-name", "-cn", "--config-path", "-cp",
                    "--config-dir", "-cd", "--info", "-i"}
FLAGS = {"-m", "--multirun", "--help", "-h", "--hydra-help", "--resolve", "--run", "-r"}


def split_fences(text: str):
    """(prose, code blocks): the page with its fenced code blocks blanked out, and the blocks."""
    prose, blocks, block = [], [], None
    for line in text.splitlines():
        if FENCE.match(line):
            if block is None:
                block = []
            else:
                blocks.append("\n".join(block))
                block = None
            prose.append("")
        elif block is not None:
            block.append(line)
            prose.append("")
        else:
            prose.append(line)
    return "\n".join(prose), blocks


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: markup dropped, lowercase, punctuation removed, spaces to '-'."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link: its text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "").replace("*", "")
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def anchors(text: str) -> set[str]:
    """The anchors of a page's headings (repeated ones get -1, -2, ... as on GitHub)."""
    prose, _ = split_fences(text)
    seen, found = {}, set()
    for line in prose.splitlines():
        m = HEADING.match(line)
        if m:
            base = slug(m.group(2))
            n = seen.get(base, 0)
            seen[base] = n + 1
            found.add(base if n == 0 else f"{base}-{n}")
    return found


def links(text: str) -> list[str]:
    """The link targets of a page's prose (code blocks and inline code left out)."""
    prose, _ = split_fences(text)
    prose = INLINE_CODE.sub("", prose)
    return [m.group(1) for m in LINK.finditer(prose)]


def link_problems(text: str, page: Path) -> list[str]:
    """The relative links of `page` (holding `text`) that do not resolve ([]: none)."""
    errors = []
    for target in links(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # https:, mailto:, ...
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            errors.append(f"{target}: no file {file.relative_to(ROOT) if file.is_relative_to(ROOT) else file}")
            continue
        if anchor:
            if file.suffix != ".md" or file.is_dir():
                errors.append(f"{target}: an anchor into a file that is not a markdown page")
            elif anchor not in anchors(file.read_text() if file != page else text):
                errors.append(f"{target}: no heading '#{anchor}' in {file.name}")
    return errors


def commands(text: str) -> list[tuple[str, str]]:
    """(app, arguments) of every sfm.py / eval.py / train.py command line the page shows: lines of its
    code blocks (with their `\\` continuations) and inline code that is a command."""
    prose, blocks = split_fences(text)
    found = []
    for block in blocks:
        for line in block.replace("\\\n", " ").splitlines():
            m = COMMAND.match(line.strip())
            if m:
                found.append((m.group(1), m.group(2)))
    for m in INLINE_CODE.finditer(prose):
        code = " ".join(m.group(2).split())
        c = COMMAND.match(code)
        if c:
            found.append((c.group(1), c.group(2)))
    return list(dict.fromkeys(found))  # each once


def placeholder(value: str) -> bool:
    """A value the text marks as one to fill in: DIR, K, [DIR], <run>, ..., /path/to/..."""
    return bool(PLACEHOLDER.match(value)) or "<" in value or "..." in value or "…" in value


def command_problems(app: str, arguments: str) -> list[str]:
    """What stops `python <app>.py <arguments>` from composing ([]: nothing): Hydra's flags are left
    out, a sweep (under -m) takes its first value, a placeholder value is only checked to be a key."""
    where = f"{app}.py{arguments}"
    try:
        argv = shlex.split(arguments, comments=True)
    except ValueError as e:
        return [f"{where}: {e}"]
    overrides, flags, to_fill = [], set(), []
    skip_next = False
    for arg in argv:
        if skip_next:
            skip_next = False
        elif arg in FLAGS_WITH_VALUE:
            flags.add(arg)
            skip_next = True
        elif arg in FLAGS:
            flags.add(arg)
        elif arg.startswith("-"):
            return [f"{where}: unknown flag {arg}"]
        elif arg in ("...", "…"):
            continue
        elif "=" in arg and placeholder(arg.split("=", 1)[1]):
            to_fill.append(arg.split("=", 1)[0])
        else:
            overrides.append(arg)
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as e:
        return [f"{where}: {type(e).__name__}: {e}"]
    multirun = bool(flags & {"-m", "--multirun"})
    chosen = []
    for o in parsed:
        if o.is_sweep_override():
            if not multirun:
                return [f"{where}: the sweep {o.input_line} needs -m"]
            chosen.append(f"{o.get_key_element()}={next(iter(o.sweep_string_iterator()))}")
        else:
            chosen.append(o.input_line)
    try:
        cfg = compose_config(app, chosen)
    except Exception as e:
        return [f"{where}: {type(e).__name__}: {e}"]
    return [f"{where}: {key}= is not an option of {app}.py" for key in to_fill
            if key[0] not in "+~" and not has_key(cfg, key)]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    assert link_problems(page.read_text(), page) == []


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_composes(page):
    errors = [e for app, arguments in commands(page.read_text()) for e in command_problems(app, arguments)]
    assert errors == []


def test_the_pages_show_commands_and_docs_lists_every_page():
    shown = {str(page.relative_to(ROOT)): len(commands(page.read_text())) for page in PAGES}
    assert shown["README.md"] >= 10 and sum(shown.values()) >= 60, shown
    index = (DOCS / "README.md").read_text()
    listed = {(DOCS / target.partition("#")[0]).resolve() for target in links(index)}
    assert {p for p in DOCS.glob("*.md") if p.name != "README.md"} <= listed
    assert "docs/README.md" in links((ROOT / "README.md").read_text())


def test_a_broken_link_or_command_is_caught():
    page = ROOT / "README.md"
    text = ("# Top\n\n## Evaluate and sweep\n\nsee [it](#evaluate-and-sweep), [tests](README.md#top), "
            "![x](docs/nothing.png), [y](docs/README.md#no-such-heading) and [z](#evaluate)\n")
    assert link_problems(text, page) == ["docs/nothing.png: no file docs/nothing.png",
                                         "docs/README.md#no-such-heading: no heading '#no-such-heading' in README.md",
                                         "#evaluate: no heading '#evaluate' in README.md"]
    assert slug("Performance: `eval.py task=perf`") == "performance-evalpy-taskperf"
    text = ("```bash\n.venv/bin/python sfm.py images=DIR refine.iteratons=1\n"
            "python eval.py -m quantization.r=8,4 \\\n    matcher=xfeat_star   # a sweep\n```\n"
            "and `train.py ckpt_path=outputs/train/<run>/last.ckpt` or `eval.py quantization.r=8,4`, "
            "`eval.py ... tracks.ckpts=...`, `sfm.py +methods.x=[]`\n")
    found = commands(text)
    assert [app for app, _ in found] == ["sfm", "eval", "train", "eval", "eval", "sfm"]
    errors = [e for app, arguments in found for e in command_problems(app, arguments)]
    assert len(errors) == 3, errors
    assert "Could not override 'refine.iteratons'" in errors[0]
    assert errors[1].endswith("the sweep quantization.r=8,4 needs -m")
    assert errors[2].endswith("tracks.ckpts= is not an option of eval.py")

"""`sfm.py --help`, `eval.py --help`, `train.py --help` (conf/hydra/help/): each page fits on one
screen, and every option it names and every example it shows is real for that entry point's config."""

import itertools
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf
from omegaconf.errors import MissingMandatoryValue

from dfsfm.eval.benchmark import register_resolvers

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
ENTRY_POINTS = ("sfm", "eval", "train")
MAX_LINES, MAX_COLUMNS = 45, 100
# `key=` or `a.b.c=` where a word starts (not inside a path or a longer word)
OPTION = re.compile(r"(?<![\w./<~+-])([A-Za-z_]\w*(?:\.\w+)*)=(\S*)")
PLACEHOLDER = re.compile(r"^[A-Z_]+$|^\[[A-Z_]+\]$")  # PATH, DIR, NAME, [DIR]
_ABSENT = object()


def compose_config(app: str, overrides=(), hydra_config: bool = False):
    register_resolvers()  # conf/eval.yaml's search path uses ${dfsfm_conf_dir:}
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name=app, overrides=list(overrides), return_hydra_config=hydra_config)


def has_key(cfg, key: str) -> bool:
    try:
        return OmegaConf.select(cfg, key, default=_ABSENT, throw_on_missing=True) is not _ABSENT
    except MissingMandatoryValue:  # ??? (dataset.root): there, to be set
        return True


def groups(app: str) -> dict[str, list[str]]:
    """The app's config groups (its defaults tree, Hydra's own left out) and each one's options."""
    choices = compose_config(app, hydra_config=True).hydra.runtime.choices
    found = {}
    for group in choices:
        if group.startswith("hydra/"):
            continue
        for folder in (CONF / group, CONF / "eval" / group):  # eval's groups come through its search path
            if folder.is_dir():
                found[group] = sorted(p.stem for p in folder.glob("*.yaml"))
                break
    return found


def options(page: str) -> list[tuple[str, str]]:
    """Every `key=value` the page names (values with trailing punctuation trimmed)."""
    found = []
    for m in OPTION.finditer(page):
        value = m.group(2).rstrip(",;:)")
        while value.count("]") > value.count("["):  # [dataset=NAME] in a usage line
            value = value[:-1]
        found.append((m.group(1), value))
    return found


def examples(page: str, app: str) -> list[list[str]]:
    """The command lines of the page's Examples section (up to the next blank line), as argv."""
    lines = page.splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip() == "Examples")
    commands = []
    for line in lines[start + 1:]:
        if not line.strip():
            break
        argv = shlex.split(line, comments=True)
        assert argv[:2] == ["python", f"{app}.py"], line
        commands.append(argv[2:])
    return commands


def problems(page: str, app: str) -> list[str]:
    """What is wrong with a help page's options and examples against the app's config ([]: nothing)."""
    errors = []
    default = compose_config(app)
    app_groups = groups(app)
    in_group = {}  # group -> its options' configs, composed on first need

    def group_configs(group):
        if group not in in_group:
            in_group[group] = []
            for option in app_groups[group]:
                try:
                    in_group[group].append(compose_config(app, [f"{group}={option}"]))
                except Exception:  # an option meant for the other entry point (conf/experiment/)
                    pass
        return in_group[group]

    for key, value in options(page):
        if key in app_groups:
            for choice in value.split("|"):
                if PLACEHOLDER.match(choice):
                    continue
                try:
                    compose_config(app, [f"{key}={choice}"])
                except Exception as e:
                    errors.append(f"{key}={choice}: {type(e).__name__}: {e}")
            continue
        if has_key(default, key):
            continue
        head = key.split(".")[0]
        if head in app_groups and any(has_key(c, key) for c in group_configs(head)):
            continue  # a key of some option of the group (dataset.root: dataset=scene_folder, ...)
        errors.append(f"{key}= is not an option of {app}.py")
    for argv in examples(page, app):
        flags = [a for a in argv if a.startswith("-")]
        if set(flags) - {"-m", "--multirun"}:
            errors.append(f"example {argv}: flags {flags}")
        overrides = OverridesParser.create().parse_overrides([a for a in argv if not a.startswith("-")])
        if not flags and any(o.is_sweep_override() for o in overrides):
            errors.append(f"example {argv}: a sweep without -m")
        each = [[f"{o.get_key_element()}={v}" for v in o.sweep_string_iterator()] if o.is_sweep_override()
                else [o.input_line] for o in overrides]
        for chosen in itertools.product(*each):  # a sweep: every job's overrides
            try:
                compose_config(app, list(chosen))
            except Exception as e:
                errors.append(f"example {argv} ({chosen}): {type(e).__name__}: {e}")
    return errors


@pytest.fixture(scope="module")
def pages():
    """What each entry point prints for --help."""
    out = {}
    for app in ENTRY_POINTS:
        done = subprocess.run([sys.executable, f"{app}.py", "--help"], cwd=ROOT, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stderr
        out[app] = done.stdout
    return out


@pytest.mark.parametrize("app", ENTRY_POINTS)
def test_the_help_page_fits_on_one_screen(pages, app):
    page = pages[app]
    lines = page.rstrip("\n").splitlines()
    assert lines[0].startswith(f"{app}.py - ")  # our page, not Hydra's default one
    assert len(lines) <= MAX_LINES, len(lines)
    assert max(len(line) for line in lines) <= MAX_COLUMNS, max(lines, key=len)
    assert "$" not in page and "Powered by Hydra" not in page and "== Config ==" not in page
    assert len(examples(page, app)) == 3
    assert f"python {app}.py --cfg job" in page and f"conf/{app}.yaml" in page


def test_the_sfm_page_names_no_training_group(pages):
    training = set(groups("train")) - set(groups("sfm"))
    assert training >= {"data", "model", "trainer", "logger"}
    page = pages["sfm"]
    for group in training:
        assert not re.search(rf"(?<![\w.]){group}(=|\.\w|:\s)|conf/{group}/", page), group
    assert "train.py" not in page


@pytest.mark.parametrize("app", ENTRY_POINTS)
def test_every_option_and_example_on_the_page_is_real(pages, app):
    assert len(options(pages[app])) >= 15
    assert problems(pages[app], app) == []


@pytest.mark.parametrize("app, group", [("sfm", "matcher"), ("sfm", "pairs"), ("eval", "dataset"),
                                        ("train", "data"), ("train", "trainer")])
def test_the_page_lists_every_choice_of_its_main_groups(pages, app, group):
    listed = [v for k, v in options(pages[app]) if k == group and "|" in v]
    assert listed, group
    assert sorted(listed[0].split("|")) == groups(app)[group]


def test_a_wrong_option_or_example_is_caught(pages):
    page = pages["sfm"]
    assert problems(page.replace("refine.iterations=2", "refine.iteratons=2"), "sfm") == [
        "refine.iteratons= is not an option of sfm.py"]
    assert problems(page.replace("pairs=exhaustive|sequential", "pairs=exhaustive|sequentail"), "sfm")
    wrong_example = page.replace("pairs=sequential pairs.window=8", "pairs=sequential pairs.windw=8")
    key_error, example_error = problems(wrong_example, "sfm")  # the key, and the example that fails to compose
    assert key_error == "pairs.windw= is not an option of sfm.py"
    assert example_error.startswith("example") and "Could not override 'pairs.windw'" in example_error
    assert problems(page.replace("output=outputs/myscene", "output=outputs/myscene num_threads=1,2"), "sfm")
    # a training option on the eval page
    assert problems(pages["eval"] + "\n  trainer.max_steps=1\n", "eval") == [
        "trainer.max_steps= is not an option of eval.py"]

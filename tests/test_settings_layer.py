"""The stages read checked settings, not the configuration: each stage's settings are built once
from their section (a `from_config` classmethod, which raises `ValueError` naming the option),
`pipeline.validate_config` builds them all and hands them to the stages. Read from the source with
`ast`, like tests/test_layers.py."""

import ast
from pathlib import Path

import pytest
from helpers import sfm_config

from dfsfm.sfm.cameras import CameraSettings
from dfsfm.sfm.coarse_settings import MappingSettings, QuantizationSettings, VerificationSettings
from dfsfm.sfm.filters import FilterSettings
from dfsfm.sfm.inputs import InputSettings
from dfsfm.sfm.pipeline import RunSettings, SfMError, validate_config

SFM = Path(__file__).resolve().parents[1] / "dfsfm" / "sfm"
COMPOSITION_ROOT = SFM / "pipeline.py"  # the one module that reads the configuration and builds the settings


def _is_from_config(node: ast.AST, in_class: bool) -> bool:
    return (isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and in_class and node.name == "from_config"
            and any(isinstance(d, ast.Name) and d.id == "classmethod" for d in node.decorator_list))


def _params(node) -> list[str]:
    a = node.args
    return [x.arg for x in [*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg] if x is not None]


def cfg_reads(source: str) -> list[str]:
    """'line: what' for every function outside a `from_config` classmethod that takes a parameter
    named `cfg`, and every use of a name `cfg` there (`cfg.x`, `cfg[...]`, `f(cfg)`)."""
    found: list[str] = []

    def visit(node: ast.AST, in_class: bool) -> None:
        if _is_from_config(node, in_class):
            return  # a settings constructor: reading its section is its job
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) and "cfg" in _params(node):
            name = getattr(node, "name", "lambda")
            found.append(f"{node.lineno}: {name} takes a parameter cfg")
        if isinstance(node, (ast.Attribute, ast.Subscript)) and isinstance(node.value, ast.Name) \
                and node.value.id == "cfg":
            what = f"cfg.{node.attr}" if isinstance(node, ast.Attribute) else "cfg[...]"
            found.append(f"{node.lineno}: reads {what}")
        elif isinstance(node, ast.Name) and node.id == "cfg":
            found.append(f"{node.lineno}: uses cfg")
        for child in ast.iter_child_nodes(node):
            if isinstance(node, (ast.Attribute, ast.Subscript)) and child is node.value \
                    and isinstance(child, ast.Name) and child.id == "cfg":
                continue  # reported with its attribute / subscript
            visit(child, isinstance(node, ast.ClassDef))

    visit(ast.parse(source), False)
    return found


def stage_modules():
    """Every module of dfsfm/sfm/ (dfsfm/sfm/matchers/ included) but the composition root."""
    return [p for p in sorted(SFM.rglob("*.py")) if p != COMPOSITION_ROOT]


def test_no_stage_reads_the_configuration():
    assert len(stage_modules()) > 10 and any(p.parent.name == "matchers" for p in stage_modules())
    found = [f"{p.relative_to(SFM.parents[1])}:{v}" for p in stage_modules() for v in cfg_reads(p.read_text())]
    assert not found, "\n".join(found)


@pytest.mark.parametrize("source, bad", [
    ("def f(cfg):\n    return cfg.x", ["1: f takes a parameter cfg", "2: reads cfg.x"]),
    ("def f(c):\n    return cfg['x']", ["2: reads cfg[...]"]),
    ("def f(*, cfg=None):\n    pass", ["1: f takes a parameter cfg"]),
    ("def f(s):\n    return g(cfg)", ["2: uses cfg"]),
    ("g = lambda cfg: 1", ["1: lambda takes a parameter cfg"]),
    ("def from_config(cfg):\n    return cfg.x", ["1: from_config takes a parameter cfg", "2: reads cfg.x"]),
    ("class S:\n    def from_config(self, cfg):\n        return cfg.x",
     ["2: from_config takes a parameter cfg", "3: reads cfg.x"]),
    ("class S:\n    @staticmethod\n    def f(cfg):\n        return cfg.a",
     ["3: f takes a parameter cfg", "4: reads cfg.a"]),
    ("class S:\n    @classmethod\n    def from_config(cls, cfg):\n        def need(k):\n            return cfg[k]\n"
     "        return cls(cfg.x, need('y'))", []),
    ("class S:\n    @classmethod\n    def from_config(cls, cfg):\n        return cls(cfg.x)\n"
     "    def use(self):\n        return cfg.y", ["6: reads cfg.y"]),
    ("def f(settings):\n    return settings.cfg, default_cfg.x", []),
])
def test_the_check_sees_configuration_reads(source, bad):
    assert cfg_reads(source) == bad


def test_validate_config_builds_every_stage_s_settings_and_checks_nothing_itself():
    s = validate_config(sfm_config())
    assert isinstance(s, RunSettings)
    for name, kind in [("inputs", InputSettings), ("camera", CameraSettings), ("filters", FilterSettings),
                       ("quantization", QuantizationSettings), ("verification", VerificationSettings),
                       ("mapping", MappingSettings)]:
        assert isinstance(getattr(s, name), kind), name
    tree = ast.parse(COMPOSITION_ROOT.read_text())
    validate = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "validate_config")
    calls = {n.func.id if isinstance(n.func, ast.Name) else n.func.attr
             for n in ast.walk(validate) if isinstance(n, ast.Call) and isinstance(n.func, (ast.Name, ast.Attribute))}
    assert "require" not in calls and "pixel_threshold" not in calls  # the options' checks are the stages'


@pytest.mark.parametrize("override, message", [
    ({"camera.known_intrinsics": "maybe"}, "camera.known_intrinsics='maybe' must be true or false"),
    ({"camera.focal_prior_factor": 0}, "camera.focal_prior_factor=0 must be a number > 0"),
    ({"camera.plausible_focal_ratio": "[6,1]"}, "camera.plausible_focal_ratio=[6, 1] must be a pair"),
    ({"filters.min_score": -1}, "filters.min_score=-1 must be a number >= 0"),
    ({"filters.mutual": "sometimes"}, "filters.mutual='sometimes' must be true or false"),
    ({"filters.mutual_tolerance": 0}, "filters.mutual_tolerance=0 must be a number of pixels > 0"),
    ({"filters.background.window": 0}, "filters.background.window=0 must be an integer >= 1"),
    ({"filters.background.dark": "black"}, "filters.background.dark='black' must be a number"),
    ({"quantization.detector_r": -2}, "quantization.detector_r=-2 must be a number >= 0"),
    ({"verification.min_num_inliers": 1.5}, "verification.min_num_inliers=1.5 must be an integer >= 0"),
    ({"verification.ransac_max_error": 0}, "verification.ransac_max_error=0 must be a number of pixels > 0"),
    ({"verification.weak_pair_min_inlier_ratio": 1}, "verification.weak_pair_min_inlier_ratio=1 must be"),
    ({"mapping.fallback": "sideways"}, "mapping.fallback='sideways' must be one of global, none"),
    ({"mapping.min_num_matches": -1}, "mapping.min_num_matches=-1 must be an integer >= 0"),
    ({"mapping.fallback_matcher": "orb"}, "mapping.fallback_matcher='orb' must be null or one of aliked_lightglue"),
    ({"mapping.min_attempts": 4}, "mapping.min_attempts=4 must be an integer from 1 to mapping.attempts=3"),
    ({"mapping.retry_scales": "[0,2]"}, "mapping.retry_scales=[0, 2] must be null or a list of pyramid scales > 0"),
    ({"mapping.retry_scales": 2}, "mapping.retry_scales=2 must be null or a list of pyramid scales > 0"),
    ({"mapping.complete_min_num_inliers": 3},
     "mapping.complete_min_num_inliers=3 must be null or an integer >= 6"),
    ({"mapping.num_threads": 0}, "mapping.num_threads=0 must be -1 or an integer >= 1"),
    ({"refine.max_explained_drop": 0}, "refine.max_explained_drop=0 must be a share in"),
    ({"mapping.init_min_tri_angle": -4}, "mapping.init_min_tri_angle=-4 must be a number of degrees >= 0"),
    ({"demo.num_views": 1}, "demo.num_views=1: a scene needs at least 2 views"),
    ({"+demo.colour": "red"}, "demo.colour='red' must be an option of the demo scene"),
])
def test_validate_config_names_the_bad_option(override, message):
    with pytest.raises(SfMError, match=message.replace(".", r"\.").replace("[", r"\[").replace("]", r"\]")):
        validate_config(sfm_config(**override))


def test_cross_stage_rules():
    # the demo scene is read only when no images are given
    validate_config(sfm_config(images="/somewhere", **{"demo.num_views": 1}))
    # known poses come with their intrinsics, and need a matcher whose keypoints dfsfm writes
    s = validate_config(sfm_config(images="/somewhere", **{"mapping.mapper": "known_poses"}))
    assert s.camera.known_intrinsics
    assert not validate_config(sfm_config()).camera.known_intrinsics
    with pytest.raises(SfMError, match="mapping.mapper=known_poses needs a dfsfm matcher"):
        validate_config(sfm_config(matcher="sift", **{"mapping.mapper": "known_poses"}))

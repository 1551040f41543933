"""Shared test helpers (importable from the test modules: pytest puts tests/ on the path)."""

from pathlib import Path

from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]


def sfm_config(**overrides):
    """conf/sfm.yaml composed with `key=value` overrides; COLMAP on one thread (deterministic for a
    seed) unless `num_threads` is given."""
    overrides.setdefault("num_threads", 1)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="sfm", overrides=[f"{k}={v}" for k, v in overrides.items()])

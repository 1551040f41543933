"""Detector-free SfM: `python sfm.py images=PATH output=DIR [overrides]` (see conf/sfm.yaml)."""

import logging
import sys

import hydra
from omegaconf import DictConfig

from dfsfm.sfm.pipeline import SfMError, run_sfm
from dfsfm.sfm.console import print_summary

log = logging.getLogger("dfsfm")


@hydra.main(version_base="1.3", config_path="conf", config_name="sfm")
def main(cfg: DictConfig) -> None:
    try:
        summary = run_sfm(cfg)
    except SfMError as e:
        log.error("%s", e)
        sys.exit(1)
    print_summary(summary)


if __name__ == "__main__":
    main()

"""Benchmark: `python eval.py [dataset=NAME] [methods=NAME] [overrides]` (see conf/eval.yaml).

With no arguments it runs the embedded default (two small synthetic scenes, generated once) and
prints the table. `python eval.py -m quantization.r=8,4` sweeps (Hydra multirun).
`python eval.py task=tracks [tracks.ckpt=PATH]` evaluates a refiner on real ground-truth tracks and
synthetic track bags. `python eval.py task=perf` times dfsfm against COLMAP SIFT (conf/eval.yaml `perf`).
"""

import logging
import sys

import hydra
from omegaconf import DictConfig

from dfsfm.eval.benchmark import EvalError, evaluate, register_resolvers
from dfsfm.eval.datasets import DatasetError
from dfsfm.eval.report import print_results
from dfsfm.eval.tracks import TrackEvalError, run_track_benchmarks, track_report

log = logging.getLogger("dfsfm")

register_resolvers()  # conf/eval.yaml's hydra.searchpath uses ${dfsfm_conf_dir:}


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    register_resolvers()  # again inside launcher worker processes
    if cfg.task not in ("sfm", "tracks", "perf"):
        log.error("task=%s is not one of sfm, tracks, perf", cfg.task)
        sys.exit(1)
    try:
        if cfg.task == "tracks":
            print(track_report(run_track_benchmarks(cfg)))
            return
        if cfg.task == "perf":
            from dfsfm.eval.perf import perf_report, run_perf

            print(perf_report(run_perf(cfg)))
            return
        results = evaluate(cfg)
    except (EvalError, DatasetError, TrackEvalError) as e:
        log.error("%s", e)
        sys.exit(1)
    print_results(results)


if __name__ == "__main__":
    main()

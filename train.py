"""Train the multi-view refiner: `python train.py [experiment=smoke] [overrides]` (conf/train.yaml)."""

import hydra
from omegaconf import DictConfig

from dfsfm.models.train import train


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    main()

# python train.py [experiment=smoke|megadepth] [overrides]; ckpt_path=... resumes a run.
defaults:
  - model: refiner
  - data: synthetic
  - trainer: cpu
  - logger: tensorboard
  - _self_
  - optional experiment: null
  - override hydra/help: train   # python train.py --help: conf/hydra/help/train.yaml

seed: 0
output: outputs/train/${now:%Y-%m-%d_%H-%M-%S}
ckpt_path: null         # resume this run (optimizer, step and all)
init_from: null         # start from this refiner checkpoint's weights (fine-tuning; e.g. dfsfm/models/weights/refiner_disk.pt
                        # with model.net.use_transformer=true: the transformer starts afresh, the rest as trained)
num_threads: null

callbacks:
  checkpoint:
    _target_: lightning.pytorch.callbacks.ModelCheckpoint
    dirpath: ${output}/checkpoints
    filename: "best-{epoch:02d}-{step}"
    monitor: val/after_median
    mode: min
    save_last: true
    save_top_k: 1
  lr_monitor:
    _target_: lightning.pytorch.callbacks.LearningRateMonitor
    logging_interval: step

hydra:
  run:
    dir: ${output}
  job:
    chdir: false

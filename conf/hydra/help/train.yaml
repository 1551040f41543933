# `python train.py --help` (selected in conf/train.yaml: override hydra/help: train). One screen: at
# most 45 lines of at most 100 columns; every option and example here is checked by tests/test_help.py.
app_name: train.py
header: |
  train.py - train the multi-view refiner (PyTorch Lightning).
    Trains the network that sfm.py's refinement uses on track bags with ground truth (real
    calibrated scenes, homographies of photos, synthetic renders, MegaDepth), logs to TensorBoard
    and keeps checkpoints in <output>/checkpoints/. Use one with sfm.py refine.ckpt or eval.py
    tracks.ckpt (python -m dfsfm.models.checkpoint exports one for shipping).
footer: |-
  Full config: conf/train.yaml with conf/data/, conf/model/, conf/trainer/, conf/logger/ and
  conf/experiment/; python train.py --cfg job [overrides] prints the composed config.
  More in the README: "Train the refiner".
template: |-
  ${hydra.help.header}
  Usage: python train.py [experiment=NAME] [data=NAME] [trainer=NAME] [overrides]

  Config groups
    experiment=smoke|refiner_disk|refiner_cpu|megadepth   a whole recipe (conf/experiment/)
    data=homography|megadepth|mixed|real|real_cached|synthetic   training data (default synthetic)
    model=refiner            the LightningModule and its network (conf/model/refiner.yaml)
    trainer=cpu|gpu|ddp      Lightning Trainer settings (default cpu)
    logger=tensorboard       the logger (under <output>/tensorboard)
  The run
    output=DIR               the run folder (default outputs/train/<date>_<time>)
    ckpt_path=PATH           resume this run's checkpoint (optimizer, step and all)
    init_from=PATH           start from a checkpoint's weights (fine-tuning)
    seed=0                   random seed
    num_threads=2            torch CPU threads (default: torch's)
  Main overrides
    trainer.max_steps=2000   training steps (trainer.val_check_interval=200: validate every 200)
    trainer.devices=1        GPUs (trainer=gpu or ddp) or CPU processes
    data.batch_size=2        track bags per step (data.max_tracks=128 tracks per bag)
    model.lr_backbone=2e-4   learning rate of the backbone (model.lr_attention=4e-4: the rest)
    model.net.backbone=cnn|disk        trained from scratch, or DISK's pretrained U-Net
    model.net.train_backbone=false     keep a pretrained backbone frozen
    model.net.use_transformer=false    correlate the backbone features directly (ablation)

  Examples
    python train.py experiment=smoke
    python train.py experiment=refiner_disk output=outputs/train/refiner_disk num_threads=2
    python train.py experiment=refiner_disk ckpt_path=outputs/train/refiner_disk/checkpoints/last.ckpt

  ${hydra.help.footer}

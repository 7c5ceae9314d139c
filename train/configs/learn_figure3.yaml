# Learn the figure3 primitive from the synthetic demonstrator (or a file: data.source=PATH.csv/.npz).
#   python train/learn_primitive.py fit --config train/configs/learn_figure3.yaml
seed_everything: 0
model:
  demonstrator: human_arm
  n_components: 4
  output: runs/learn_figure3/figure3.pt
data:
  source: synthetic:figure3
  n: 200
  seed: 0
  val_fraction: 0.2
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_checkpointing: false   # the artifact is model.output (no optimizer steps for a checkpoint to follow)
  enable_progress_bar: false
  default_root_dir: runs/learn_figure3
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/learn_figure3

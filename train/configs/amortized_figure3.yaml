# The amortized figure-"3" generator for humanoid2.
#   python train/train_amortized.py fit --config train/configs/amortized_figure3.yaml
seed_everything: 0
model:
  robot: humanoid2
  hidden: 256
  depth: 2
  lr: 0.003
  distill_weight: 1.0
  likelihood_weight: 1.0
  limit_weight: 100.0
  output: tangent
  pretrain_epochs: 5
  inference_dtype: float32
data:
  primitive: synthetic:figure3
  robots: [humanoid2]
  n_train: 2000
  n_val: 500
  seed: 0
  batch_size: 256
  cache: runs/amortized_figure3/requests.pt
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 30
  log_every_n_steps: 4
  enable_progress_bar: false
  default_root_dir: runs/amortized_figure3
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/amortized_figure3
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        save_top_k: 1
        filename: best
    - class_path: lightning.pytorch.callbacks.EarlyStopping
      init_args:
        monitor: val/loss
        mode: min
        patience: 10

# One amortized hand-raising generator for the five bundled four-joint arms (conditioned on link proportions, reach and
# limits, standardised over the five). Stage 1: 3,000 requests per arm, each solved once by generate (cached).
#   python train/train_amortized.py fit --config train/configs/amortized_multi_robot.yaml
seed_everything: 0
model:
  robot: humanoid2
  hidden: 256
  depth: 2
  lr: 0.003
  distill_weight: 1.0
  condition_on_robot: true
  likelihood_weight: 1.0
  limit_weight: 100.0
  output: tangent
  pretrain_epochs: 5
  inference_dtype: float32
data:
  primitive: synthetic:hand_raise
  robots: [human_arm, humanoid1, humanoid2, humanoid3, kibo]
  n_train: 3000
  n_val: 300
  seed: 0
  batch_size: 256
  cache: runs/amortized_multi_robot/requests.pt
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 30
  log_every_n_steps: 4
  enable_progress_bar: false
  default_root_dir: runs/amortized_multi_robot
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/amortized_multi_robot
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

# Stage 3 of the conditioned five-arm generator: 10 more epochs from stage 2's best network
# (train/configs/amortized_multi_robot_finetune.yaml, the same 6,000 cached requests per arm) at lr 5e-4, with the
# limit penalty on the joint limits shrunk by 0.02 rad (limit_margin), so fewer held-out movements end past them.
#   python train/train_amortized.py fit --config train/configs/amortized_multi_robot.yaml            # stage 1
#   python train/train_amortized.py fit --config train/configs/amortized_multi_robot_finetune.yaml   # stage 2
#   python train/train_amortized.py fit --config train/configs/amortized_multi_robot_limits.yaml     # stage 3
seed_everything: 0
model:
  robot: humanoid2
  hidden: 256
  depth: 2
  lr: 0.0005
  distill_weight: 1.0
  condition_on_robot: true
  likelihood_weight: 3.0
  limit_weight: 1000.0
  limit_margin: 0.02
  output: tangent
  pretrain_epochs: 0
  inference_dtype: float32
  init_from: runs/amortized_multi_robot_finetune/lightning_logs/version_0/checkpoints/best.ckpt
data:
  primitive: synthetic:hand_raise
  robots: [human_arm, humanoid1, humanoid2, humanoid3, kibo]
  n_train: 6000
  n_val: 300
  seed: 0
  batch_size: 256
  cache: runs/amortized_multi_robot/requests.pt
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 10
  log_every_n_steps: 4
  enable_progress_bar: false
  default_root_dir: runs/amortized_multi_robot_limits
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/amortized_multi_robot_limits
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

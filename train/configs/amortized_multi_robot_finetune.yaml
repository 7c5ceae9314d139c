# Stage 2 of the conditioned five-arm generator: a fresh cosine schedule from stage 1's best network
# (train/configs/amortized_multi_robot.yaml), on twice the requests (the cache is extended: requests 3,000..5,999
# per arm solved, the first 3,000 reused), the log-likelihood weighted 3x and the limit penalty 10x.
#   python train/train_amortized.py fit --config train/configs/amortized_multi_robot.yaml            # stage 1
#   python train/train_amortized.py fit --config train/configs/amortized_multi_robot_finetune.yaml   # stage 2
seed_everything: 0
model:
  robot: humanoid2
  hidden: 256
  depth: 2
  lr: 0.001
  distill_weight: 1.0
  condition_on_robot: true
  likelihood_weight: 3.0
  limit_weight: 1000.0
  output: tangent
  pretrain_epochs: 0
  inference_dtype: float32
  init_from: runs/amortized_multi_robot/lightning_logs/version_0/checkpoints/best.ckpt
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
  max_epochs: 20
  log_every_n_steps: 4
  enable_progress_bar: false
  default_root_dir: runs/amortized_multi_robot_finetune
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/amortized_multi_robot_finetune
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

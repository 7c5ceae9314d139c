# Generate natural hand-raising movements for humanoid2 over requests sampled around the demonstrations.
#   python train/generate.py --config train/configs/generate_hand_raise.yaml [--trainer.devices=2 --trainer.strategy=ddp]
# primitive: a saved .pt (train/learn_primitive.py) or "synthetic:hand_raise" (learned on the fly, ~10 s).
model:
  primitive: synthetic:hand_raise
  robot: humanoid2
  delta: 0.3
  method: quasi-newton
  dtype: float64
data:
  primitive: synthetic:hand_raise
  n: 2000
  seed: 0
  spread: 1.0
  shard_size: 100
  clamp_robot: humanoid2
trainer:
  accelerator: cpu
  devices: 1
  enable_progress_bar: false
  callbacks:
    - class_path: torchmove.lightning.ShardWriter
      init_args:
        output_dir: generated/hand_raise

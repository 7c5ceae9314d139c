"""Train an amortized generator (torchmove.lightning.AmortizedGenerator) with Lightning.

    python train/train_amortized.py --synthetic hand_raise --robot humanoid2 --epochs 50 --out amortized.ckpt
    python train/train_amortized.py --primitive hand_raise.pt --requests requests.npz --robot kibo

Requests are the demonstrations' start/goal values (synthetic) or an NPZ with q_start, q_goal (B, J).
The trained network maps a request to basis weights in one forward pass (boundary values exact, weight
box exact, joint limits penalized); its log-likelihood is printed next to torchmove.generate's.
"""
from __future__ import annotations

import argparse

import lightning as L
import numpy as np
import torch

import torchmove as tm
from torchmove.lightning import AmortizedGenerator, RequestDataModule


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--synthetic", default="hand_raise", choices=["hand_raise", "figure3"])
    src.add_argument("--primitive", help="saved MovementPrimitive (.pt)")
    p.add_argument("--requests", help="NPZ with q_start, q_goal (B, J); default: the demonstrations' own")
    p.add_argument("--robot", default="humanoid2")
    p.add_argument("--epochs", type=int, default=50)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="amortized.ckpt")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    if args.primitive:
        prim = tm.MovementPrimitive.load(args.primitive)
        if not args.requests:
            p.error("--primitive needs --requests (a saved primitive holds no demonstrations)")
    else:
        demos = tm.data.synthetic(args.synthetic, n=200, seed=0)
        prim = tm.MovementPrimitive.learn(demos, tm.robots.load("human_arm"),
                                          n_states=5 if args.synthetic == "hand_raise" else 7, n_components=4)
    if args.requests:
        req = np.load(args.requests)
        q_start, q_goal = (torch.as_tensor(req[k], dtype=prim.dtype) for k in ("q_start", "q_goal"))
    else:
        q = demos.to_tensor(dtype=prim.dtype)
        q_start, q_goal = q[:, 0], q[:, -1]
    robot = tm.robots.load(args.robot)
    model = AmortizedGenerator(prim, robot, hidden=args.hidden, lr=args.lr)
    dm = RequestDataModule(q_start, q_goal, batch_size=args.batch_size)
    trainer = L.Trainer(max_epochs=args.epochs, accelerator="auto", devices=1, logger=False,
                        enable_checkpointing=False)
    trainer.fit(model, dm)
    trainer.save_checkpoint(args.out)
    with torch.no_grad():
        traj, _, _ = model(q_start, q_goal)
        amortized = prim.log_likelihood(traj, robot)
    opt = tm.generate(prim, robot, q_start, q_goal)
    print(f"amortized generator: median log-likelihood {float(amortized.median()):.1f}; "
          f"torchmove.generate: {float(opt.log_likelihood.median()):.1f}; checkpoint {args.out}")


if __name__ == "__main__":
    main()

"""Learn a movement primitive (PCA basis + HMM by EM) from demonstrations, with LightningCLI.

    python train/learn_primitive.py fit --config train/configs/learn_hand_raise.yaml
    python train/learn_primitive.py fit --config train/configs/learn_figure3.yaml --data.source=my_demos.npz

EM is not gradient descent: Trainer.fit runs MovementPrimitive.learn once on all training demonstrations
(one step, manual optimisation) and validates on held-out demonstrations (val/log_likelihood, logged by the
configured logger: CSV by default). The primitive is saved to model.output (torchmove's own file format).
"""
from lightning.pytorch.cli import LightningCLI

from torchmove.lightning import DemonstrationData, PrimitiveLearner


def main(args=None):
    return LightningCLI(PrimitiveLearner, DemonstrationData, args=args, save_config_kwargs={"overwrite": True})


if __name__ == "__main__":
    main()

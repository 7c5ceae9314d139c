"""Train the amortized generator (torchmove.lightning.AmortizedGenerator) with LightningCLI.

    python train/train_amortized.py fit --config train/configs/amortized_hand_raise.yaml
    python train/train_amortized.py fit --config train/configs/amortized_hand_raise.yaml --trainer.fast_dev_run=true

Training requests are sampled over the region the primitive serves (per robot, clamped to its limits) and
solved once by torchmove.generate (cached in data.cache); validation uses requests of another seed, so
early stopping and checkpoints see requests the network has never been trained on. Logs: CSV (default),
TensorBoard when installed (--trainer.logger=lightning.pytorch.loggers.TensorBoardLogger).
Evaluate a checkpoint: python benchmarks/amortized_bench.py --checkpoint CKPT.
"""
from lightning.pytorch.cli import LightningCLI

from torchmove.lightning import AmortizedData, AmortizedGenerator


class AmortizedCLI(LightningCLI):
    def add_arguments_to_parser(self, parser):
        # one primitive and one set of robots for the network and its data
        parser.link_arguments("data.primitive", "model.primitive")
        parser.link_arguments("data.robots", "model.robots")
        parser.link_arguments("data.delta", "model.delta")


def main(args=None):
    return AmortizedCLI(AmortizedGenerator, AmortizedData, args=args, save_config_kwargs={"overwrite": True})


if __name__ == "__main__":
    main()

"""Generate a dataset of natural movements with Lightning (LightningCLI; DDP over processes/GPUs/nodes).

    python train/generate.py --config train/configs/generate_hand_raise.yaml
    python train/generate.py --config train/configs/generate_hand_raise.yaml --trainer.devices=2 --trainer.strategy=ddp
    python train/generate.py --config ... --data.requests='requests/*.npz' --data.n=null

Results: ``<output_dir>/shard-KKKKKK.npz`` (one per shard of requests) and ``index.json``; a restarted job
skips the shards already written. See torchmove.lightning.generate_many.
"""
import os

from torchmove.lightning import generate_many

if __name__ == "__main__":
    index = generate_many()
    if index is not None and int(os.environ.get("RANK", os.environ.get("LOCAL_RANK", "0"))) == 0:
        print(f"{index['n_done']} / {index['n_requests']} requests done ({index['n_feasible']} feasible) "
              f"in {len(index['shards'])} shards")

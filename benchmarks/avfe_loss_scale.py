"""The scale of lambda_geo at which the L_geo term of L_AVFE = L_RF + lambda_geo m(sigma) L_geo (paper Eq. 3) is as
large as the L_RF term, measured on a trained AVFE (issue 28: the L_geo row needs a sweep around it).

    python benchmarks/avfe_loss_scale.py runs/avfe/checkpoints/last.ckpt [--batches 8] [--batch-size 16]

Both terms of ``AVFEModule.avfe_loss`` on random training windows of the embedded data (32 x 64 frames, the
checkpoint's horizons of ``configs/avfe.yaml``): L_RF at sigma from the paper's schedule, and L_geo of a sequence
inside the gate (sigma 0.45). Prints L_RF, the gated sequence's L_geo, the gate's share under the schedule and the
lambda_geo where lambda * share * L_geo = L_RF.
"""

from __future__ import annotations

import argparse
import statistics

import torch
from roxdrive.datamodules import DrivingDataModule
from roxdrive.datamodules.driving import collate

from roxdrive.avfe import AVFE
from roxdrive.flow import geo_gate, sample_sigma
from roxdrive.stages.avfe import AVFEModule


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--batches", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=16)
    args = parser.parse_args()
    torch.set_num_threads(1)
    avfe = AVFE.from_checkpoint(args.checkpoint)
    module = AVFEModule(avfe.model, horizons_s=[0.5, 1.0, 2.0, 4.0])
    module.avfe = avfe
    h, w = avfe.image_size
    dm = DrivingDataModule(task="inverse_dynamics", image_height=h, image_width=w, num_workers=0, cache_frames=True,
                           scene_cache=64)
    dataset = dm.train_dataset
    torch.manual_seed(0)
    rf, geo = [], []
    with torch.no_grad():
        for _ in range(args.batches):
            batch = collate([dataset[i] for i in torch.randint(len(dataset), (args.batch_size,)).tolist()])
            eps = torch.randn_like(batch.tokens)
            rf.append(float(module.avfe_loss(batch.frames, batch.tokens, eps, sample_sigma(args.batch_size, 10.0))
                            ["loss_rf"]))
            inside = torch.full((args.batch_size,), 0.45)
            geo.append(float(module.avfe_loss(batch.frames, batch.tokens, eps, inside)["loss_geo"]))
    share = float(geo_gate(sample_sigma(100_000, 10.0, generator=torch.Generator().manual_seed(0)), 0.2, 0.7).mean())
    loss_rf, loss_geo = statistics.mean(rf), statistics.mean(geo)
    print(f"L_RF {loss_rf:.4f}; L_geo of a gated sequence {loss_geo:.4f}; gate share {share:.3f}; "
          f"lambda_geo where lambda * share * L_geo = L_RF: {loss_rf / (share * loss_geo):.3g}")


if __name__ == "__main__":
    main()

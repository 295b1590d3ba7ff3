"""The PixOrNet+OpNet checkpoint that ships in pixorjax/assets/demo_model (``make demo``).

Takes a run folder of the default scene (by default the one that
``experiments/train_sweep.py scenes`` trains: experiments/runs/scene_tooth, 10 minutes of
training with the default settings), checks it against the scene as the demo builds it
(volume digest, default palette, samples per ray, step 1, alignment "first") and writes
its parameters, config and training history without the optimizer state (the folder is
about 0.8 MB), atomically. ``--train-minutes M`` trains such a run first.

  .venv/bin/python experiments/train_sweep.py scenes   # or: --train-minutes 10 below
  .venv/bin/python experiments/make_demo_model.py [--run DIR] [--train-minutes M]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pixorjax as pj
from pixorjax.cli.demo import DEMO_MODEL, DemoConfig
from pixorjax.nets.params import param_count
from pixorjax.train import checkpoints, runs
from pixorjax.train.pixornet import TrainConfig

ROOT = Path(__file__).resolve().parent


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, default=ROOT / "runs" / "scene_tooth",
                    help="run folder of the default scene (default experiments/runs/scene_tooth)")
    ap.add_argument("--train-minutes", type=float, default=None,
                    help="train the run folder first, with this budget")
    ap.add_argument("--out", type=Path, default=DEMO_MODEL)
    args = ap.parse_args(argv)
    cfg = DemoConfig()
    volume = pj.load_volume(cfg.scene)
    palette = pj.default_palette(volume, cfg.groups)
    if args.train_minutes is not None:
        runs.train_volume(volume, args.run, net=runs.NetSpec(palette=palette),
                          cfg=TrainConfig(max_time_s=60 * args.train_minutes))
    meta = checkpoints.scene_metadata(volume, palette, cfg.step)
    model, conf = checkpoints.load_checkpoint(args.run / "checkpoint", meta)  # refuses a mismatch
    mcfg = dataclasses.replace(model.cfg)
    tcfg = TrainConfig(**conf["train"])
    out = checkpoints.save_checkpoint(args.out, model, mcfg, tcfg, conf["scene"], conf["history"])
    hist = conf["history"]
    print(f"{out}: {param_count(model):,} parameters, {len(hist)} epochs, "
          f"{hist[-1]['seconds']:.0f} s of training, best validation MSE "
          f"{min(h['val_loss'] for h in hist):.3e}")


if __name__ == "__main__":
    main()

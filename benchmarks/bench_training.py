"""Mask R-CNN training speed: torchvision's CPU RoIAlign against the separable one (learn/roi_pool.py).

Run: ``.venv/bin/python benchmarks/bench_training.py [--scenes 6] [--iters 12] [--rounds 3] [--threads 2]``

Generates `--scenes` `default` training scenes (synthetic, 1536x1024 windows
at full pixel scale, seed 5000, as the shipped model's data), cuts the
shipped recipe's batches from them (4 augmented 256 px crops each, the same
batches for both), and prints, all measured in this run:

1. the time of one training step of the `lite` model (forward, backward,
   AdamW step; median over `--rounds` rounds of `--iters` steps, the two
   poolings taking turns, each round from the same random weights), and the
   RoIAlign calls alone (forward and backward on the box head's and the mask
   head's shapes), with ratios against torchvision's;
2. how far apart they are: the losses and the gradients of one step from the
   same weights and batch (largest relative difference over the parameters).
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
from pathlib import Path

import numpy as np


def _step_ms(model, opt, batches) -> list[float]:
    ts = []
    for batch in batches:
        t = time.perf_counter()
        losses = model([b[0] for b in batch], [b[1] for b in batch])
        loss = sum(losses.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        ts.append(1e3 * (time.perf_counter() - t))
    return ts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--iters", type=int, default=12, help="training steps per round (the first is not timed)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    import torch
    from torchvision.ops import roi_align

    from pestloc.learn.crops import ProposalConfig
    from pestloc.learn.data import load_coco
    from pestloc.learn.model import ModelConfig, build_model
    from pestloc.learn.roi_pool import roi_align_separable, set_separable
    from pestloc.learn.train import CropSampler
    from pestloc.synthetic import PRESETS
    from pestloc.synthetic.dataset import write_dataset

    torch.set_num_threads(args.threads)
    cfg = ModelConfig()
    with tempfile.TemporaryDirectory() as tmp:
        write_dataset(Path(tmp), n_scenes=args.scenes, seed=5000, config=PRESETS["default"],
                      roi=(768, 512, 1536, 1024), progress=False, right=False)
        sampler = CropSampler(load_coco(Path(tmp) / "coco_left.json"), cfg,
                              proposals=ProposalConfig(rescue_cores=False))
    rng = np.random.default_rng(0)
    batches = [[sampler.crop(int(k), rng) for k in rng.integers(0, len(sampler), 4)] for _ in range(args.iters)]
    torch.manual_seed(0)
    init = build_model(cfg).state_dict()

    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.rounds):
        for on in (False, True):
            torch.manual_seed(0)
            model = build_model(cfg)
            model.load_state_dict(init)
            model.train()
            set_separable(model, on)
            opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=2e-3, weight_decay=1e-4)
            times[on] += _step_ms(model, opt, batches)[1:]

    # RoIAlign alone, on the shapes of one training step: 4 crops of 256 px, the stride-8 map (48 channels),
    # the box head's 4 x 128 sampled regions to 7x7 and the mask head's ~4 x 16 positives to 28x28.
    g = torch.Generator().manual_seed(1)
    feat = torch.randn(4, 48, 32, 32, generator=g, requires_grad=True)

    def boxes(n):
        xy = torch.rand(n, 2, generator=g) * 200
        wh = 8 + torch.rand(n, 2, generator=g) * 120
        idx = torch.randint(0, 4, (n, 1), generator=g).float()
        return torch.cat([idx, xy, xy + wh], 1)

    op_rows = []
    for name, rois, size in (("box head, 512 regions -> 7x7", boxes(512), 7), ("mask head, 64 regions -> 28x28",
                                                                              boxes(64), 28)):
        res = {}
        for label, fn in (("torchvision", roi_align), ("separable", roi_align_separable)):
            def once():
                out = fn(feat, rois, (size, size), 0.125, 2, False)
                out.backward(torch.ones_like(out))
            once()
            ts = []
            for _ in range(15):
                t = time.perf_counter()
                once()
                ts.append(1e3 * (time.perf_counter() - t))
            res[label] = float(np.median(ts))
        op_rows.append((name, res["torchvision"], res["separable"]))

    # The same step from the same weights: losses and gradients.
    grads, losses = {}, {}
    for on in (False, True):
        torch.manual_seed(0)
        model = build_model(cfg)
        model.load_state_dict(copy.deepcopy(init))
        model.train()
        set_separable(model, on)
        ls = model([b[0] for b in batches[0]], [b[1] for b in batches[0]])
        sum(ls.values()).backward()
        losses[on] = {k: float(v.detach()) for k, v in ls.items()}
        grads[on] = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    rel = max(float((grads[False][n] - grads[True][n]).norm() / (grads[False][n].norm() + 1e-12))
              for n in grads[False])
    dloss = max(abs(losses[False][k] - losses[True][k]) for k in losses[False])

    tv, sp = float(np.median(times[False])), float(np.median(times[True]))
    print(f"`lite` Mask R-CNN training step, batch of 4 crops of 256 px, {args.threads} threads, "
          f"{len(times[True])} steps each (median), {args.scenes} generator scenes (synthetic)\n")
    print("| RoIAlign in training | ms per step | vs torchvision |")
    print("|---|---|---|")
    print(f"| torchvision (`torchvision.ops.roi_align`) | {tv:.0f} | 1.00 |")
    print(f"| separable (`pestloc.learn.roi_pool`, the default) | {sp:.0f} | {sp / tv:.2f} |")
    print("\n| RoIAlign call, forward + backward | torchvision ms | separable ms | ratio |")
    print("|---|---|---|---|")
    for name, a, b in op_rows:
        print(f"| {name} | {a:.1f} | {b:.1f} | {b / a:.2f} |")
    print(f"\nSame weights, same batch: largest loss difference {dloss:.2e}, "
          f"largest relative gradient difference over the parameters {rel:.2e}")


if __name__ == "__main__":
    main()

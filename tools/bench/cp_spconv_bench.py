#!/usr/bin/env python3
"""CPU speed anchor: the CenterPoint smoke model (experiments/centerpoint_smoke.toml shapes) in PyTorch +
spconv 2.3.8, on the same accumulated radar keyframes as vx_spconv_bench.py (beside this file; its data
loading, voxelization, sparse blocks and timing loops are imported from it).

Setup (PyPI only; torch from the default index is the CUDA build, ~5 GB, runs on CPU):
    python3 -m venv VENV && VENV/bin/pip install torch numpy spconv==2.3.8 pypcd4
Run:
    VENV/bin/python cp_spconv_bench.py DATAROOT [--keyframes 4] [--reps 5] [--warmup 2] \
        [--threads 1,2] [--train-threads 2]

Input: as vx_spconv_bench.py (voxels 0.4 x 0.4 x 0.25 m, grid z,y,x = 32 x 256 x 256, mean VFE).
Model (OpenPCDet VoxelResBackBone8x + HeightCompression + BaseBEVBackbone + CenterHead, the Rust
`CenterPoint` with the smoke config): subm(6->16)+BN+ReLU; stage 1 SparseBasicBlock(16); stages 2..4
SparseConv3d(k3, s2, padding (1,1,1), (1,1,1), (0,1,1))+BN+ReLU then SparseBasicBlock, channels
[16,32,32,64]; conv_out SparseConv3d(64,64,(3,1,1),stride (2,1,1),padding 0)+BN+ReLU (z 32 -> 16 -> 8 -> 3
-> 1); .dense() viewed as [B, C*D, H, W] = [B, 64, 32, 32]; BEV backbone layer_nums [1,1], strides
[1,2], filters [64,128], upsample strides [1,2] to [64,64] (ConvTranspose2d k=s, no bias)+BN+ReLU,
concatenated (128); shared Conv2d(128,32,3,p1,bias)+BN+ReLU; 6 class groups [1,2,2,2,3,2], each output
(hm, center 2, z 1, dim 3, rot 2, vel 2) Conv2d(32,32,3,p1,bias)+BN+ReLU then Conv2d(32,out,3,p1,bias)
(hm bias -2.19). BN eps 1e-3, momentum 0.1.
Timing: as vx_spconv_bench.py (eval + no_grad forward per keyframe; training step = forward + sum of
all outputs + backward + Adam at batch 2).
"""
import argparse, json, os, sys

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import vx_spconv_bench as vx  # noqa: E402  (same data, blocks and timing)
from vx_spconv_bench import spconv_pt, bn, cbr, BasicBlock  # noqa: E402

CHANNELS = [16, 32, 32, 64]
Z_PAD = [1, 1, 1, 0]
LAYER_NUMS, LAYER_STRIDES, FILTERS = [1, 1], [1, 2], [64, 128]
UP_STRIDES, UP_FILTERS = [1, 2], [64, 64]
HEAD_CH = 32


def bn2d(c): return nn.BatchNorm2d(c, eps=vx.BN_EPS, momentum=vx.BN_MOM)


def dcbr(cin, cout, stride=1, bias=False):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=bias), bn2d(cout), nn.ReLU())


class CenterPointSmoke(nn.Module):
    def __init__(self):
        super().__init__()
        ch = CHANNELS
        self.input = cbr(spconv_pt.SubMConv3d(6, ch[0], 3, padding=1, bias=False, indice_key="subm1"), ch[0])
        stages = [spconv_pt.SparseSequential(BasicBlock(ch[0], "res1"))]
        for i in range(1, len(ch)):
            stages.append(spconv_pt.SparseSequential(
                cbr(spconv_pt.SparseConv3d(ch[i - 1], ch[i], 3, stride=2, padding=(Z_PAD[i], 1, 1), bias=False,
                                           indice_key=f"spconv{i + 1}"), ch[i]),
                BasicBlock(ch[i], f"res{i + 1}")))
        self.stages = nn.ModuleList(stages)
        self.conv_out = cbr(spconv_pt.SparseConv3d(ch[-1], ch[-1], (3, 1, 1), stride=(2, 1, 1), padding=0,
                                                   bias=False, indice_key="spconv_down2"), ch[-1])
        blocks, ups, cin = [], [], ch[-1]  # depth 1 after conv_out: C * D = 64
        for i, n in enumerate(LAYER_NUMS):
            f = FILTERS[i]
            blocks.append(nn.Sequential(dcbr(cin, f, LAYER_STRIDES[i]), *[dcbr(f, f) for _ in range(n)]))
            us = UP_STRIDES[i]
            ups.append(nn.Sequential(nn.ConvTranspose2d(f, UP_FILTERS[i], us, stride=us, bias=False),
                                     bn2d(UP_FILTERS[i]), nn.ReLU()))
            cin = f
        self.blocks, self.ups = nn.ModuleList(blocks), nn.ModuleList(ups)
        self.shared = dcbr(sum(UP_FILTERS), HEAD_CH, bias=True)
        heads = []
        for n in vx.GROUPS:
            outs = nn.ModuleDict()
            for name, o in [("hm", n)] + vx.REG:
                last = nn.Conv2d(HEAD_CH, o, 3, padding=1, bias=True)
                if name == "hm":
                    nn.init.constant_(last.bias, -2.19)
                outs[name] = nn.Sequential(dcbr(HEAD_CH, HEAD_CH, bias=True), last)
            heads.append(outs)
        self.heads = nn.ModuleList(heads)

    def forward(self, x):
        x = self.input(x)
        sites = []
        for s in self.stages:
            x = s(x); sites.append(x.features.shape[0])
        x = self.conv_out(x)
        d = x.dense()  # [B, C, D, H, W]
        b, c, dd, h, w = d.shape
        x = d.view(b, c * dd, h, w)
        ups = []
        for blk, up in zip(self.blocks, self.ups):
            x = blk(x); ups.append(up(x))
        x = self.shared(torch.cat(ups, 1))
        preds = [{k: h(x) for k, h in g.items()} for g in self.heads]
        return x, preds, sites


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("root"); ap.add_argument("--keyframes", type=int, default=4)
    ap.add_argument("--scene", type=int, default=1,
                    help="index in scene.json (bars-synth: 0 = city, ~20k pts/keyframe; 1 = highway, ~44k)")
    ap.add_argument("--reps", type=int, default=5); ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", default="1,2"); ap.add_argument("--train-threads", default="2")
    a = ap.parse_args()
    print(f"torch {torch.__version__}, spconv {vx.spconv.__version__}, cuda available {torch.cuda.is_available()}, "
          f"uptime: {os.popen('uptime').read().strip()}")
    samples, sd, calib, poses, chan = vx.load_tables(a.root)
    by_tok = {r["token"]: r for r in samples}
    order = []
    scenes = json.load(open(os.path.join(a.root, "v1.2-mini", "scene.json")))
    for sc in scenes[a.scene:] + scenes[:a.scene]:
        t = sc["first_sample_token"]
        while t:
            order.append(by_tok[t]); t = by_tok[t]["next"]
    vox = []
    for s in order[:a.keyframes]:
        pts, nsw = vx.accumulate(a.root, s, sd, calib, poses, chan)
        c, f, nin = vx.voxelize(pts)
        vox.append((c, f))
        print(f"keyframe {s['timestamp']}: sweeps {nsw}, points {len(pts)} (in range {nin}), voxels {len(c)}")

    torch.manual_seed(0)
    model = CenterPointSmoke()
    print(f"params {sum(p.numel() for p in model.parameters())}")
    inputs = [vx.make_input([v]) for v in vox]
    model.eval()
    with torch.no_grad():
        bev, preds, sites = model(vx.sparse(*inputs[0], 1))
    print(f"keyframe 0 sites per stage {sites}, BEV map {list(bev.shape)}, head outputs "
          f"{sum(len(g) for g in preds)}")
    import time
    for nt in [int(t) for t in a.threads.split(",")]:
        torch.set_num_threads(nt)
        times, cpu = [], []
        with torch.no_grad():
            for rep in range(a.warmup + a.reps):
                for feats, coords in inputs:
                    t0, c0 = time.perf_counter(), time.process_time()
                    model(vx.sparse(feats, coords, 1))
                    dt = (time.perf_counter() - t0) * 1e3
                    if rep >= a.warmup:
                        times.append(dt); cpu.append((time.process_time() - c0) * 1e3)
        print(f"forward threads={nt}: median {np.median(times):.1f} ms (min {min(times):.1f}, max {max(times):.1f}, "
              f"n={len(times)}); process CPU median {np.median(cpu):.1f} ms; uptime: {os.popen('uptime').read().strip()}")
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    pairs = [vx.make_input(vox[i:i + 2]) for i in range(0, len(vox) - 1, 2)]
    for nt in [int(t) for t in a.train_threads.split(",")]:
        torch.set_num_threads(nt)
        vx.train(model, opt, pairs, a, nt)


if __name__ == "__main__":
    main()

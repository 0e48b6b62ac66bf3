#!/usr/bin/env python3
"""The PyTorch reference of `hyperdet bench gen`: the same conditional UNet built from the same
generator TOML (`[net]`, `[views]`, `[edm]`, `[train]`), layer for layer, timed the same way.

The network (hyperdet-gen/src/unet.rs): a 3 x 3 input convolution of the noisy view and its
condition (2 channels); per level `res_blocks` ADM ResBlocks (GroupNorm, SiLU, 3 x 3 conv; the
embedding's scale-shift on the second GroupNorm, SiLU, dropout, a zero-initialised 3 x 3 conv;
a 1 x 1 skip where the channels change), multi-head self-attention after them at the
configured levels (GroupNorm, 1 x 1 qkv, softmax(q k^T / sqrt(hc)) v, zero-initialised 1 x 1
projection), a strided 3 x 3 downsampling conv between levels; a middle of two ResBlocks
(attention after the first where `mid_attention`); on the way up `res_blocks + 1` ResBlocks per
level on the concatenation with the matching encoder activation, attention as on the way
down, nearest x2 + 3 x 3 conv at the end of every level but the last; GroupNorm, SiLU and a
zero-initialised 3 x 3 conv to one channel. The embedding: ADM's sinusoidal
`[cos(t f_i), sin(t f_i)]` of the noise label over `base_channels`, Linear, SiLU, Linear to
`4 base`, plus a learned per-view vector (or three networks without it, `per_view_networks`).

EDM (Karras et al. 2022) as `hyperdet_gen::edm`: `ln sigma ~ N(P_mean, P_std^2)`,
`D = c_skip x + c_out F(c_in x, ln(sigma) / 4)`, loss `mean(lambda(sigma) (D(y + n) - y)^2)`.
The training step is what `bench gen` times: loss, backward, the global gradient-norm clip,
Adam with decoupled weight decay at the config's `lr`, `beta1`, `beta2`, `weight_decay`,
`grad_clip` (eps 1e-8), and the EMA update (decay 0.999). The evaluation is one denoiser call
of the batch (three views per keyframe) at sigma 1 without gradients. Inputs: random {-1, 1}
views (occupancy 2 % for the target, 1 % for the condition), as `bench gen` draws them.

Before timing, the parameter count is asserted to equal ours: `hyperdet bench gen` run on a
copy of the config at the smallest resolution the net accepts (the count does not depend on
the resolution), `--no-train --no-sample --json`.

    python3 -m venv /tmp/venv-torch && /tmp/venv-torch/bin/pip install torch
    /tmp/venv-torch/bin/python tools/bench/unet_torch_bench.py experiments/gen_mini_edm.toml \
        --threads 1 --reps 5 --warmup 1
    /tmp/venv-torch/bin/python tools/bench/unet_torch_bench.py experiments/gen_paper_edm.toml \
        --params-only

Prints one JSON object (`params`, `eval_ms`, `train_step_ms`, medians over `--reps`).
Exit codes: 0 done, 1 the parameter counts differ, 2 bad arguments or config.
"""

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time

try:
    import tomllib
except ImportError:  # Python < 3.11
    sys.exit("unet_torch_bench.py: needs Python 3.11+ (tomllib)")

VIEWS = 3

# The defaults of hyperdet-gen's UNetConfig / EdmConfig and hyperdet-train's GenTrain.
NET_DEFAULTS = dict(
    base_channels=64,
    channel_mult=[1, 1, 2, 2, 4, 4],
    res_blocks=2,
    attention_levels=[4, 5],
    mid_attention=True,
    head_channels=64,
    groups=32,
    dropout=0.0,
    view_embedding=True,
    per_view_networks=False,
)
EDM_DEFAULTS = dict(sigma_data=0.5, p_mean=-1.2, p_std=1.2)
TRAIN_DEFAULTS = dict(lr=1e-4, weight_decay=0.0, beta1=0.9, beta2=0.999, grad_clip=1.0)


def fail(msg, code=2):
    print(f"unet_torch_bench.py: {msg}", file=sys.stderr)
    sys.exit(code)


def load(path):
    try:
        with open(path, "rb") as f:
            t = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        fail(f"{path}: {e}")
    net = {**NET_DEFAULTS, **t.get("net", {})}
    unknown = set(t.get("net", {})) - set(NET_DEFAULTS)
    if unknown:
        fail(f"{path}: unknown [net] keys {sorted(unknown)}")
    edm = {k: t.get("edm", {}).get(k, v) for k, v in EDM_DEFAULTS.items()}
    train = {k: t.get("train", {}).get(k, v) for k, v in TRAIN_DEFAULTS.items()}
    res = t.get("views", {}).get("resolution")
    if not isinstance(res, int) or res <= 0:
        fail(f"{path}: [views] resolution must be a positive integer")
    if t.get("formulation", "edm") != "edm":
        fail(f"{path}: formulation {t.get('formulation')!r}; this reference is EDM's")
    return t, net, edm, train, res


def build(torch, net_cfg):
    nn = torch.nn
    F = torch.nn.functional
    base = net_cfg["base_channels"]
    mult = net_cfg["channel_mult"]
    groups = net_cfg["groups"]
    emb_ch = 4 * base

    def heads(c):
        return max(c // net_cfg["head_channels"], 1)

    def conv(cin, cout, k, stride=1, zero=False):
        c = nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2)
        if zero:
            nn.init.zeros_(c.weight)
            nn.init.zeros_(c.bias)
        return c

    def norm(c):
        return nn.GroupNorm(groups, c, eps=1e-5)

    class ResBlock(nn.Module):
        def __init__(self, cin, cout):
            super().__init__()
            self.in_norm = norm(cin)
            self.in_conv = conv(cin, cout, 3)
            self.emb = nn.Linear(emb_ch, 2 * cout)
            self.out_norm = norm(cout)
            self.dropout = nn.Dropout(net_cfg["dropout"])
            self.out_conv = conv(cout, cout, 3, zero=True)
            self.skip = conv(cin, cout, 1) if cin != cout else None

        def forward(self, x, emb):
            h = self.in_conv(F.silu(self.in_norm(x)))
            scale, shift = self.emb(F.silu(emb))[:, :, None, None].chunk(2, dim=1)
            h = F.silu(self.out_norm(h) * (1 + scale) + shift)
            h = self.out_conv(self.dropout(h))
            return (self.skip(x) if self.skip is not None else x) + h

    class Attention(nn.Module):
        def __init__(self, c):
            super().__init__()
            self.norm = norm(c)
            self.qkv = conv(c, 3 * c, 1)
            self.proj = conv(c, c, 1, zero=True)
            self.heads = heads(c)

        def forward(self, x):
            b, c, h, w = x.shape
            t, hc = h * w, c // self.heads
            qkv = self.qkv(self.norm(x)).reshape(b, 3, self.heads, hc, t)
            q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
            att = torch.softmax(q.transpose(2, 3) @ k / math.sqrt(hc), dim=3)
            out = (v @ att.transpose(2, 3)).reshape(b, c, h, w)
            return x + self.proj(out)

    class Block(nn.Module):
        def __init__(self, res=None, attn=None, down=None, up=None):
            super().__init__()
            self.res, self.attn, self.down, self.up = res, attn, down, up

        def forward(self, x, emb):
            if self.res is not None:
                x = self.res(x, emb)
            if self.attn is not None:
                x = self.attn(x)
            if self.down is not None:
                x = self.down(x)
            if self.up is not None:
                x = self.up(F.interpolate(x, scale_factor=2, mode="nearest"))
            return x

    class UNet(nn.Module):
        def __init__(self, view_embedding):
            super().__init__()
            levels = len(mult)

            def attn(level, c):
                return Attention(c) if level in net_cfg["attention_levels"] else None

            ch = base * mult[0]
            self.conv_in = conv(2, ch, 3)
            skip_ch = [ch]
            down = []
            for level, m in enumerate(mult):
                for _ in range(net_cfg["res_blocks"]):
                    out = base * m
                    down.append(Block(res=ResBlock(ch, out), attn=attn(level, out)))
                    ch = out
                    skip_ch.append(ch)
                if level + 1 < levels:
                    down.append(Block(down=conv(ch, ch, 3, stride=2)))
                    skip_ch.append(ch)
            self.down = nn.ModuleList(down)
            self.mid = nn.ModuleList(
                [
                    Block(
                        res=ResBlock(ch, ch),
                        attn=Attention(ch) if net_cfg["mid_attention"] else None,
                    ),
                    Block(res=ResBlock(ch, ch)),
                ]
            )
            up = []
            for level in reversed(range(levels)):
                for i in range(net_cfg["res_blocks"] + 1):
                    out = base * mult[level]
                    s = skip_ch.pop()
                    last = level > 0 and i == net_cfg["res_blocks"]
                    up.append(
                        Block(
                            res=ResBlock(ch + s, out),
                            attn=attn(level, out),
                            up=conv(out, out, 3) if last else None,
                        )
                    )
                    ch = out
            self.up = nn.ModuleList(up)
            self.time_fc1 = nn.Linear(base, emb_ch)
            self.time_fc2 = nn.Linear(emb_ch, emb_ch)
            # Like a fresh nn.Embedding: N(0, 1) rows.
            self.view_emb = nn.Parameter(torch.randn(VIEWS, emb_ch)) if view_embedding else None
            self.out_norm = norm(ch)
            self.out_conv = conv(ch, 1, 3, zero=True)
            half = base // 2
            freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64) / half)
            self.register_buffer("freqs", freqs.float(), persistent=False)

        def forward(self, x, cond, noise, views):
            arg = noise[:, None] * self.freqs[None, :]
            e = self.time_fc2(F.silu(self.time_fc1(torch.cat([arg.cos(), arg.sin()], dim=1))))
            if self.view_emb is not None:
                e = e + self.view_emb[views]
            h = self.conv_in(torch.cat([x, cond], dim=1))
            skips = [h]
            for b in self.down:
                h = b(h, e)
                skips.append(h)
            for b in self.mid:
                h = b(h, e)
            for b in self.up:
                h = b(torch.cat([h, skips.pop()], dim=1), e)
            return self.out_conv(F.silu(self.out_norm(h)))

    class ViewNets(nn.Module):
        def __init__(self):
            super().__init__()
            if net_cfg["per_view_networks"]:
                self.nets = nn.ModuleList([UNet(False) for _ in range(VIEWS)])
            else:
                self.nets = nn.ModuleList([UNet(net_cfg["view_embedding"])])

        def forward(self, x, cond, noise, views):
            if len(self.nets) == 1:
                return self.nets[0](x, cond, noise, views)
            out = torch.empty_like(x)
            for v, net in enumerate(self.nets):
                rows = (views == v).nonzero(as_tuple=True)[0]
                if rows.numel():
                    out[rows] = net(x[rows], cond[rows], noise[rows], views[rows])
            return out

    return ViewNets()


def our_params(hyperdet, config_text, multiple):
    """The parameter count `hyperdet bench gen` reports for the config at `multiple` px."""
    lines = []
    in_views = False
    for line in config_text.splitlines():
        s = line.strip()
        if s.startswith("["):
            in_views = s == "[views]"
        if in_views and s.startswith("resolution"):
            line = f"resolution = {multiple}"
        lines.append(line)
    if tomllib.loads("\n".join(lines))["views"]["resolution"] != multiple:
        fail("could not set [views] resolution in the config copy")
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "config.toml")
        with open(p, "w") as f:
            f.write("\n".join(lines) + "\n")
        cmd = [hyperdet, "bench", "gen", p, "--batch", "1", "--reps", "1", "--no-train",
               "--no-sample", "--json"]
        r = subprocess.run(cmd, capture_output=True, text=True,
                           env={**os.environ, "RAYON_NUM_THREADS": "1"})
        if r.returncode != 0:
            fail(f"{' '.join(cmd)} failed: {r.stderr.strip().splitlines()[-1:]}")
        return json.loads(r.stdout)["params"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="generator TOML (experiments/gen_*_edm.toml)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions (median)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed repetitions first")
    ap.add_argument("--batch", type=int, default=1, help="keyframes (three views each)")
    ap.add_argument("--forward-only", action="store_true", help="time the evaluation only")
    ap.add_argument("--params-only", action="store_true",
                    help="assert the parameter count and exit")
    ap.add_argument("--hyperdet", default="target/release/hyperdet",
                    help="our binary, for the parameter count")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if a.threads < 1 or a.reps < 1 or a.warmup < 0 or a.batch < 1:
        fail("--threads, --reps and --batch must be positive, --warmup non-negative")
    _, net_cfg, edm, train, res = load(a.config)
    with open(a.config) as f:
        text = f.read()
    multiple = 1 << (len(net_cfg["channel_mult"]) - 1)
    if res % multiple:
        fail(f"{a.config}: resolution {res} is not a multiple of {multiple}")

    import torch

    torch.set_num_threads(a.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(a.seed)
    model = build(torch, net_cfg)
    params = sum(p.numel() for p in model.parameters())
    ours = our_params(a.hyperdet, text, multiple)
    if params != ours:
        fail(f"parameter count {params:,} differs from ours {ours:,}", code=1)
    result = dict(config=a.config, params=params, resolution=res, keyframes=a.batch,
                  threads=a.threads, torch=torch.__version__)
    if a.params_only:
        print(json.dumps(result))
        return

    k = a.batch
    n = 3 * k
    g = torch.Generator().manual_seed(a.seed)

    def occ(p):
        return torch.where(torch.rand(n, 1, res, res, generator=g) < p, 1.0, -1.0)

    x0, cond = occ(0.02), occ(0.01)
    views = torch.arange(n) % 3
    sd = edm["sigma_data"]

    def denoise(net, x, sigma):
        s = sigma[:, None, None, None]
        c_skip = sd**2 / (s**2 + sd**2)
        c_out = s * sd / (s**2 + sd**2).sqrt()
        c_in = 1 / (s**2 + sd**2).sqrt()
        return c_skip * x + c_out * net(c_in * x, cond, sigma.log() / 4, views)

    def timed(f):
        for _ in range(a.warmup):
            f()
        ms = []
        for _ in range(a.reps):
            t = time.perf_counter()
            f()
            ms.append((time.perf_counter() - t) * 1e3)
        return statistics.median(ms), ms

    ema = build(torch, net_cfg)
    ema.load_state_dict(model.state_dict())
    ema.eval()
    for p in ema.parameters():
        p.requires_grad_(False)

    def evaluate():
        with torch.no_grad():
            denoise(ema, x0, torch.ones(n))

    result["eval_ms"], result["eval_runs_ms"] = timed(evaluate)

    if not a.forward_only:
        opt = torch.optim.AdamW(model.parameters(), lr=train["lr"],
                                betas=(train["beta1"], train["beta2"]), eps=1e-8,
                                weight_decay=train["weight_decay"])
        model.train()

        def step():
            sigma = torch.exp(torch.randn(n, generator=g, dtype=torch.float64) * edm["p_std"]
                              + edm["p_mean"]).float()
            noise = torch.randn(x0.shape, generator=g)
            s = sigma[:, None, None, None]
            weight = (s**2 + sd**2) / (s * sd) ** 2
            d = denoise(model, x0 + noise * s, sigma)
            loss = (weight * (d - x0) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), train["grad_clip"])
            opt.step()
            with torch.no_grad():
                for pe, pm in zip(ema.parameters(), model.parameters()):
                    pe.mul_(0.999).add_(pm, alpha=0.001)
            if not math.isfinite(loss.item()):
                fail("the loss is not finite", code=1)

        result["train_step_ms"], result["train_runs_ms"] = timed(step)
    print(json.dumps(result))


if __name__ == "__main__":
    main()

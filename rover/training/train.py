#!/usr/bin/env python3
"""System 1: a small NoMaD-style diffusion navigation policy, trained on expert drives.

Subcommands (see rover/training/README.md for the full recipe):

  train   train (or continue training) a model on drive directories written by gen-drives
  export  ONNX export of a checkpoint (encoder, noise predictor, distance head) + fixtures,
          then optimize_onnx.py's rewrite of noise_pred.onnx (unless --no-optimize),
          split_encoder.py's split of encoder.onnx and split_condition.py's of the
          rewritten noise_pred.onnx
  curve   training-curve picture of one or more runs

Everything is seeded; CPU only; torch.set_num_threads(2).

Model (NoMaD scaled down, constants in CONFIG below and in model.json next to the ONNX):
  - per-frame CNN encoder over the context (3 past frames + current, 64x64 RGB) -> 128-d
    tokens; goal encoder (same architecture, 6 input channels) over (current, goal)
    stacked; learned positional embeddings;
  - 2-layer pre-norm transformer (d=128, 4 heads, feed-forward 256) over the 5 tokens; the
    goal token is removed from attention (additive -1e4 key bias) and from the average
    pooling when the goal is masked (exploration mode; probability 0.5 in training);
    latent = mean of the remaining output tokens after a final LayerNorm;
  - 1-D conditional U-Net noise predictor over the 8 x 2 normalised deltas (down dims
    [16, 32, 64], kernel 3, GroupNorm 8 groups, Mish), FiLM (scale and bias) from
    [sinusoidal step embedding -> MLP, latent] through one shared projection;
  - DDPM, squaredcos_cap_v2, T = 10, epsilon prediction, clip_sample to [-1, 1];
  - temporal-distance head latent -> 64 -> 16 -> 1 (steps of 0.25 s, 0..20).
Waypoints are normalised SYMMETRICALLY (u = delta / SCALE, SCALE = 0.4 m per unit on
both axes, no offset, so u = 0 is standing still), as rover::diffusion::ActionSpace.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

CONFIG = {
    "image_size": 64,
    "context": 4,  # 3 past frames + current
    "horizon": 8,
    "scale_m": 0.4,  # metres per normalised unit, both axes (u = delta / scale)
    "steps": 10,  # DDPM steps, training and inference
    "cosine_offset": 0.008,
    "max_beta": 0.999,
    "clip_sample": 1.0,
    "latent_dim": 128,
    "heads": 4,
    "layers": 2,
    "ff_dim": 256,
    "unet_dims": [16, 32, 64],
    "unet_kernel": 3,
    "unet_groups": 8,
    "step_embed_dim": 32,
    "film_dim": 64,
    "max_goal_distance": 20,  # steps (frames) ahead a goal is drawn from
    "goal_mask_prob": 0.5,
    "deploy_goal_prob": 0.25,  # goal = the drive's goal image (deploy-like) instead of a future frame
    "dist_weight": 0.5,  # weight of the distance loss, on (steps / 20)^2
    # Recipe v3 (`train --deploy-distance-label`): deploy-like goals (the drive's goal image)
    # are labelled with the frames left until the drive reached its goal, capped at
    # max_goal_distance, so the head the rover's arrival rule reads is trained on the goals
    # it is given. Off (the shipped models' recipe): they are unlabelled.
    "deploy_distance_label": False,
    "noise_draws": 4,  # noise samples per encoded latent per iteration
}


# ----------------------------------------------------------------------------- schedule
def schedule(cfg=CONFIG):
    """squaredcos_cap_v2 as diffusers / rover::diffusion::schedule (float64)."""
    T = cfg["steps"]

    def abar(s):
        return math.cos((s + cfg["cosine_offset"]) / (1 + cfg["cosine_offset"]) * math.pi / 2) ** 2

    betas = np.array([min(1 - abar((i + 1) / T) / abar(i / T), cfg["max_beta"]) for i in range(T)])
    alphas = 1 - betas
    abars = np.cumprod(alphas)
    return betas, alphas, abars


def ddpm_sample(noise_fn, n, gen, cfg=CONFIG):
    """Ancestral DDPM sampling with clip_sample, eps prediction (DESIGN.md section 10)."""
    betas, alphas, abars = schedule(cfg)
    H = cfg["horizon"]
    x = torch.randn(n, H, 2, generator=gen)
    for k in reversed(range(cfg["steps"])):
        eps = noise_fn(x, torch.full((n,), float(k)))
        ab = abars[k]
        ab_prev = abars[k - 1] if k > 0 else 1.0
        x0 = ((x - math.sqrt(1 - ab) * eps) / math.sqrt(ab)).clamp(-cfg["clip_sample"], cfg["clip_sample"])
        mean = (math.sqrt(ab_prev) * betas[k] / (1 - ab)) * x0 + (math.sqrt(alphas[k]) * (1 - ab_prev) / (1 - ab)) * x
        if k > 0:
            sigma = math.sqrt(betas[k] * (1 - ab_prev) / (1 - ab))
            x = mean + sigma * torch.randn(n, H, 2, generator=gen)
        else:
            x = mean
    return x


# ----------------------------------------------------------------------------- model
class FrameEncoder(nn.Module):
    """64x64 image(s) -> d: 4 stride-2 convs (16, 32, 64, 128 ch) + GroupNorm + ReLU, flatten, linear."""

    def __init__(self, cin, d):
        super().__init__()
        chans = [16, 32, 64, 128]
        layers = []
        c = cin
        for i, co in enumerate(chans):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c, co, k, 2, k // 2), nn.GroupNorm(min(8, co // 2), co), nn.ReLU()]
            c = co
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Linear(128 * 4 * 4, d)

    def forward(self, x):
        return self.fc(self.conv(x).flatten(1))


class Block(nn.Module):
    """Pre-norm transformer block with an additive key bias (goal masking)."""

    def __init__(self, d, heads, ff):
        super().__init__()
        self.h = heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Linear(ff, d))

    def forward(self, x, bias):
        S, D = x.shape[1], x.shape[2]
        dh = D // self.h
        q, k, v = self.qkv(self.ln1(x)).reshape(-1, S, 3, self.h, dh).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-1, -2) * (1.0 / math.sqrt(dh)) + bias, dim=-1)
        o = (att @ v).transpose(1, 2).reshape(-1, S, D)
        x = x + self.proj(o)
        return x + self.ff(self.ln2(x))


class Encoder(nn.Module):
    """(context frames, goal, goal_mask) -> latent. Images float 0..255, NCHW."""

    def __init__(self, cfg=CONFIG):
        super().__init__()
        d = cfg["latent_dim"]
        self.ctx = cfg["context"]
        self.obs_enc = FrameEncoder(3, d)
        self.goal_enc = FrameEncoder(6, d)
        self.pos = nn.Parameter(torch.zeros(1, self.ctx + 1, d))
        nn.init.normal_(self.pos, std=0.02)
        self.blocks = nn.ModuleList([Block(d, cfg["heads"], cfg["ff_dim"]) for _ in range(cfg["layers"])])
        self.ln = nn.LayerNorm(d)

    def forward(self, obs, goal, goal_mask):
        # obs (B, C, 3, 64, 64), goal (B, 3, 64, 64), goal_mask (B,) 1 = goal masked.
        C = self.ctx
        obs = obs / 127.5 - 1.0
        goal = goal / 127.5 - 1.0
        s = obs.shape[-1]
        tok = self.obs_enc(obs.reshape(-1, 3, s, s)).reshape(-1, C, self.pos.shape[-1])
        g = self.goal_enc(torch.cat([obs[:, -1], goal], dim=1)).unsqueeze(1)
        x = torch.cat([tok, g], dim=1) + self.pos
        m = goal_mask.reshape(-1, 1)
        keep = torch.cat([torch.ones_like(m).expand(-1, C), 1.0 - m], dim=1)  # (B, C+1)
        bias = ((keep - 1.0) * 1e4).reshape(-1, 1, 1, C + 1)
        for b in self.blocks:
            x = b(x, bias)
        x = self.ln(x)
        w = keep.unsqueeze(-1)
        return (x * w).sum(1) / w.sum(1)


class Conv1dBlock(nn.Module):
    def __init__(self, cin, cout, k, groups):
        super().__init__()
        self.b = nn.Sequential(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout), nn.Mish())

    def forward(self, x):
        return self.b(x)


class ResBlock(nn.Module):
    """diffusion_policy's ConditionalResidualBlock1D with FiLM (scale and bias)."""

    def __init__(self, cin, cout, film_dim, k, groups):
        super().__init__()
        self.b0 = Conv1dBlock(cin, cout, k, groups)
        self.b1 = Conv1dBlock(cout, cout, k, groups)
        self.film = nn.Linear(film_dim, 2 * cout)
        self.res = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x, c):
        out = self.b0(x)
        sb = self.film(c).unsqueeze(-1)
        out = out * (1 + sb[:, : self.cout]) + sb[:, self.cout :]
        return self.b1(out) + self.res(x)


class NoisePredictor(nn.Module):
    """1-D conditional U-Net: (sample (N, H, 2), timestep (N,), latent (N, d)) -> eps (N, H, 2)."""

    def __init__(self, cfg=CONFIG):
        super().__init__()
        dims = cfg["unet_dims"]
        k, g = cfg["unet_kernel"], cfg["unet_groups"]
        e = cfg["step_embed_dim"]
        fd = cfg["film_dim"]
        self.e = e
        self.step_mlp = nn.Sequential(nn.Linear(e, 4 * e), nn.Mish(), nn.Linear(4 * e, e))
        self.cond = nn.Sequential(nn.Linear(e + cfg["latent_dim"], fd), nn.Mish())
        in_out = list(zip([2] + dims[:-1], dims))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down.append(
                nn.ModuleList(
                    [ResBlock(a, b, fd, k, g), ResBlock(b, b, fd, k, g), nn.Identity() if last else nn.Conv1d(b, b, 3, 2, 1)]
                )
            )
        self.mid = nn.ModuleList([ResBlock(dims[-1], dims[-1], fd, k, g), ResBlock(dims[-1], dims[-1], fd, k, g)])
        self.up = nn.ModuleList()
        for a, b in reversed(in_out[1:]):
            self.up.append(nn.ModuleList([ResBlock(2 * b, a, fd, k, g), ResBlock(a, a, fd, k, g), nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(dims[0], dims[0], k, g), nn.Conv1d(dims[0], 2, 1))
        freqs = torch.exp(-math.log(10000.0) * torch.arange(e // 2, dtype=torch.float32) / (e // 2 - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, sample, timestep, latent):
        t = timestep.reshape(-1, 1) * self.freqs.reshape(1, -1)
        temb = self.step_mlp(torch.cat([t.sin(), t.cos()], dim=-1))
        c = self.cond(torch.cat([temb, latent], dim=-1))
        x = sample.transpose(1, 2)
        hs = []
        for r0, r1, ds in self.down:
            x = r1(r0(x, c), c)
            hs.append(x)
            x = ds(x)
        for r in self.mid:
            x = r(x, c)
        for r0, r1, us in self.up:
            x = torch.cat([x, hs.pop()], dim=1)
            x = us(r1(r0(x, c), c))
        return self.final(x).transpose(1, 2)


class DistHead(nn.Module):
    def __init__(self, cfg=CONFIG):
        super().__init__()
        d = cfg["latent_dim"]
        self.net = nn.Sequential(nn.Linear(d, 64), nn.ReLU(), nn.Linear(64, 16), nn.ReLU(), nn.Linear(16, 1))

    def forward(self, latent):
        return self.net(latent).squeeze(-1)


class Policy(nn.Module):
    def __init__(self, cfg=CONFIG):
        super().__init__()
        self.encoder = Encoder(cfg)
        self.noise = NoisePredictor(cfg)
        self.dist = DistHead(cfg)


def count_macs(module, *inputs):
    """Multiply-accumulates of one forward call (convs, linears, attention matmuls)."""
    total = [0]
    hooks = []

    def conv_hook(m, inp, out):
        k = m.weight[0].numel()  # cin/groups * kernel
        total[0] += out.numel() * k

    def lin_hook(m, inp, out):
        total[0] += out.numel() * m.in_features

    def block_hook(m, inp, out):
        x = inp[0]
        B, S, D = x.shape
        total[0] += 2 * B * S * S * D  # q k^T and att v

    for m in module.modules():
        if isinstance(m, (nn.Conv1d, nn.Conv2d)):
            hooks.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.ConvTranspose1d):
            hooks.append(m.register_forward_hook(lambda m, i, o: total.__setitem__(0, total[0] + i[0].numel() * m.weight.shape[1] * m.weight.shape[2])))
        elif isinstance(m, nn.Linear):
            hooks.append(m.register_forward_hook(lin_hook))
        elif isinstance(m, Block):
            hooks.append(m.register_forward_hook(block_hook))
    with torch.no_grad():
        module(*inputs)
    for h in hooks:
        h.remove()
    return total[0]


# ----------------------------------------------------------------------------- data
class Drives:
    """All written drives of some gen-drives directories, in memory."""

    def __init__(self, dirs, val_mod=10, val_rem=9):
        imgs, wps, goals, offs, lens, split, names, reached = [], [], [], [], [], [], [], []
        o = 0
        for d in dirs:
            index = json.loads((Path(d) / "index.json").read_text())
            if index.get("format") != "rgd-drives-v1":
                sys.exit(f"{d}: not a gen-drives directory (format {index.get('format')!r})")
            for e in index["drives"]:
                if not e["written"]:
                    continue
                p = Path(d) / e["dir"]
                im = np.load(p / "images.npy")
                wp = np.load(p / "waypoints.npy")
                imgs.append(im)
                wps.append(wp)
                goals.append(np.load(p / "goal_image.npy"))
                offs.append(o)
                lens.append(len(im))
                split.append(e["index"] % val_mod == val_rem)
                names.append(f"{Path(d).name}/{e['dir']}")
                # A learner drive (rover-dagger) may end short of its goal: its frames have
                # no "frames left to arrival" label.
                reached.append(bool(e.get("reached", True)))
                o += len(im)
        if not imgs:
            sys.exit(f"no written drives in {dirs}")
        self.images = torch.from_numpy(np.concatenate(imgs)).permute(0, 3, 1, 2).contiguous()  # (N,3,64,64) u8
        self.goal_images = torch.from_numpy(np.stack(goals)).permute(0, 3, 1, 2).contiguous()
        wp = np.concatenate(wps).astype(np.float32)
        deltas = np.diff(np.concatenate([np.zeros_like(wp[:, :1]), wp], axis=1), axis=1)
        u = deltas / CONFIG["scale_m"]
        self.clipped_fraction = float((np.abs(u) > 1).mean())
        self.actions = torch.from_numpy(np.clip(u, -1, 1))
        self.waypoints = torch.from_numpy(wp)
        self.offs = np.array(offs)
        self.lens = np.array(lens)
        self.val = np.array(split)
        self.reached = np.array(reached)
        self.names = names
        drive_of = np.concatenate([np.full(n, i) for i, n in enumerate(lens)])
        self.drive_of = drive_of
        self.local = np.concatenate([np.arange(n) for n in lens])
        self.train_idx = np.nonzero(~self.val[drive_of])[0]
        self.val_idx = np.nonzero(self.val[drive_of])[0]

    def summary(self):
        return {
            "drives": int(len(self.lens)),
            "frames": int(self.lens.sum()),
            "train_drives": int((~self.val).sum()),
            "val_drives": int(self.val.sum()),
            "train_frames": int(len(self.train_idx)),
            "val_frames": int(len(self.val_idx)),
            "clipped_delta_fraction": self.clipped_fraction,
        }

    def batch(self, idx, rng, deploy_goal_prob=CONFIG["deploy_goal_prob"], mask_prob=CONFIG["goal_mask_prob"]):
        """Context, goal, mask, action, distance label (-1 = none) of frames `idx`."""
        C = CONFIG["context"]
        d = self.drive_of[idx]
        t = self.local[idx]
        o = self.offs[d]
        T = self.lens[d]
        ctx = o[:, None] + np.maximum(t[:, None] - np.arange(C - 1, -1, -1)[None, :], 0)
        obs = self.images[torch.from_numpy(ctx.reshape(-1))].reshape(len(idx), C, 3, 64, 64).float()
        dg = rng.integers(0, CONFIG["max_goal_distance"] + 1, size=len(idx))
        tg = np.minimum(t + dg, T - 1)
        dist = (tg - t).astype(np.float32)
        goal = self.images[torch.from_numpy(o + tg)].float()
        deploy = rng.random(len(idx)) < deploy_goal_prob
        if deploy.any():
            goal[torch.from_numpy(deploy)] = self.goal_images[torch.from_numpy(d[deploy])].float()
            if CONFIG.get("deploy_distance_label", False):
                left = np.minimum(T - 1 - t, CONFIG["max_goal_distance"]).astype(np.float32)
                left[~self.reached[d]] = -1.0
                dist[deploy] = left[deploy]
            else:
                dist[deploy] = -1.0
        mask = (rng.random(len(idx)) < mask_prob).astype(np.float32)
        return obs, goal, torch.from_numpy(mask), self.actions[torch.from_numpy(idx)], torch.from_numpy(dist)


# ----------------------------------------------------------------------------- training
def losses(model, obs, goal, mask, actions, dist, gen, abars_t):
    K = CONFIG["noise_draws"]
    T = CONFIG["steps"]
    z = model.encoder(obs, goal, mask)
    B = z.shape[0]
    zK = z.repeat_interleave(K, 0)
    x0 = actions.repeat_interleave(K, 0)
    k = torch.randint(0, T, (B * K,), generator=gen)
    eps = torch.randn(x0.shape, generator=gen)
    ab = abars_t[k].reshape(-1, 1, 1)
    xk = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
    pred = model.noise(xk, k.float(), zK)
    diff = F.mse_loss(pred, eps)
    valid = (dist >= 0) & (mask < 0.5)
    if valid.any():
        dpred = model.dist(z[valid])
        dl = (((dpred - dist[valid]) / CONFIG["max_goal_distance"]) ** 2).mean()
    else:
        dl = torch.zeros(())
    return diff, dl


@torch.no_grad()
def validate(model, data, seed, n_loss=2048, n_wp=256, samples=8):
    """Held-out figures: noise loss, best-of-N waypoint error, distance-head error."""
    model.eval()
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    _, _, abars = schedule()
    abars_t = torch.tensor(abars, dtype=torch.float32)
    idx = data.val_idx if len(data.val_idx) else data.train_idx
    sel = rng.choice(idx, size=min(n_loss, len(idx)), replace=False)
    tot, dtot, nb = 0.0, 0.0, 0
    dist_err = []
    for i in range(0, len(sel), 256):
        b = sel[i : i + 256]
        obs, goal, mask, act, dist = data.batch(b, rng)
        d, dl = losses(model, obs, goal, mask, act, dist, gen, abars_t)
        tot += float(d) * len(b)
        dtot += float(dl) * len(b)
        nb += len(b)
        # distance head on unmasked future-frame goals
        z = model.encoder(obs, goal, torch.zeros_like(mask))
        ok = dist >= 0
        dist_err.append((model.dist(z[ok]) - dist[ok]).abs().numpy())
    dist_err = np.concatenate(dist_err) if dist_err else np.zeros(1)
    out = {"val_noise_loss": tot / nb, "val_dist_loss": dtot / nb, "dist_mae_steps": float(dist_err.mean())}
    # distance head on the deploy goal image (what the rover's arrival rule reads), against
    # the frames left to the drive's arrival (capped): all frames, and the last 20 frames
    sel = rng.choice(idx, size=min(n_loss, len(idx)), replace=False)
    # (frames of drives that reached their goal: a learner drive may not have)
    sel = sel[data.reached[data.drive_of[sel]]]
    obs, goal, mask, act, _ = data.batch(sel, np.random.default_rng(seed + 2), deploy_goal_prob=1.0, mask_prob=0.0)
    left = np.minimum(data.lens[data.drive_of[sel]] - 1 - data.local[sel], CONFIG["max_goal_distance"]).astype(np.float32)
    est = model.dist(model.encoder(obs, goal, mask)).numpy()
    err = np.abs(est - left)
    near = left < CONFIG["max_goal_distance"]
    out["deploy_dist_mae_steps"] = float(err.mean())
    out["deploy_dist_mae_steps_last20"] = float(err[near].mean()) if near.any() else float("nan")
    # best-of-N waypoint error with the deploy goal image (goal-conditioned) and masked
    sel = rng.choice(idx, size=min(n_wp, len(idx)), replace=False)
    for name, mprob in [("goal", 0.0), ("masked", 1.0)]:
        obs, goal, mask, act, dist = data.batch(sel, np.random.default_rng(seed + 1), deploy_goal_prob=1.0, mask_prob=mprob)
        z = model.encoder(obs, goal, mask)
        zN = z.repeat_interleave(samples, 0)
        u = ddpm_sample(lambda x, k: model.noise(x, k, zN), len(sel) * samples, gen)
        wp = torch.cumsum(u * CONFIG["scale_m"], dim=1).reshape(len(sel), samples, CONFIG["horizon"], 2)
        true = data.waypoints[torch.from_numpy(sel)].unsqueeze(1)
        ade = (wp - true).norm(dim=-1).mean(-1)  # (B, N)
        fde = (wp[:, :, -1] - true[:, :, -1]).norm(dim=-1)
        out[f"best_of_{samples}_ade_m_{name}"] = float(ade.min(1).values.mean())
        out[f"mean_ade_m_{name}"] = float(ade.mean())
        out[f"best_of_{samples}_fde_m_{name}"] = float(fde.min(1).values.mean())
    model.train()
    return out


def train(args):
    torch.set_num_threads(args.threads)
    if args.deploy_distance_label:
        CONFIG["deploy_distance_label"] = True
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Drives(args.data)
    print("data:", json.dumps(data.summary()), flush=True)
    model = Policy()
    history = []
    start_epoch = 0
    if args.init:
        ck = torch.load(args.init, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["ema"])
        history = [dict(h, phase="base") for h in ck.get("history", [])]
        print(f"initialised from {args.init}", flush=True)
    ema = Policy()
    ema.load_state_dict(model.state_dict())
    for p in ema.parameters():
        p.requires_grad_(False)
    params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    steps_per_epoch = max(1, args.epoch_samples // args.batch)
    total_steps = steps_per_epoch * args.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / args.warmup) * 0.5 * (1 + math.cos(math.pi * min(s, total_steps) / total_steps))
    )
    _, _, abars = schedule()
    abars_t = torch.tensor(abars, dtype=torch.float32)
    t0 = time.time()
    deadline = t0 + args.minutes * 60 if args.minutes else float("inf")
    step = 0
    stopped = False
    for epoch in range(start_epoch, args.epochs):
        te = time.time()
        run_d, run_l, n = 0.0, 0.0, 0
        for _ in range(steps_per_epoch):
            b = rng.choice(data.train_idx, size=args.batch, replace=False)
            obs, goal, mask, act, dist = data.batch(b, rng)
            d, dl = losses(model, obs, goal, mask, act, dist, gen, abars_t)
            loss = d + CONFIG["dist_weight"] * dl
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            step += 1
            with torch.no_grad():
                for pe, pm in zip(ema.parameters(), model.parameters()):
                    pe.mul_(args.ema).add_(pm.detach(), alpha=1 - args.ema)
            run_d += d.item()
            run_l += dl.item()
            n += 1
            if step % 50 == 0:
                el = time.time() - t0
                print(f"epoch {epoch} step {step} noise {run_d / n:.4f} dist {run_l / n:.4f} {step * args.batch / el:.0f} samples/s", flush=True)
            if time.time() > deadline or (args.max_steps and step >= args.max_steps):
                stopped = True
                break
        v = validate(ema, data, args.seed + 1000 + epoch)
        rec = {
            "epoch": epoch,
            "step": step,
            "samples": step * args.batch,
            "train_noise_loss": run_d / max(n, 1),
            "train_dist_loss": run_l / max(n, 1),
            "elapsed_s": time.time() - t0,
            "epoch_s": time.time() - te,
            "phase": "finetune" if args.init else "base",
            **v,
        }
        history.append(rec)
        print("val:", json.dumps(rec), flush=True)
        torch.save(
            {
                "model": model.state_dict(),
                "ema": ema.state_dict(),
                "config": CONFIG,
                "history": history,
                "data": data.summary(),
                "data_dirs": [str(d) for d in args.data],
                "params": params,
                "args": vars(args),
            },
            out / "checkpoint.pt",
        )
        (out / "history.json").write_text(json.dumps(history, indent=1))
        if stopped:
            print("step or time budget reached", flush=True)
            break
    print(f"done in {time.time() - t0:.0f} s", flush=True)


# ----------------------------------------------------------------------------- export
class EncoderExport(nn.Module):
    def __init__(self, enc):
        super().__init__()
        self.enc = enc

    def forward(self, obs, goal, goal_mask):
        return self.enc(obs, goal, goal_mask)


def export(args):
    import onnx
    import onnxruntime as ort

    torch.set_num_threads(2)
    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    # model.json records the recipe the checkpoint was trained with
    CONFIG["deploy_distance_label"] = bool(ck.get("config", {}).get("deploy_distance_label", False))
    model = Policy()
    model.load_state_dict(ck["ema"])
    model.eval()
    out = Path(args.out)
    (out / "fixtures").mkdir(parents=True, exist_ok=True)
    C, S, H, D = CONFIG["context"], CONFIG["image_size"], CONFIG["horizon"], CONFIG["latent_dim"]
    obs = torch.rand(2, C, 3, S, S) * 255
    goal = torch.rand(2, 3, S, S) * 255
    mask = torch.tensor([0.0, 1.0])
    x = torch.randn(3, H, 2)
    k = torch.tensor([9.0, 4.0, 0.0])
    lat = torch.randn(3, D)
    files = {
        "encoder": (EncoderExport(model.encoder), (obs, goal, mask), ["obs", "goal", "goal_mask"], ["latent"]),
        "noise_pred": (model.noise, (x, k, lat), ["sample", "timestep", "latent"], ["eps"]),
        "dist": (model.dist, (lat[:2],), ["latent"], ["distance"]),
    }
    for name, (m, inputs, ins, outs) in files.items():
        path = out / f"{name}.onnx"
        torch.onnx.export(
            m,
            inputs,
            str(path),
            input_names=ins,
            output_names=outs,
            dynamic_axes={n: {0: "batch"} for n in ins + outs},
            opset_version=17,
            dynamo=False,
        )
        onnx.checker.check_model(onnx.load(str(path)))
    # Fixtures: real held-out frames when the data are at hand, else the random images.
    gen = torch.Generator().manual_seed(7)
    if args.data:
        data = Drives(args.data)
        rng = np.random.default_rng(7)
        sel = rng.choice(data.val_idx if len(data.val_idx) else data.train_idx, size=3, replace=False)
        fobs, fgoal, _, _, _ = data.batch(sel, rng, deploy_goal_prob=1.0, mask_prob=0.0)
    else:
        fobs, fgoal = torch.rand(3, C, 3, S, S, generator=gen) * 255, torch.rand(3, 3, S, S, generator=gen) * 255
    fobs, fgoal = fobs.round(), fgoal.round()
    fmask = torch.tensor([0.0, 1.0, 0.0])
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = {n: ort.InferenceSession(str(out / f"{n}.onnx"), so, providers=["CPUExecutionProvider"]) for n in files}
    fx = {"obs": fobs.numpy().astype(np.uint8), "goal": fgoal.numpy().astype(np.uint8), "goal_mask": fmask.numpy()}
    latent = sess["encoder"].run(None, {"obs": fobs.numpy(), "goal": fgoal.numpy(), "goal_mask": fmask.numpy()})[0]
    fx["latent"] = latent
    fx["distance"] = sess["dist"].run(None, {"latent": latent})[0]
    n = 8
    fx["sample"] = torch.randn(n, H, 2, generator=gen).numpy()
    fx["timestep"] = np.array([9, 8, 7, 5, 3, 2, 1, 0], dtype=np.float32)
    fx["noise_latent"] = np.repeat(latent[:1], n, axis=0)
    fx["noise_latent"][4:] = latent[1]
    fx["eps"] = sess["noise_pred"].run(None, {"sample": fx["sample"], "timestep": fx["timestep"], "latent": fx["noise_latent"]})[0]
    with torch.no_grad():
        tl = model.encoder(fobs, fgoal, fmask).numpy()
    for key, val in fx.items():
        np.save(out / "fixtures" / f"{key}.npy", val)
    macs_enc = count_macs(model.encoder, fobs[:1], fgoal[:1], fmask[:1])
    macs_noise = count_macs(model.noise, x[:1], k[:1], lat[:1])
    macs_dist = count_macs(model.dist, lat[:1])
    meta = {
        "format": "rgd-policy-v1",
        "name": out.name,
        "config": CONFIG,
        "inputs": {
            "encoder": {"obs": ["batch", C, 3, S, S], "goal": ["batch", 3, S, S], "goal_mask": ["batch"]},
            "noise_pred": {"sample": ["batch", H, 2], "timestep": ["batch"], "latent": ["batch", D]},
            "dist": {"latent": ["batch", D]},
        },
        "outputs": {"encoder": {"latent": ["batch", D]}, "noise_pred": {"eps": ["batch", H, 2]}, "dist": {"distance": ["batch"]}},
        "pixel_range": [0, 255],
        "macs_per_sample": {"encoder": macs_enc, "noise_pred_step": macs_noise, "dist": macs_dist},
        "params": {
            "encoder": sum(p.numel() for p in model.encoder.parameters()),
            "noise_pred": sum(p.numel() for p in model.noise.parameters()),
            "dist": sum(p.numel() for p in model.dist.parameters()),
        },
        "data": ck.get("data"),
        "data_dirs": ck.get("data_dirs"),
        "history": ck.get("history"),
        "torch_vs_onnxruntime_latent_max_abs": float(np.abs(tl - latent).max()),
        "onnxruntime": ort.__version__,
        "torch": torch.__version__,
    }
    (out / "model.json").write_text(json.dumps(meta, indent=1))
    print(json.dumps({k: meta[k] for k in ["macs_per_sample", "params", "torch_vs_onnxruntime_latent_max_abs"]}, indent=1))
    for n_ in files:
        print(n_, os.path.getsize(out / f"{n_}.onnx"), "bytes")
    if not args.no_optimize:
        # The rover ships the rewritten noise predictor (same function, ~6x faster in ONNX
        # Runtime on one thread): optimize_onnx.py checks it against the graph just exported
        # on the fixtures and random inputs (<= 1e-5 abs) and notes it in model.json.
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from optimize_onnx import optimize_dir

        optimize_dir(out)
    # The rover encodes each camera frame once: split_encoder.py cuts encoder.onnx into a
    # per-frame encoder and a head, checks them against it (<= 1e-5 abs) and notes the
    # split in model.json.
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from split_encoder import split_dir

    if not split_dir(out, 1e-5):
        sys.exit("export: the split encoder differs from encoder.onnx")
    if not args.no_optimize:
        # The rover computes a cycle's FiLM parameters in one call: split_condition.py cuts
        # the rewritten noise_pred.onnx into its condition path and the rest, checks that
        # the pair gives its eps bit for bit and notes the split in model.json.
        from split_condition import split_dir as split_condition_dir

        if not split_condition_dir(out):
            sys.exit("export: the split noise predictor differs from noise_pred.onnx")


def curve(args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for label, path in zip(args.labels, args.runs):
        h = json.loads(Path(path).read_text())
        x = np.array([r["samples"] for r in h]) / 1000
        if any(r.get("phase") == "finetune" for r in h):
            base_n = max([r["samples"] for r in h if r.get("phase") == "base"] or [0])
            x = np.array([r["samples"] + (base_n if r.get("phase") == "finetune" else 0) for r in h]) / 1000
        axes[0].plot(x, [r["train_noise_loss"] for r in h], "-", label=f"{label} train")
        axes[0].plot(x, [r["val_noise_loss"] for r in h], "--o", ms=3, label=f"{label} held-out")
        axes[1].plot(x, [r["best_of_8_ade_m_goal"] for r in h], "-o", ms=3, label=f"{label} goal")
        axes[1].plot(x, [r["best_of_8_ade_m_masked"] for r in h], "--o", ms=3, label=f"{label} masked")
        axes[2].plot(x, [r["dist_mae_steps"] for r in h], "-o", ms=3, label=label)
    axes[1].axhline(0.3, color="k", lw=0.8, ls=":", label="waypoint spacing 0.3 m")
    axes[0].set_title("noise (epsilon) MSE")
    axes[1].set_title("held-out best-of-8 waypoint error (m)")
    axes[2].set_title("held-out distance-head MAE (steps)")
    for a in axes:
        a.set_xlabel("training samples (thousands)")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    axes[0].set_yscale("log")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print("wrote", args.out)


@torch.no_grad()
def evaluate(args):
    """Held-out figures of an exported checkpoint, more frames than the per-epoch validation."""
    torch.set_num_threads(2)
    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    model = Policy()
    model.load_state_dict(ck["ema"])
    model.eval()
    data = Drives(args.data)
    res = {"data": data.summary(), "data_dirs": args.data}
    res.update(validate(model, data, args.seed, n_loss=args.frames, n_wp=args.frames, samples=8))
    # per-waypoint best-of-8 error (the sample with the smallest ADE), goal-conditioned
    rng = np.random.default_rng(args.seed + 5)
    gen = torch.Generator().manual_seed(args.seed + 5)
    idx = data.val_idx
    sel = rng.choice(idx, size=min(args.frames, len(idx)), replace=False)
    per, rows = [], []
    for i in range(0, len(sel), 128):
        b = sel[i : i + 128]
        obs, goal, mask, act, dist = data.batch(b, np.random.default_rng(args.seed + i), deploy_goal_prob=1.0, mask_prob=0.0)
        z = model.encoder(obs, goal, mask).repeat_interleave(8, 0)
        u = ddpm_sample(lambda x, k: model.noise(x, k, z), len(b) * 8, gen)
        wp = torch.cumsum(u * CONFIG["scale_m"], dim=1).reshape(len(b), 8, CONFIG["horizon"], 2)
        true = data.waypoints[torch.from_numpy(b)].unsqueeze(1)
        err = (wp - true).norm(dim=-1)  # (B, 8, H)
        best = err.mean(-1).argmin(1)
        per.append(err[torch.arange(len(b)), best].numpy())
        ade = err.mean(-1)
        straight = torch.stack([torch.arange(1, CONFIG["horizon"] + 1) * 0.3, torch.zeros(CONFIG["horizon"])], -1)
        rows.append(
            np.stack(
                [
                    ade.min(1).values.numpy(),
                    ade.mean(1).numpy(),
                    (true[:, 0] - straight).norm(dim=-1).mean(-1).numpy(),
                    true[:, 0, -1, 1].abs().numpy(),
                ],
                -1,
            )
        )
    per = np.concatenate(per)
    rows = np.concatenate(rows)
    res["best_of_8_error_by_waypoint_m"] = [float(v) for v in per.mean(0)]
    # Against the straight-ahead baseline (8 waypoints 0.3 m apart straight ahead), on all
    # frames and on the turning ones (|y| of the expert's last waypoint > 0.3 m).
    turn = rows[:, 3] > 0.3
    for name, m in [("all", np.ones(len(rows), bool)), ("turning", turn)]:
        res[f"frames_{name}"] = int(m.sum())
        res[f"best_of_8_ade_m_{name}"] = float(rows[m, 0].mean()) if m.any() else None
        res[f"single_sample_ade_m_{name}"] = float(rows[m, 1].mean()) if m.any() else None
        res[f"straight_ahead_ade_m_{name}"] = float(rows[m, 2].mean()) if m.any() else None
    res["expert_spacing_m"] = 0.3
    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))


@torch.no_grad()
def figures(args):
    """Held-out frames: current camera frame, goal image, 8 sampled trajectories vs the expert."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    torch.set_num_threads(2)
    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    model = Policy()
    model.load_state_dict(ck["ema"])
    model.eval()
    data = Drives(args.data)
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    sel = rng.choice(data.val_idx, size=args.count, replace=False)
    obs, goal, mask, act, dist = data.batch(sel, np.random.default_rng(args.seed), deploy_goal_prob=1.0, mask_prob=0.0)
    rows = []
    for m in (0.0, 1.0):
        z = model.encoder(obs, goal, torch.full((len(sel),), m)).repeat_interleave(8, 0)
        u = ddpm_sample(lambda x, k: model.noise(x, k, z), len(sel) * 8, gen)
        rows.append(torch.cumsum(u * CONFIG["scale_m"], dim=1).reshape(len(sel), 8, CONFIG["horizon"], 2).numpy())
    true = data.waypoints[torch.from_numpy(sel)].numpy()
    fig, axes = plt.subplots(3, args.count, figsize=(2.6 * args.count, 8))
    for j in range(args.count):
        axes[0, j].imshow(obs[j, -1].permute(1, 2, 0).numpy().astype(np.uint8))
        axes[0, j].set_title(data.names[data.drive_of[sel[j]]].split("/")[-1] + f" t={data.local[sel[j]]}", fontsize=7)
        axes[0, j].axis("off")
        axes[1, j].imshow(goal[j].permute(1, 2, 0).numpy().astype(np.uint8))
        axes[1, j].set_title("goal image", fontsize=7)
        axes[1, j].axis("off")
        a = axes[2, j]
        for s in range(8):
            a.plot(-rows[0][j, s, :, 1], rows[0][j, s, :, 0], "-", color="tab:blue", alpha=0.6, lw=1)
            a.plot(-rows[1][j, s, :, 1], rows[1][j, s, :, 0], "-", color="tab:orange", alpha=0.4, lw=1)
        a.plot(-true[j, :, 1], true[j, :, 0], "k.-", lw=1.5, ms=4)
        a.plot([0], [0], "k^")
        a.set_xlim(-1.5, 1.5)
        a.set_ylim(-0.2, 2.8)
        a.set_aspect("equal")
        a.grid(alpha=0.3)
        a.tick_params(labelsize=6)
    axes[2, 0].set_ylabel("forward (m); blue: goal, orange: masked, black: expert", fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out, dpi=80)
    print("wrote", args.out)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--data", nargs="+", required=True, help="gen-drives output directories")
    t.add_argument("--out", required=True)
    t.add_argument("--init", help="checkpoint to continue from (finetuning)")
    t.add_argument("--epochs", type=int, default=12)
    t.add_argument("--epoch-samples", type=int, default=16384)
    t.add_argument("--batch", type=int, default=64)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--warmup", type=int, default=100)
    t.add_argument("--ema", type=float, default=0.995)
    t.add_argument("--minutes", type=float, default=0.0, help="wall-clock budget (0 = none); not reproducible, prefer --max-steps")
    t.add_argument("--max-steps", type=int, default=0, help="stop after this many optimiser steps (0 = all epochs); the reproducible budget")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2)
    t.add_argument("--deploy-distance-label", action="store_true", help="recipe v3: train the distance head on deploy goals too (frames left to arrival)")
    e = sub.add_parser("export")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--out", required=True)
    e.add_argument("--data", nargs="*", help="drive directories for real fixture frames")
    e.add_argument("--no-optimize", action="store_true", help="keep the plain torch.onnx noise_pred.onnx (skip optimize_onnx.py)")
    c = sub.add_parser("curve")
    c.add_argument("--runs", nargs="+", required=True, help="history.json files")
    c.add_argument("--labels", nargs="+", required=True)
    c.add_argument("--out", required=True)
    v = sub.add_parser("evaluate")
    v.add_argument("--checkpoint", required=True)
    v.add_argument("--data", nargs="+", required=True)
    v.add_argument("--frames", type=int, default=1024)
    v.add_argument("--seed", type=int, default=123)
    v.add_argument("--out")
    f = sub.add_parser("figures")
    f.add_argument("--checkpoint", required=True)
    f.add_argument("--data", nargs="+", required=True)
    f.add_argument("--count", type=int, default=6)
    f.add_argument("--seed", type=int, default=5)
    f.add_argument("--out", required=True)
    a = ap.parse_args()
    {"train": train, "export": export, "curve": curve, "evaluate": evaluate, "figures": figures}[a.cmd](a)


if __name__ == "__main__":
    main()

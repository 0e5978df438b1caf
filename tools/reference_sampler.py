#!/usr/bin/env python3
"""A plain NumPy + ONNX Runtime implementation of the rover's guided DDPM sampler.

The reference the Rust planner is timed against (issue 15, item 3): the same sampler
(squaredcos_cap_v2, K = 10, clip_sample 1, diffusers' DDPM posterior), the same
projection (the paper's Algorithm 1: rejection above t2, projection towards the previous
sample above t1, small-action projection below, the stationary fallback, the same loop
bounds and the same risk-evaluation budget), the same exact c_risk (nearest cell of the
footprint-dilated CVaR map along each segment sampled at half a cell), on the same ONNX
model with one thread. It is written the way a researcher would write it: NumPy per
trajectory, a Python loop over samples where the algorithm is per sample. It is not part
of the rover and nothing in the project depends on its results.

It reads the problems that `plan-reference` (sim/evaluation/src/bin/plan-reference.rs)
recorded, plans each once at the given N and writes per-call times:

    python tools/reference_sampler.py DIR --method projection --n 50 --json out.json

`plan-reference` runs it, interleaved with the Rust planner; run that, not this.
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

RISK_EVALUATION_BUDGET = 20_000


def schedule(steps):
    """diffusers' betas_for_alpha_bar (squaredcos_cap_v2), max beta 0.999."""

    def abar(s):
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = np.array(
        [min(1 - abar((i + 1) / steps) / abar(i / steps), 0.999) for i in range(steps)]
    )
    alphas = 1.0 - betas
    alpha_bars = np.cumprod(alphas)
    return betas, alphas, alpha_bars


def coefficients(k, betas, alphas, alpha_bars):
    abar = alpha_bars[k]
    abar_prev = alpha_bars[k - 1] if k > 0 else 1.0
    sigma = math.sqrt(max(betas[k] * (1 - abar_prev) / (1 - abar), 0.0)) if k > 0 else 0.0
    return dict(
        sqrt_abar=math.sqrt(abar),
        sqrt_1m_abar=math.sqrt(1 - abar),
        x0=math.sqrt(abar_prev) * betas[k] / (1 - abar),
        sample=math.sqrt(alphas[k]) * (1 - abar_prev) / (1 - abar),
        sigma=sigma,
    )


class Risk:
    """Exact c_risk over one problem's dilated map (risk::trajectory::TrajectoryRisk)."""

    def __init__(self, meta, problem, corner, directory):
        n = meta["cells"]
        raw = np.fromfile(directory / problem["map"], dtype="<f4")
        self.d = raw.reshape(n, n)  # [iy, ix]
        self.n = n
        self.res = meta["resolution"]
        self.h = meta["sample_spacing"]
        self.corner = np.array(corner)
        x, y, yaw = problem["pose"]
        self.origin = np.array([x, y])
        self.rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        # Rust's gamma is an f32 (TrajectoryRisk::new); the JSON holds its shortest decimal,
        # which as a double differs from it. During an escape gamma is the start's own risk,
        # so the stationary sample is exactly at the threshold and the rounding decides.
        self.gamma = float(np.float32(problem["gamma"]))
        self.span = 1.5 * n * self.res
        self.max_steps = max(1, math.ceil(self.span / self.h))
        self.scale = np.array(meta["scale"], dtype=np.float32)
        self.evaluations = 0

    def waypoints(self, u):
        return np.cumsum(u.reshape(-1, 2) * self.scale, axis=0)

    def c(self, u, limit=math.inf):
        """c_risk of a normalised sample; stops once a sample exceeds gamma + limit."""
        self.evaluations += 1
        wp = self.waypoints(u).astype(np.float64)
        if not np.all(np.isfinite(wp)):
            return math.inf
        stop = self.gamma + limit
        best = -math.inf
        prev = np.zeros(2)
        for k, p in enumerate(wp):
            length = math.hypot(p[0] - prev[0], p[1] - prev[1])
            if length > self.span:
                return math.inf
            m = min(max(1, math.ceil(length / self.h)), self.max_steps)
            t = np.arange(0 if k == 0 else 1, m + 1) / m
            q = prev + t[:, None] * (p - prev)
            w = self.origin + q @ self.rot.T
            cell = np.floor((w - self.corner) / self.res)
            if np.any(cell < 0) or np.any(cell >= self.n):
                return math.inf
            v = self.d[cell[:, 1].astype(int), cell[:, 0].astype(int)]
            if np.any(np.isnan(v)):
                return math.inf
            best = max(best, float(v.max()))
            if best > stop:
                break
            prev = p
        c = best - self.gamma
        return c if math.isfinite(c) else math.inf


def plan(session, shared, latent, risk, method, n, steps, params, rng, horizon):
    betas, alphas, alpha_bars = schedule(steps)
    d = 2 * horizon
    u = rng.standard_normal((n, d)).astype(np.float32)
    model_s = 0.0
    budget = RISK_EVALUATION_BUDGET + n * steps + 1
    stationary_c = risk.c(np.zeros(d, dtype=np.float32))
    last_c = np.full(n, math.inf)
    lat = latent[None, :] if shared else np.repeat(latent[None, :], n, axis=0)
    for k in reversed(range(steps)):
        t = k + 1
        ts = np.array([k], dtype=np.float32) if shared else np.full(n, k, dtype=np.float32)
        t0 = time.perf_counter()
        (eps,) = session.run(["eps"], {"sample": u.reshape(n, horizon, 2), "timestep": ts, "latent": lat})
        model_s += time.perf_counter() - t0
        eps = eps.reshape(n, d)
        c = coefficients(k, betas, alphas, alpha_bars)
        x0 = np.clip((u - c["sqrt_1m_abar"] * eps) / c["sqrt_abar"], -1.0, 1.0)
        mean = (c["x0"] * x0 + c["sample"] * u).astype(np.float32)
        sigma = c["sigma"]
        if method == "none":
            noise = rng.standard_normal((n, d)).astype(np.float32) if sigma > 0 else 0.0
            u = (mean + sigma * noise).astype(np.float32)
            continue
        nxt = np.empty_like(u)
        for i in range(n):
            out = mean[i] + sigma * rng.standard_normal(d).astype(np.float32)
            ci = risk.c(out, limit=0.0)
            regime = "rejection" if t > params["t2"] else ("previous" if t > params["t1"] else "small")
            while ci > 0:
                if risk.evaluations >= budget:
                    out, ci = np.zeros(d, dtype=np.float32), stationary_c
                    break
                if regime == "rejection":
                    for _ in range(params["max_rejections"] if sigma > 0 else 0):
                        out = mean[i] + sigma * rng.standard_normal(d).astype(np.float32)
                        ci = risk.c(out, limit=0.0)
                        if ci <= 0 or risk.evaluations >= budget:
                            break
                    if ci > 0:
                        regime = "previous"
                    continue
                if regime == "previous":
                    for _ in range(params["max_projection_iters"]):
                        out = (1 - params["a"]) * out + params["a"] * u[i]
                        ci = risk.c(out, limit=0.0)
                        if ci <= 0 or risk.evaluations >= budget:
                            break
                    if ci > 0:
                        regime = "small"
                    continue
                for _ in range(params["max_projection_iters"]):
                    out = (1 - params["a"]) * out
                    ci = risk.c(out, limit=0.0)
                    if ci <= 0 or risk.evaluations >= budget:
                        break
                if ci > 0:
                    out, ci = np.zeros(d, dtype=np.float32), stationary_c
                break
            nxt[i] = out
            last_c[i] = ci
        u = nxt
    if method == "none":
        last_c = np.array([risk.c(u[i]) for i in range(n)])
    safe = float(np.mean(np.isfinite(last_c) & (last_c <= 0)))
    return model_s, safe


def check(directory, meta, problems, session, shared):
    """Exits non-zero unless c_risk and the model agree with the Rust planner's."""
    c = json.loads((directory / "check.json").read_text())
    worst, count = 0.0, 0
    for k, p in enumerate(problems):
        risk = Risk(meta, p, meta["corners"][k], directory)
        for u, want in zip(c["u"][k], c["c_risk"][k]):
            got = risk.c(np.array(u, dtype=np.float32))
            if want is None:
                if math.isfinite(got):
                    sys.exit(f"reference_sampler: problem {k}: c_risk {got}, Rust says infinite")
                continue
            worst = max(worst, abs(got - want))
            count += 1
    if worst > 1e-6:
        sys.exit(f"reference_sampler: c_risk differs from Rust's by up to {worst}")
    h = meta["horizon"]
    x = np.array(c["x"], dtype=np.float32).reshape(-1, h, 2)
    n = x.shape[0]
    latent = np.array(problems[0]["latent"], dtype=np.float32)[None, :]
    lat = latent if shared else np.repeat(latent, n, axis=0)
    ts = np.array([9], dtype=np.float32) if shared else np.full(n, 9, dtype=np.float32)
    (eps,) = session.run(["eps"], {"sample": x, "timestep": ts, "latent": lat})
    err = float(np.max(np.abs(eps.reshape(-1) - np.array(c["eps_k9"], dtype=np.float32))))
    if err > 1e-5:
        sys.exit(f"reference_sampler: the model's eps differs from Rust's by {err}")
    print(f"reference_sampler: c_risk of {count} finite trajectories within {worst:.1e} of Rust's, eps within {err:.1e}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--method", choices=["none", "projection"])
    ap.add_argument("--n", type=int)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--check", action="store_true", help="compare c_risk and the model with check.json and exit")
    a = ap.parse_args()
    if not a.check and (a.method is None or a.n is None or a.json is None):
        sys.exit("reference_sampler: give --check, or --method, --n and --json")
    if not a.check and not 1 <= a.n <= 4096:
        sys.exit(f"reference_sampler: --n must be in 1..=4096, got {a.n}")
    try:
        meta = json.loads((a.dir / "meta.json").read_text())
        problems = json.loads((a.dir / "problems.json").read_text())
    except (OSError, ValueError) as e:
        sys.exit(f"reference_sampler: {a.dir} has no problems recorded by plan-reference: {e}")
    model = Path(meta["model"])
    card = json.loads((model / "model.json").read_text())
    rewritten = card.get("noise_pred_graph", {}).get("rewritten_by", "")
    shared = "v" in rewritten and int(rewritten.rsplit("v", 1)[1]) >= 2
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    session = ort.InferenceSession(str(model / "noise_pred.onnx"), so, providers=["CPUExecutionProvider"])
    if a.check:
        try:
            check(a.dir, meta, problems, session, shared)
        except (KeyError, IndexError, TypeError, ValueError, OSError) as e:
            sys.exit(f"reference_sampler: {a.dir / 'check.json'} is not a check plan-reference wrote: {e!r}")
        return
    params = meta["projection"]  # GuidanceMethod::Projection as serde writes it
    out = {"total_ms": [], "model_ms": [], "safe_fraction": []}
    for k, p in enumerate(problems):
        risk = Risk(meta, p, meta["corners"][k], a.dir)
        rng = np.random.default_rng(a.seed * 1000 + k)
        latent = np.array(p["latent"], dtype=np.float32)
        t0 = time.perf_counter()
        model_s, safe = plan(session, shared, latent, risk, a.method, a.n, meta["steps"], params, rng, meta["horizon"])
        total = time.perf_counter() - t0
        out["total_ms"].append(1e3 * total)
        out["model_ms"].append(1e3 * model_s)
        out["safe_fraction"].append(safe)
    a.json.write_text(json.dumps(out))


if __name__ == "__main__":
    main()

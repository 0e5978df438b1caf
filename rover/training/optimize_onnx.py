"""Rewrite System 1's exported `noise_pred.onnx` into an equivalent graph that ONNX Runtime
runs several times faster on one CPU thread (no retraining; same inputs, outputs, dtypes and
dynamic batch dimension).

Why: torch.onnx exports the 1-D U-Net channel-first, (B, C, L) with L = 8, 4, 2. ORT's CPU
Conv loops over the batch and runs one tiny GEMM per sample, GroupNorm becomes
Reshape/InstanceNormalization/Reshape plus (C, 1)-broadcast Mul/Add, and Mish becomes
Softplus/Tanh/Mul (Softplus alone is a third of the run time). At batch 50 that is ~7 ms
per call unloaded, the planning call needs ~2 ms.

What the rewrite does (the weights are read from the exported graph by the torch parameter
names; the architecture comes from `model.json`'s config, as in train.py's NoisePredictor):

1. Every activation is kept as a 2-D (B, L*C) matrix, one row per sample. Because L is tiny
   and fixed, each Conv1d (kernel 3, padding 1), each 1x1 residual conv, each stride-2
   downsampling conv and each ConvTranspose1d (kernel 4, stride 2) is one dense (L_in*C_in,
   L_out*C_out) matrix with the zero padding built in, so each is a single batched Gemm
   over all B rows (the FLOPs are about those of the convolutions: 0.38 M MACs/sample).
   The skip concatenation is a Concat of two (B, F) matrices, its rows permuted into the
   next matrices.
2. GroupNorm: the group mean is projected out of the conv matrix itself (W <- W (I - P),
   P the group average: exact, it is linear), so only the variance is left: with the
   columns ordered (group, position, channel-in-group), var + eps = (y*y) @ A + eps with A
   the (F, G) group-average matrix, and gamma / sqrt(var + eps) comes back to (B, F) by one
   (G, F) matrix holding gamma: Mul, Gemm, Pow(-0.5), MatMul, then y * that + beta. No
   Reshape, and faster than ORT's InstanceNormalization on (B, G, L*C/G) (`--gn in`).
3. Mish = x tanh(softplus(x)) = x n / (n + 2), n = e^x (e^x + 2), with x clamped to 20
   inside the exponential (above 20, n / (n + 2) is 1 in float32; below, e^2x <= 2.4e17).
4. All twelve FiLM Linear layers are one Gemm on the condition vector whose columns are the
   scales (with the "1 +" in the bias) and biases already expanded to (B, L*C) in the
   activation layout, then one Split; FiLM is a same-shape Mul/Add.
5. The time MLP's second Linear is folded into the condition Linear (both linear).
6. (v2) The condition path (time embedding, time MLP, condition Linear, the FiLM Gemm) is
   computed per row of `timestep`/`latent`, whose batch dimension `cond` is either the
   samples' (one condition per sample) or 1 (one condition shared by every sample: what
   the planner does, all N samples of a step share the step and the observation); the
   FiLM scales and biases then broadcast over the samples in their Mul/Add. With a
   shared condition the condition path runs once per step instead of N times: exact
   (the same row is computed), and the rover passes it that way.

The input `sample` (B, 8, 2) is already position-major, so the first matrices read it with
one Reshape, and the last writes eps in (B, 8, 2) order: no Transpose is left.

Usage (from the repository root):

    .venv/bin/python rover/training/optimize_onnx.py rover/models/base [rover/models/finetuned ...]
        rewrites DIR/noise_pred.onnx (as written by `train.py export`, which runs this step
        itself) in place, after checking it against the exported graph on DIR/fixtures and on
        random inputs (max abs error <= --tol, default 1e-5; exits non-zero otherwise), and
        records the rewrite in model.json ("noise_pred_graph"). A graph that was already
        rewritten is left alone; --src names an exported graph elsewhere.

    .venv/bin/python rover/training/optimize_onnx.py --count-macs rover/models/base [...]
        counts the multiply-accumulates DIR/noise_pred.onnx executes per call (every Gemm and
        MatMul at its inferred shapes, the zeros of the conv matrices included), per sample
        and for the condition path that a shared condition runs once per call, and records
        them in model.json ("noise_pred_graph": "macs_per_call"); the bench
        `cargo bench -p evaluation --bench policy` sets its times against them. The rewrite
        records them too.

    .venv/bin/python rover/training/optimize_onnx.py --bench rover/models/base --src EXPORTED.onnx
        times the exported graph and the rewritten DIR/noise_pred.onnx back to back in one
        process (interleaved rounds, median), 1 intra-op thread, batch 8 and 50. The exported
        graphs of the shipped models are in git history (see rover/models/MODEL_CARD.md).
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

TAG = "optimize_onnx.py v2"
# GroupNorm formulation: "gemm" (default; group variances by two tiny matrix products, no
# Reshape), "in" (Reshape + InstanceNormalization, ~20 % slower at batch 50) or "ln"
# (Reshape + LayerNormalization, slower still). All three pass the 1e-5 check.
GN_OP = "gemm"


# ----------------------------------------------------------------------------- weights
def read_weights(model):
    """Parameters of the exported NoisePredictor under their torch names, plus the GroupNorm
    affines (exported as anonymous Mul/Add constants), the GroupNorm epsilon and the time
    frequencies."""
    g = model.graph
    init = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    const = {}
    for n in g.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    const[n.output[0]] = numpy_helper.to_array(a.t)
    val = lambda name: init[name] if name in init else const[name]
    w = {k: v.astype(np.float64) for k, v in init.items() if not k.startswith("onnx::")}
    eps = set()
    for n in g.node:
        # GroupNorm "<module>/b.1/": InstanceNormalization, then Mul (gamma), Add (beta)
        if n.op_type in ("Mul", "Add") and n.name.endswith(("/b.1/Mul", "/b.1/Add")):
            parts = n.name[1:].split("/")[:-2]  # /down.0.0/b0/b/b.1/Mul -> down.0.0, b0, b
            # a Sequential's scope repeats its own name: /final/final.0/b/b.1 -> final.0.b
            parts = [p for i, p in enumerate(parts) if not (i + 1 < len(parts) and parts[i + 1].startswith(p + "."))]
            key = ".".join(parts)
            key += ".1." + ("weight" if n.op_type == "Mul" else "bias")
            w[key] = val(n.input[1]).astype(np.float64).reshape(-1)
        if n.op_type == "InstanceNormalization":
            eps |= {a.f for a in n.attribute if a.name == "epsilon"}
        if n.name == "/Mul" and n.input[0] == "/Reshape_output_0":
            w["freqs"] = val(n.input[1]).astype(np.float32).reshape(-1)
    assert len(eps) == 1, eps
    return w, float(eps.pop())


# ----------------------------------------------------------------------------- layouts
class Layout:
    """Column index of (position l, channel c) in a (B, L*C) activation."""

    def __init__(self, idx):
        self.idx = np.asarray(idx)  # (L, C) -> column
        self.L, self.C = self.idx.shape
        self.F = self.idx.size

    @staticmethod
    def grouped(L, C, G):
        cg = C // G
        c = np.arange(C)
        idx = (c // cg)[None, :] * (L * cg) + np.arange(L)[:, None] * cg + (c % cg)[None, :]
        return Layout(idx)

    @staticmethod
    def position_major(L, C):
        return Layout(np.arange(L)[:, None] * C + np.arange(C)[None, :])

    @staticmethod
    def concat(a, b):
        assert a.L == b.L
        return Layout(np.concatenate([a.idx, b.idx + a.F], axis=1))

    def expand(self, v):
        """Per-channel vector (C,) -> (F,) in this layout."""
        out = np.zeros(self.F)
        out[self.idx.reshape(-1)] = np.broadcast_to(v[None, :], self.idx.shape).reshape(-1)
        return out


def conv_matrix(W, b, lin, lout, stride, pad):
    """Conv1d weight (Co, Ci, k) as a dense (F_in, F_out) matrix and bias (F_out,)."""
    Co, Ci, k = W.shape
    Lin, Lout = lin.L, (lin.L + 2 * pad - k) // stride + 1
    assert Lout == lout.L and Ci == lin.C and Co == lout.C, (W.shape, lin.L, lout.L)
    D = np.zeros((lin.F, lout.F))
    for lo in range(Lout):
        for j in range(k):
            li = lo * stride - pad + j
            if 0 <= li < Lin:
                D[np.ix_(lin.idx[li], lout.idx[lo])] += W[:, :, j].T
    return D, lout.expand(b)


def convT_matrix(W, b, lin, lout, stride, pad):
    """ConvTranspose1d weight (Ci, Co, k) as a dense (F_in, F_out) matrix and bias."""
    Ci, Co, k = W.shape
    Lin, Lout = lin.L, (lin.L - 1) * stride - 2 * pad + k
    assert Lout == lout.L and Ci == lin.C and Co == lout.C
    D = np.zeros((lin.F, lout.F))
    for li in range(Lin):
        for j in range(k):
            lo = li * stride - pad + j
            if 0 <= lo < Lout:
                D[np.ix_(lin.idx[li], lout.idx[lo])] += W[:, :, j]
    return D, lout.expand(b)


def center(D, b, lout, G):
    """Project the GroupNorm group mean out of a conv matrix: columns minus their group mean."""
    cg = lout.C // G
    P = np.zeros((lout.F, lout.F))
    for g in range(G):
        cols = lout.idx[:, g * cg : (g + 1) * cg].reshape(-1)
        P[np.ix_(cols, cols)] = 1.0 / cols.size
    I = np.eye(lout.F)
    return D @ (I - P), b @ (I - P)


# ----------------------------------------------------------------------------- graph builder
class Builder:
    def __init__(self):
        self.nodes, self.inits, self.n = [], [], 0

    def name(self, hint):
        self.n += 1
        return f"{hint}_{self.n}"

    def const(self, arr, hint, dtype=np.float32):
        nm = self.name(hint)
        self.inits.append(numpy_helper.from_array(np.asarray(arr, dtype=dtype), nm))
        return nm

    def op(self, op, inputs, hint=None, n_out=1, **attrs):
        outs = [self.name(hint or op) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op, inputs, outs, name=self.name("n_" + op), **attrs))
        return outs if n_out > 1 else outs[0]

    def gemm(self, x, D, b, hint):
        return self.op("Gemm", [x, self.const(D, hint + ".W"), self.const(b, hint + ".b")], hint)

    def mish(self, x):
        # x * n / (n + 2), n = e (e + 2), e = exp(min(x, 20))
        e = self.op("Exp", [self.op("Min", [x, self.const(20.0, "c20")])])
        n = self.op("Mul", [e, self.op("Add", [e, self.const(2.0, "c2")])])
        return self.op("Div", [self.op("Mul", [x, n]), self.op("Add", [n, self.const(2.0, "c2")])])


def build(w, eps, cfg):
    dims, k, G = cfg["unet_dims"], cfg["unet_kernel"], cfg["unet_groups"]
    H, D_lat = cfg["horizon"], cfg["latent_dim"]
    pad = k // 2
    bld = Builder()
    T = lambda a: np.asarray(a).T  # torch Linear weight (out, in) -> Gemm (in, out)

    # ---- condition: time embedding + latent (the time MLP's 2nd Linear folded into cond.0)
    t = bld.op("Mul", [bld.op("Unsqueeze", ["timestep", bld.const([1], "ax1", np.int64)]), bld.const(w["freqs"][None, :], "freqs")])
    emb = bld.op("Concat", [bld.op("Sin", [t]), bld.op("Cos", [t])], axis=-1)
    h = bld.mish(bld.gemm(emb, T(w["step_mlp.0.weight"]), w["step_mlp.0.bias"], "step0"))
    e = w["step_mlp.2.weight"].shape[0]
    Wc = w["cond.0.weight"]  # (fd, e + d)
    Wct, Wcl = Wc[:, :e], Wc[:, e:]
    Wh = T(w["step_mlp.2.weight"]) @ T(Wct)  # (4e, fd)
    bc = w["cond.0.bias"] + w["step_mlp.2.bias"] @ T(Wct)
    c = bld.mish(bld.gemm(bld.op("Concat", [h, "latent"], axis=-1), np.concatenate([Wh, T(Wcl)], 0), bc, "cond"))

    # ---- plan the U-Net: positions and layouts
    film = []  # (scale_vec_cols, bias_vec_cols) per ResBlock, filled as blocks are built
    film_W, film_b = [], []

    def film_slot(prefix, lay):
        Wf, bf = w[prefix + ".film.weight"], w[prefix + ".film.bias"]  # (2C, fd)
        C = lay.C
        Wf_s, Wf_b = Wf[:C], Wf[C:]
        # expanded columns: out[:, idx[l, c]] = film_c
        cols_s = np.zeros((Wf.shape[1], lay.F))
        cols_b = np.zeros((Wf.shape[1], lay.F))
        flat = lay.idx.reshape(-1)
        chan = np.broadcast_to(np.arange(C)[None, :], lay.idx.shape).reshape(-1)
        cols_s[:, flat] = Wf_s.T[:, chan]
        cols_b[:, flat] = Wf_b.T[:, chan]
        film_W.extend([cols_s, cols_b])
        film_b.extend([lay.expand(1.0 + bf[:C]), lay.expand(bf[C:])])
        i = len(film)
        film.append(None)
        return i

    def conv_block(x, lin, prefix, lout, film_i=None):
        """Conv1d(k, pad) -> GroupNorm -> Mish [-> FiLM]; x (B, F_in) -> (B, F_out)."""
        D, b = conv_matrix(w[prefix + ".0.weight"], w[prefix + ".0.bias"], lin, lout, 1, pad)
        D, b = center(D, b, lout, G)
        y = bld.gemm(x, D, b, prefix.replace(".b", "") + ".conv")
        if GN_OP == "gemm":
            # y is group-centred already: var+eps = (y*y) @ (group mean) + eps, (B, G); then
            # gamma / sqrt(var+eps) back to (B, F) by a (G, F) matrix holding gamma.
            n = lout.F // G
            Pg = np.zeros((lout.F, G))
            Eg = np.zeros((G, lout.F))
            gam_f = lout.expand(w[prefix + ".1.weight"])
            for g in range(G):
                Pg[g * n : (g + 1) * n, g] = 1.0 / n
                Eg[g, g * n : (g + 1) * n] = gam_f[g * n : (g + 1) * n]
            v = bld.op("Gemm", [bld.op("Mul", [y, y]), bld.const(Pg, "gn.P"), bld.const(np.full(G, eps), "gn.eps")])
            r = bld.op("MatMul", [bld.op("Pow", [v, bld.const(-0.5, "c-0.5")]), bld.const(Eg, "gn.gE")])
            a = bld.op("Add", [bld.op("Mul", [y, r]), bld.const(lout.expand(w[prefix + ".1.bias"]), "gn.b")])
            m = bld.mish(a)
            if film_i is not None:
                m = bld.op("Add", [bld.op("Mul", [m, film[film_i][0]]), film[film_i][1]])
            return m
        y3 = bld.op("Reshape", [y, bld.const([-1, G, lout.F // G], "shp", np.int64)])
        if GN_OP == "ln":
            n3 = bld.op(
                "LayerNormalization",
                [y3, bld.const(np.ones(lout.F // G), "ones"), bld.const(np.zeros(lout.F // G), "zeros")],
                axis=-1,
                epsilon=eps,
            )
        else:
            n3 = bld.op("InstanceNormalization", [y3, bld.const(np.ones(G), "ones"), bld.const(np.zeros(G), "zeros")], epsilon=eps)
        gam = lout.expand(w[prefix + ".1.weight"]).reshape(G, -1)
        bet = lout.expand(w[prefix + ".1.bias"]).reshape(G, -1)
        a3 = bld.op("Add", [bld.op("Mul", [n3, bld.const(gam, "gn.g")]), bld.const(bet, "gn.b")])
        a = bld.op("Reshape", [a3, bld.const([-1, lout.F], "shp", np.int64)])
        m = bld.mish(a)
        if film_i is not None:
            m = bld.op("Add", [bld.op("Mul", [m, film[film_i][0]]), film[film_i][1]])
        return m

    def _res_block(x, lin, prefix, lout, fi):
        o = conv_block(x, lin, prefix + ".b0.b", lout, fi)
        o = conv_block(o, lout, prefix + ".b1.b", lout)
        if prefix + ".res.weight" in w:
            D, b = conv_matrix(w[prefix + ".res.weight"], w[prefix + ".res.bias"], lin, lout, 1, 0)
            r = bld.gemm(x, D, b, prefix + ".res")
        else:
            assert (lin.idx == lout.idx).all()
            r = x
        return bld.op("Add", [o, r], prefix + ".out")

    # The FiLM Gemm must exist before the blocks use it, but its columns depend on the
    # layouts, which are fixed by the architecture: plan the layouts first (dry run), then
    # emit the Gemm + Split, then the blocks.
    L = H
    in_out = list(zip([2] + dims[:-1], dims))
    plan = []
    lay_x = Layout.position_major(L, 2)
    skip_lays = []
    for i, (a, b_) in enumerate(in_out):
        for r in range(2):
            lout = Layout.grouped(lay_x.L, b_, G)
            plan.append((f"down.{i}.{r}", lay_x, lout))
            film_slot(f"down.{i}.{r}", lout)
            lay_x = lout
        skip_lays.append(lay_x)
        if i < len(in_out) - 1:
            lay_x = Layout.grouped(lay_x.L // 2, b_, G)
    for r in range(2):
        plan.append((f"mid.{r}", lay_x, lay_x))
        film_slot(f"mid.{r}", lay_x)
    up_plan = []
    for j, (a, b_) in enumerate(reversed(in_out[1:])):
        lin = Layout.concat(lay_x, skip_lays[len(in_out) - 1 - j])
        l0 = Layout.grouped(lin.L, a, G)
        film_slot(f"up.{j}.0", l0)
        film_slot(f"up.{j}.1", l0)
        up_plan.append((j, lin, l0))
        lay_x = Layout.grouped(lin.L * 2, a, G)

    fW = np.concatenate(film_W, 1)
    fb = np.concatenate(film_b)
    fv = bld.gemm(c, fW, fb, "film")
    outs = bld.op("Split", [fv, bld.const([m.shape[1] for m in film_W], "split", np.int64)], "film", n_out=len(film_W), axis=1)
    for i in range(len(film)):
        film[i] = (outs[2 * i], outs[2 * i + 1])

    # ---- emit the U-Net
    fi = iter(range(len(film)))
    x = bld.op("Reshape", ["sample", bld.const([-1, H * 2], "shp", np.int64)])
    lay = Layout.position_major(H, 2)
    hs = []
    pi = 0
    for i, (a, b_) in enumerate(in_out):
        for r in range(2):
            name, lin, lout = plan[pi]
            pi += 1
            x = _res_block(x, lin, name, lout, next(fi))
            lay = lout
        hs.append((x, lay))
        if i < len(in_out) - 1:
            lo = Layout.grouped(lay.L // 2, b_, G)
            D, b = conv_matrix(w[f"down.{i}.2.weight"], w[f"down.{i}.2.bias"], lay, lo, 2, 1)
            x, lay = bld.gemm(x, D, b, f"down.{i}.2"), lo
    for r in range(2):
        name, lin, lout = plan[pi]
        pi += 1
        x = _res_block(x, lin, name, lout, next(fi))
    for j, lin, l0 in up_plan:
        hx, hl = hs.pop()
        x = bld.op("Concat", [x, hx], axis=1)
        x = _res_block(x, lin, f"up.{j}.0", l0, next(fi))
        x = _res_block(x, l0, f"up.{j}.1", l0, next(fi))
        lo = Layout.grouped(l0.L * 2, l0.C, G)
        D, b = convT_matrix(w[f"up.{j}.2.weight"], w[f"up.{j}.2.bias"], l0, lo, 2, 1)
        x, lay = bld.gemm(x, D, b, f"up.{j}.2"), lo
    x = conv_block(x, lay, "final.0.b", Layout.grouped(lay.L, lay.C, G))
    lay = Layout.grouped(lay.L, lay.C, G)
    D, b = conv_matrix(w["final.1.weight"], w["final.1.bias"], lay, Layout.position_major(H, 2), 1, 0)
    y = bld.gemm(x, D, b, "final.1")
    bld.op("Reshape", [y, bld.const([-1, H, 2], "shp", np.int64)])
    bld.nodes[-1].output[0] = "eps"

    f32 = TensorProto.FLOAT
    graph = helper.make_graph(
        bld.nodes,
        "noise_pred",
        [
            helper.make_tensor_value_info("sample", f32, ["batch", H, 2]),
            # `cond` is `batch` (a condition per sample) or 1 (shared by every sample).
            helper.make_tensor_value_info("timestep", f32, ["cond"]),
            helper.make_tensor_value_info("latent", f32, ["cond", D_lat]),
        ],
        [helper.make_tensor_value_info("eps", f32, ["batch", H, 2])],
        bld.inits,
    )
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name=TAG)
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


# ----------------------------------------------------------------------------- checks, timing
def session(path_or_bytes, threads=1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(path_or_bytes, so, providers=["CPUExecutionProvider"])


def random_feed(B, seed, H=8, D=128, scale=1.0):
    rng = np.random.default_rng(seed)
    return {
        "sample": (scale * rng.standard_normal((B, H, 2))).astype(np.float32),
        "timestep": rng.integers(0, 10, B).astype(np.float32),
        "latent": (scale * rng.standard_normal((B, D))).astype(np.float32),
    }


def check(orig, new, fixtures, cfg):
    """Max abs difference of eps: on the fixtures (and against the committed eps.npy), and on
    random inputs (batches 1, 8, 50, 200; unit and 3x scale, non-integer timesteps)."""
    so, sn = session(orig), session(new)
    H, D = cfg["horizon"], cfg["latent_dim"]
    res = {}
    if fixtures and (fixtures / "eps.npy").exists():
        feed = {"sample": np.load(fixtures / "sample.npy"), "timestep": np.load(fixtures / "timestep.npy"), "latent": np.load(fixtures / "noise_latent.npy")}
        ref = np.load(fixtures / "eps.npy")
        eo, en = so.run(None, feed)[0], sn.run(None, feed)[0]
        res["fixtures_vs_original"] = float(np.abs(eo - en).max())
        res["fixtures_vs_committed_eps"] = float(np.abs(en - ref).max())
    worst = 0.0
    for B, seed, scale in [(1, 1, 1.0), (8, 2, 1.0), (50, 3, 1.0), (200, 4, 1.0), (50, 5, 3.0)]:
        feed = random_feed(B, seed, H, D, scale)
        if seed == 5:
            feed["timestep"] = np.random.default_rng(9).uniform(0, 9, B).astype(np.float32)
        eo, en = so.run(None, feed)[0], sn.run(None, feed)[0]
        assert en.shape == eo.shape == (B, H, 2) and en.dtype == np.float32
        worst = max(worst, float(np.abs(eo - en).max()))
    res["random_vs_original"] = worst
    # One condition shared by every sample (timestep (1,), latent (1, D)) against the
    # original with that condition repeated per sample.
    worst = 0.0
    for B, seed in [(1, 6), (8, 7), (50, 8), (200, 9)]:
        feed = random_feed(B, seed, H, D)
        shared = {"sample": feed["sample"], "timestep": feed["timestep"][:1], "latent": feed["latent"][:1]}
        rep = {"sample": feed["sample"], "timestep": np.repeat(shared["timestep"], B), "latent": np.repeat(shared["latent"], B, axis=0)}
        eo, en = so.run(None, rep)[0], sn.run(None, shared)[0]
        assert en.shape == eo.shape == (B, H, 2)
        worst = max(worst, float(np.abs(eo - en).max()))
    res["shared_condition_vs_original"] = worst
    return res


def bench(orig, new, batches=(8, 50), reps=400, rounds=5):
    """Median per-call time (ms) of each model, 1 thread, interleaved rounds so both see the
    same machine load."""
    ss = {"original": session(orig), "optimised": session(new)}
    out = {}
    for B in batches:
        feed = random_feed(B, 0)
        times = {k: [] for k in ss}
        for s in ss.values():
            for _ in range(50):
                s.run(None, feed)
        for _ in range(rounds):
            for k, s in ss.items():
                t0 = time.perf_counter()
                for _ in range(reps):
                    s.run(None, feed)
                times[k].append((time.perf_counter() - t0) / reps * 1e3)
        # The rewritten graph with one condition shared by every sample (as the rover runs it).
        shared = {"sample": feed["sample"], "timestep": feed["timestep"][:1], "latent": feed["latent"][:1]}
        s = ss["optimised"]
        times["optimised_shared_condition"] = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            for _ in range(reps):
                s.run(None, shared)
            times["optimised_shared_condition"].append((time.perf_counter() - t0) / reps * 1e3)
        out[B] = {k: float(np.median(v)) for k, v in times.items()}
        out[B]["speedup"] = out[B]["original"] / out[B]["optimised"]
        out[B]["speedup_shared"] = out[B]["original"] / out[B]["optimised_shared_condition"]
    return out


def executed_macs(model, batch, cond):
    """Multiply-accumulates of one call of the rewritten graph `model` (an onnx.ModelProto)
    with `batch` samples and `cond` condition rows: every Gemm and MatMul at the shapes
    onnx's shape inference gives (structural zeros of the conv matrices count: they are
    executed). Any other op with MACs (Conv, ConvTranspose) is an error: it would be
    missed."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    for i in m.graph.input:
        d = i.type.tensor_type.shape.dim
        if d and d[0].dim_param == "batch":
            d[0].dim_value = batch
        elif d and d[0].dim_param == "cond":
            d[0].dim_value = cond
    m = onnx.shape_inference.infer_shapes(m, strict_mode=True)
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output)}
    shapes.update({t.name: list(t.dims) for t in m.graph.initializer})
    total = 0
    for n in m.graph.node:
        if n.op_type == "Gemm":
            a, b = shapes[n.input[0]], shapes[n.input[1]]
            att = {x.name: x.i for x in n.attribute}
            rows, k = (a[1], a[0]) if att.get("transA", 0) else (a[0], a[1])
            cols = b[0] if att.get("transB", 0) else b[1]
            total += rows * k * cols
        elif n.op_type == "MatMul":
            a, b = shapes[n.input[0]], shapes[n.input[1]]
            if len(b) != 2 or min(a + b) <= 0:
                raise SystemExit(f"MatMul {n.name}: shapes {a} x {b} not counted")
            total += int(np.prod(a[:-1])) * a[-1] * b[-1]
        elif n.op_type in ("Conv", "ConvTranspose", "Einsum", "Attention"):
            raise SystemExit(f"{n.op_type} {n.name}: not counted by executed_macs")
    return int(total)


def macs_per_call(model):
    """{"per_sample": ..., "shared": ...}: a call with N samples and one shared condition
    row executes N * per_sample + shared MACs; with one condition row per sample,
    N * (per_sample + shared)."""
    one, two = executed_macs(model, 1, 1), executed_macs(model, 2, 1)
    per_sample = two - one
    shared = one - per_sample
    if executed_macs(model, 2, 2) != 2 * (per_sample + shared):
        raise SystemExit("the graph's MACs are not linear in the batch: not counted")
    return {"per_sample": per_sample, "shared": shared}


def record_macs(d):
    """Counts DIR/noise_pred.onnx's executed MACs and records them in DIR/model.json."""
    d = Path(d)
    model = onnx.load(str(d / "noise_pred.onnx"))
    if model.producer_name != TAG:
        raise SystemExit(f"{d}: noise_pred.onnx is not rewritten by {TAG}; rewrite it first")
    macs = macs_per_call(model)
    meta_path = d / "model.json"
    meta = json.loads(meta_path.read_text())
    meta.setdefault("noise_pred_graph", {})["macs_per_call"] = macs
    meta_path.write_text(json.dumps(meta, indent=1))
    print(json.dumps({"dir": str(d), "macs_per_call": macs}))
    return macs


def optimize_dir(d, src=None, out=None, tol=1e-5):
    """Rewrite DIR/noise_pred.onnx (or `src`) into `out` (default: DIR/noise_pred.onnx in place),
    after checking it; records the rewrite in DIR/model.json when writing in place. Returns
    the check's result (a dict) or None when the graph was already rewritten."""
    d = Path(d)
    cfg = json.loads((d / "model.json").read_text())["config"]
    src = Path(src) if src else d / "noise_pred.onnx"
    dst = Path(out) if out else d / "noise_pred.onnx"
    model = onnx.load(str(src))
    if model.producer_name == TAG:
        print(f"{src}: already rewritten by {TAG} (give the exported graph with --src)")
        return None
    w, eps = read_weights(model)
    new = build(w, eps, cfg)
    data = new.SerializeToString()
    res = check(str(src), data, d / "fixtures", cfg)
    res = {k: float(f"{v:.3g}") for k, v in res.items()}
    ok = all(v <= tol for k, v in res.items() if k != "fixtures_vs_committed_eps") and res.get("fixtures_vs_committed_eps", 0.0) <= 1e-4
    print(json.dumps({"dir": str(d), "src": str(src), "max_abs_err": res, "ok": ok}))
    if not ok:
        raise SystemExit(f"{d}: the rewritten graph differs from {src} by more than {tol}")
    dst.write_bytes(data)
    if out is None:
        meta_path = d / "model.json"
        meta = json.loads(meta_path.read_text())
        meta["noise_pred_graph"] = {"rewritten_by": f"rover/training/{TAG}", "max_abs_err_vs_export": res,
                                    "macs_per_call": macs_per_call(new)}
        meta_path.write_text(json.dumps(meta, indent=1))
    print(f"wrote {dst} ({dst.stat().st_size} bytes)")
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", type=Path, help="model directories (noise_pred.onnx, model.json, fixtures/)")
    ap.add_argument("--src", type=Path, help="exported graph to rewrite (default DIR/noise_pred.onnx); with --bench the original to time against")
    ap.add_argument("--out", type=Path, help="write here instead of DIR/noise_pred.onnx (one dir only); with --bench the rewritten graph")
    ap.add_argument("--tol", type=float, default=1e-5)
    ap.add_argument("--bench", action="store_true", help="only time --src (original) against DIR/noise_pred.onnx or --out")
    ap.add_argument("--count-macs", action="store_true", help="only count the rewritten graph's executed MACs per call into model.json")
    ap.add_argument("--reps", type=int, default=400)
    ap.add_argument("--gn", choices=["gemm", "in", "ln"], default=GN_OP, help="GroupNorm formulation (see GN_OP)")
    args = ap.parse_args()
    globals()["GN_OP"] = args.gn
    if (args.src or args.out) and len(args.dirs) > 1:
        ap.error("--src/--out take one directory")
    for d in args.dirs:
        if args.count_macs:
            record_macs(d)
        elif args.bench:
            if not args.src:
                ap.error("--bench needs --src (the exported graph, e.g. from git history)")
            new = args.out or d / "noise_pred.onnx"
            r = bench(str(args.src), str(new), reps=args.reps)
            print(json.dumps({"dir": str(d), "original": str(args.src), "optimised": str(new), "ms_per_call_1_thread": r}, indent=1))
        else:
            optimize_dir(d, args.src, args.out, args.tol)


if __name__ == "__main__":
    main()

"""What ONNX Runtime spends on each kind of node of System 1's noise predictor, one CPU
thread: a bound under a call that does not come from the GEMMs.

For every node of the graph that is not a Gemm or MatMul, the node's kind is its op, the
shape of its output at batch N, and how its second input broadcasts (`full`: the same
shape, `row`: one row over the batch, as FiLM's scales and GroupNorm's bias; `scalar`;
`none`: one input). For each kind, a chain of `--chain` such nodes on the same shapes
(x_{i+1} = op(x_i, y)) is timed, so a node's cost is its kernel plus ONNX Runtime's
dispatch and allocation, with nothing folded away. The sum over the graph's nodes of their
kind's cost is the graph's elementwise floor at that batch; the whole graph is timed in the
same run, interleaved with the chains, and so are the alternatives the graph could use
without changing a bit of its output (`Clip` for `Min` with a constant, and back: the
shipped bodies have `Clip` since split_condition.py v2) and a chain of single-element
`Add` nodes (the dispatch alone).

Usage (from the repository root; the `onnx` and `onnxruntime` packages of
rover/training/requirements.txt):

    .venv/bin/python tools/ort_op_costs.py rover/models/base/noise_body.onnx --batch 8 50

prints one table per batch (microseconds per node, medians of `--rounds` rounds).

    .venv/bin/python tools/ort_op_costs.py rover/models/base/noise_body.onnx --batch 8 50 --drives 4 8

instead times what batching several drives' calls into one would give (an evaluation
running K drives in lock-step): K calls of N samples, each with its own condition row,
against one call of K N samples with each sample's row, and checks that the batched
call's rows are bit for bit the K calls' outputs.

    .venv/bin/python tools/ort_op_costs.py NEW.onnx --against OLD.onnx --batch 8 50

times two graphs of the same inputs against each other in one process (interleaved
blocks of `--reps` calls, alternating which goes first; the median of the per-round
ratios NEW / OLD) and checks that their outputs are bit for bit the same.
"""

import argparse
import collections
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper, shape_inference

GEMMS = {"Gemm", "MatMul"}
# Nodes that move data and have no chain form here (a handful per graph), counted apart.
LAYOUT = {"Reshape", "Concat", "Split", "Identity", "Unsqueeze", "Squeeze", "Transpose", "Shape"}
BINARY = {"Add", "Mul", "Div", "Sub", "Min", "Max", "Pow"}


def session(model_bytes):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])


def shapes_at(model, feeds):
    """Every value's shape at the given feeds (shape inference with the batch fixed)."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    for i in m.graph.input:
        if i.name in feeds:
            dims = i.type.tensor_type.shape.dim
            for d, v in zip(dims, feeds[i.name].shape):
                d.Clear()
                d.dim_value = v
    m = shape_inference.infer_shapes(m)
    out = {}
    for v in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        out[v.name] = tuple(d.dim_value for d in v.type.tensor_type.shape.dim)
    for t in m.graph.initializer:
        out[t.name] = tuple(t.dims)
    return out


def shape_of(shapes, name, node):
    if name not in shapes:
        raise SystemExit(f"no inferred shape for {name!r} (an input of node {node.name or node.op_type})")
    return shapes[name]


def feeds_at(model, b, rng):
    """Random inputs at batch b: `sample` has b rows; a shared condition input (`film`,
    `timestep`, `latent`) has one row, as the planner passes it."""
    feeds = {}
    for i in model.graph.input:
        dims = [d.dim_value if d.dim_value else None for d in i.type.tensor_type.shape.dim]
        feeds[i.name] = rng.standard_normal([b if i.name == "sample" else 1] + dims[1:]).astype(np.float32)
    return feeds


def classify(n, shapes, consts):
    """An elementwise node's kind: (op, output shape, how its second input broadcasts,
    the scalar constant's value or None); None for a GEMM or a layout node."""
    if n.op_type in GEMMS or n.op_type in LAYOUT:
        return None
    out = shape_of(shapes, n.output[0], n)
    if n.op_type == "Clip" and len(n.input) == 3 and not n.input[1] and n.input[2] in consts:
        # Clip(x, max = c): Mish's clamp as split_condition.py v2 writes it.
        return ("Clip", out, "scalar", float(consts[n.input[2]].reshape(-1)[0]))
    if n.op_type in BINARY and len(n.input) == 2:
        s = shape_of(shapes, n.input[1], n)
        if shape_of(shapes, n.input[0], n) != out:
            # The first input is the broadcast one (the condition path of
            # noise_pred.onnx has one); timed as a same-shape node.
            print(f"note: {n.name or n.op_type}: its first input broadcasts; timed as same-shape")
        b = "scalar" if int(np.prod(s or (1,))) == 1 else ("full" if s == out else "row")
        value = float(consts[n.input[1]].reshape(-1)[0]) if b == "scalar" and n.input[1] in consts else None
        return (n.op_type, out, b, value)
    return (n.op_type, out, "none", None)


def kinds(model, shapes):
    """(op, output shape, broadcast, value) of every non-GEMM node, counted."""
    consts = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    count, layout = collections.Counter(), collections.Counter()
    for n in model.graph.node:
        if n.op_type in LAYOUT:
            layout[n.op_type] += 1
        k = classify(n, shapes, consts)
        if k is not None:
            count[k] += 1
    return count, layout


def chain(op, shape, bcast, value, n, opset=17):
    """A chain of n `op` nodes on `shape`, the second input broadcast as `bcast`."""
    rng = np.random.default_rng(0)
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, list(shape))
    # A chain of Exp reaches inf after a few nodes; ONNX Runtime's Exp costs the same on
    # it (a chain of Min(x, 20), Exp pairs less a chain of Min: 0.64 / 1.56 us per Exp at
    # N = 8 / 50, the Exp chain 0.63 / 1.55).
    inputs, inits, feeds = [x], [], {"x": (rng.random(shape, dtype=np.float32) + 0.5)}
    if bcast == "full":
        inputs.append(helper.make_tensor_value_info("y", TensorProto.FLOAT, list(shape)))
        feeds["y"] = np.full(shape, 1.0, np.float32)
    elif bcast == "row":
        inputs.append(helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, shape[-1]]))
        feeds["y"] = np.full((1, shape[-1]), 1.0, np.float32)
    elif bcast == "scalar":
        # The graph's own constant (Pow's exponent, Min's clamp), kept a constant as there.
        inits.append(numpy_helper.from_array(np.array(1.0 if value is None else value, np.float32), "y"))
    nodes, prev = [], "x"
    for i in range(n):
        o = f"t{i}"
        if op == "Clip":
            nodes.append(helper.make_node("Clip", [prev, "", "y"], [o]))
        elif bcast == "none":
            nodes.append(helper.make_node(op, [prev], [o]))
        else:
            nodes.append(helper.make_node(op, [prev, "y"], [o]))
        prev = o
    g = helper.make_graph(nodes, "chain", inputs, [helper.make_tensor_value_info(prev, TensorProto.FLOAT, list(shape))], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset)])
    m.ir_version = 8
    return session(m.SerializeToString()), feeds


# What a rewrite that changes the output's low bits could use instead (timed with
# --alternatives): Mish as ONNX Runtime's own kernels (Softplus, Tanh, opset 18's Mish)
# against the graph's seven-node form, and 1/sqrt by Sqrt and Reciprocal against Pow(-0.5).
ALTERNATIVES = [("Softplus", 128), ("Tanh", 128), ("Mish", 128), ("Sqrt", 8), ("Reciprocal", 8)]


def time_rounds(runs, rounds, reps):
    """runs: {name: (session, feeds)}; interleaved rounds; median seconds per call."""
    for s, f in runs.values():
        for _ in range(20):
            s.run(None, f)
    t = {k: [] for k in runs}
    for _ in range(rounds):
        for k, (s, f) in runs.items():
            t0 = time.perf_counter()
            for _ in range(reps):
                s.run(None, f)
            t[k].append((time.perf_counter() - t0) / reps)
    return {k: float(np.median(v)) for k, v in t.items()}


def drives(path, batches, ks, rounds, reps):
    model = onnx.load(path)
    s = session(model.SerializeToString())
    rng = np.random.default_rng(2)
    film = [i for i in model.graph.input if i.name == "film"]
    if not film:
        raise SystemExit(f"{path}: --drives needs the body (noise_body.onnx), whose input `film` is the condition row")
    width = film[0].type.tensor_type.shape.dim[1].dim_value
    print("| N | drives K | K calls, us | one call of K N, us (rows repeated included) | ratio | rows identical |")
    print("|---|---|---|---|---|---|")
    for n in batches:
        for k in ks:
            films = [rng.standard_normal((1, width)).astype(np.float32) for _ in range(k)]
            xs = [rng.standard_normal((n, 8, 2)).astype(np.float32) for _ in range(k)]
            x = np.concatenate(xs)
            apart = np.concatenate([s.run(None, {"sample": xs[i], "film": films[i]})[0] for i in range(k)])
            together = s.run(None, {"sample": x, "film": np.concatenate([np.repeat(f, n, 0) for f in films])})[0]
            same = np.array_equal(apart.view(np.uint32), together.view(np.uint32))
            ta, tb = [], []
            for _ in range(rounds):
                t0 = time.perf_counter()
                for _ in range(reps):
                    for i in range(k):
                        s.run(None, {"sample": xs[i], "film": films[i]})
                ta.append((time.perf_counter() - t0) / reps)
                t0 = time.perf_counter()
                for _ in range(reps):
                    f = np.concatenate([np.repeat(f1, n, 0) for f1 in films])
                    s.run(None, {"sample": x, "film": f})
                tb.append((time.perf_counter() - t0) / reps)
            r = float(np.median(np.array(tb) / np.array(ta)))
            print(f"| {n} | {k} | {np.median(ta) * 1e6:.0f} | {np.median(tb) * 1e6:.0f} | {r:.2f} | {same} |")


def against(new_path, old_path, batches, rounds, reps):
    new_model = onnx.load(new_path)
    new, old = session(new_model.SerializeToString()), session(onnx.load(old_path).SerializeToString())
    rng = np.random.default_rng(3)
    print(f"| N | {old_path}, us | {new_path}, us | ratio (median of rounds) | outputs identical |")
    print("|---|---|---|---|---|")
    for b in batches:
        feeds = feeds_at(new_model, b, rng)
        same = all(np.array_equal(x.view(np.uint32), y.view(np.uint32))
                   for x, y in zip(new.run(None, feeds), old.run(None, feeds)))
        for s in (new, old):
            for _ in range(50):
                s.run(None, feeds)
        tn, to = [], []
        for r in range(rounds * 2):
            order = [(new, tn), (old, to)] if r % 2 == 0 else [(old, to), (new, tn)]
            for s, acc in order:
                t0 = time.perf_counter()
                for _ in range(reps):
                    s.run(None, feeds)
                acc.append((time.perf_counter() - t0) / reps)
        ratio = float(np.median(np.array(tn) / np.array(to)))
        print(f"| {b} | {np.median(to) * 1e6:.1f} | {np.median(tn) * 1e6:.1f} | {ratio:.3f} | {same} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("graph", help="the noise predictor's body (noise_body.onnx) or noise_pred.onnx")
    ap.add_argument("--batch", type=int, nargs="+", default=[8, 50])
    ap.add_argument("--chain", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--peak-gmacs", type=float, help="one core's fp32 MAC peak (`cargo bench -p evaluation --bench policy -- fma_peak`): prints the share of it the graph could reach at most")
    ap.add_argument("--alternatives", action="store_true", help="also time the kernels a bit-changing rewrite could use (ALTERNATIVES)")
    ap.add_argument("--drives", type=int, nargs="+", help="time batching K drives' calls into one instead (see above)")
    ap.add_argument("--against", help="time GRAPH against this graph of the same inputs instead (see above)")
    args = ap.parse_args()
    if args.against:
        against(args.graph, args.against, args.batch, args.rounds, args.reps)
        return
    if args.drives:
        drives(args.graph, args.batch, args.drives, args.rounds, args.reps)
        return
    model = onnx.load(args.graph)
    rng = np.random.default_rng(1)
    for b in args.batch:
        feeds = feeds_at(model, b, rng)
        sh = shapes_at(model, feeds)
        count, layout = kinds(model, sh)
        runs = {"graph": (session(model.SerializeToString()), feeds)}
        runs["dispatch (Add, 1 element)"] = chain("Add", (1, 1), "scalar", 1.0, args.chain)
        for (op, shape, bc, v) in count:
            runs[(op, shape, bc, v)] = chain(op, shape, bc, v, args.chain)
            if op == "Min" and bc == "scalar":
                runs[("Clip", shape, bc, v)] = chain("Clip", shape, bc, v, args.chain)
            if op == "Clip":
                runs[("Min", shape, bc, v)] = chain("Min", shape, bc, v, args.chain)
        if args.alternatives:
            for op, w in ALTERNATIVES:
                runs[("alt", op, w)] = chain(op, (b, w), "none", None, args.chain, opset=18)
        t = time_rounds(runs, args.rounds, args.reps)
        per = {k: v / args.chain * 1e6 for k, v in t.items() if k != "graph"}
        floor = sum(per[k] * c for k, c in count.items())
        alts = {k: v for k, v in per.items() if isinstance(k, tuple) and k[0] == "alt"}
        nodes = sum(count.values())
        gemms = sum(1 for n in model.graph.node if n.op_type in GEMMS)
        macs = 0
        for n in model.graph.node:
            if n.op_type in GEMMS:
                a, w = sh[n.input[0]], sh[n.input[1]]
                trans_b = any(at.name == "transB" and at.i == 1 for at in n.attribute)
                macs += int(np.prod(a)) * (w[0] if trans_b else w[-1])
        print(f"\n## batch {b}: {len(model.graph.node)} nodes: {gemms} GEMM, {nodes} elementwise, "
              f"{sum(layout.values())} layout ({dict(layout)}, not timed)")
        print(f"graph call {t['graph'] * 1e6:.1f} us; the non-GEMM nodes at their chains' cost {floor:.1f} us "
              f"({floor / (t['graph'] * 1e6):.0%} of the call); dispatch alone {per['dispatch (Add, 1 element)']:.2f} us per node")
        rest = t["graph"] * 1e6 - floor
        rate = f"{macs / rest / 1e3:.1f} GMAC/s" if rest > 0 else "the chains cost more than the graph: the machine moved, run again"
        print(f"the rest ({gemms} GEMM and {sum(layout.values())} layout nodes): {rest:.1f} us for {macs / 1e6:.2f} M MACs ({rate})")
        if args.peak_gmacs:
            at_peak = macs / (args.peak_gmacs * 1e3)
            print(f"at the peak ({args.peak_gmacs:g} GMAC/s) the MACs take {at_peak:.1f} us: the call runs at "
                  f"{at_peak / (t['graph'] * 1e6):.1%} of it, and with every GEMM at the peak and the elementwise nodes "
                  f"as they are it could reach {at_peak / (at_peak + floor):.1%}")
        print("| op | output | second input | nodes | us per node | us in the graph |")
        print("|---|---|---|---|---|---|")
        for k, c in sorted(count.items(), key=lambda kv: -per[kv[0]] * kv[1]):
            op, shape, bc, v = k
            extra = ""
            if op == "Min" and ("Clip", shape, bc, v) in per:
                extra = f" (as Clip: {per[('Clip', shape, bc, v)]:.2f})"
            if op == "Clip" and ("Min", shape, bc, v) in per:
                extra = f" (as Min: {per[('Min', shape, bc, v)]:.2f})"
            val = "" if v is None else f" {v:g}"
            print(f"| {op} | {shape} | {bc}{val} | {c} | {per[k]:.2f}{extra} | {per[k] * c:.1f} |")
        if alts:
            mish = sum(per[k] for k in count if k[1] == (b, 128) and (k[0], k[2], k[3]) in
                       {("Min", "scalar", 20.0), ("Clip", "scalar", 20.0), ("Exp", "none", None), ("Div", "full", None)})
            mish += 2 * per.get(("Add", (b, 128), "scalar", 2.0), 0.0) + 2 * per.get(("Mul", (b, 128), "full", None), 0.0)
            print(f"the graph's Mish at width 128 (Min or Clip, Exp, 2 Add, 2 Mul, Div): {mish:.2f} us; a bit-changing rewrite could use "
                  + ", ".join(f"{op} at width {w}: {alts[('alt', op, w)]:.2f} us" for op, w in ALTERNATIVES))


if __name__ == "__main__":
    main()

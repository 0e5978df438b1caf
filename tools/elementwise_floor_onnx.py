"""Writes the ONNX graph of `cargo bench -p evaluation --bench policy`'s
`elementwise_floor`: every elementwise node of the noise predictor's body
(`noise_body.onnx`; Mish's clamp is a `Clip` there since split_condition.py v2), with
the same op, the same output shape and the same broadcast of its second input (the same
tensor, a row broadcast over the samples, or the node's own scalar constant), and none of
its GEMMs. The nodes are chained by width (the body's
activations are (N, 128), (N, 64) and (N, 8) matrices): x_{i+1} = op(x_i, y), one chain
per width, in the body's order, joined by one Concat at the end. The inputs are the three
starting matrices `x128`, `x64`, `x8` (also the same-shape second inputs) and the rows
`r128`, `r64`, `r8`; they are inputs, not constants, so ONNX Runtime cannot fold a chain
away.

One call of it is what ONNX Runtime spends on the body's elementwise work (dispatch,
allocation, kernels) at batch N. The body's multiply-accumulates at the peak plus this is
the fastest the body can be in ONNX Runtime with these nodes, so
`macs / peak / (macs / peak + elementwise_floor)` is the highest share of the peak it can
reach (docs/performance.md, "The noise predictor's floor, node kind by node kind").
`tools/ort_op_costs.py` breaks the same nodes down by kind.

Usage (from the repository root; the `onnx` package of rover/training/requirements.txt):

    .venv/bin/python tools/elementwise_floor_onnx.py rover/models/base/noise_body.onnx \
        sim/evaluation/benches/data/elementwise_floor.onnx
"""

import collections
import sys

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

# The node kinds as tools/ort_op_costs.py reads them (one classification for both).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from ort_op_costs import classify, feeds_at, shapes_at  # noqa: E402

N = 50  # any batch: only the widths are read from the inferred shapes


def main():
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    src, dst = sys.argv[1], sys.argv[2]
    ref = onnx.load(src)
    shape = shapes_at(ref, feeds_at(ref, N, np.random.default_rng(0)))
    consts = {t.name: numpy_helper.to_array(t) for t in ref.graph.initializer}
    nodes, inits = [], []
    prev = {}
    count = collections.Counter()
    for n in ref.graph.node:
        kind = classify(n, shape, consts)
        if kind is None:
            continue
        op, out, bcast, value = kind
        if len(out) != 2 or out[0] != N:
            raise SystemExit(f"{src}: node {n.name} ({n.op_type}) has output shape {out}, expected (batch, width): "
                             "give the body (noise_body.onnx), whose nodes all run on the samples")
        w = out[1]
        x = prev.get(w, f"x{w}")
        o = f"w{w}_{count[w]}"
        count[w] += 1
        if bcast == "scalar":
            c = f"c{len(inits)}"
            inits.append(numpy_helper.from_array(np.array(1.0 if value is None else value, np.float32), c))
            nodes.append(helper.make_node("Clip", [x, "", c], [o], name=o) if op == "Clip"
                         else helper.make_node(op, [x, c], [o], name=o))
        elif bcast in ("full", "row"):
            nodes.append(helper.make_node(op, [x, f"x{w}" if bcast == "full" else f"r{w}"], [o], name=o))
        elif len(n.input) == 1:
            nodes.append(helper.make_node(op, [x], [o], name=o))
        else:
            raise SystemExit(f"{src}: node {n.name} ({n.op_type}) has {len(n.input)} inputs")
        prev[w] = o
    widths = sorted(prev, reverse=True)
    nodes.append(helper.make_node("Concat", [prev[w] for w in widths], ["out"], axis=1, name="join"))
    inputs = [helper.make_tensor_value_info(f"x{w}", TensorProto.FLOAT, ["batch", w]) for w in widths]
    inputs += [helper.make_tensor_value_info(f"r{w}", TensorProto.FLOAT, [1, w]) for w in widths]
    g = helper.make_graph(nodes, "elementwise_floor", inputs,
                          [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["batch", sum(widths)])], inits)
    out = helper.make_model(g, producer_name="tools/elementwise_floor_onnx.py", opset_imports=list(ref.opset_import))
    out.ir_version = ref.ir_version
    onnx.checker.check_model(out)
    onnx.save(out, dst)
    print(f"wrote {dst}: {sum(count.values())} elementwise nodes of {src} "
          f"({', '.join(f'{count[w]} at width {w}' for w in widths)}), inputs {[i.name for i in inputs]}")


if __name__ == "__main__":
    main()

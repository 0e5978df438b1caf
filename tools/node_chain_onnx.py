"""Writes the ONNX graph of `cargo bench -p evaluation --bench policy`'s `ort_node_floor`:
a chain of as many `Add` nodes as the given noise_pred.onnx has nodes, x_{i+1} = x_i + y,
on inputs x (batch, 128) and y (1, 128) (a row broadcast over the batch, as FiLM's scales
and biases are). y is an input, not a constant, so ONNX Runtime cannot fold the chain
away. The time of one call is then ONNX Runtime's cost per node (dispatch, allocation,
one small elementwise kernel) times the node count, every node a row broadcast, a kind
that costs more than most of the graph's: more than the graph's own elementwise nodes
cost, which `tools/elementwise_floor_onnx.py`'s graph (`elementwise_floor`) measures.

Usage (from the repository root; needs the `onnx` package of rover/training/requirements.txt):

    .venv/bin/python tools/node_chain_onnx.py rover/models/base/noise_pred.onnx \
        sim/evaluation/benches/data/add_chain.onnx
"""

import sys

import onnx
from onnx import TensorProto, helper


def main():
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    src, dst = sys.argv[1], sys.argv[2]
    ref = onnx.load(src)
    n = len(ref.graph.node)
    width = 128
    nodes = []
    prev = "x"
    for i in range(n):
        out = "out" if i == n - 1 else f"a{i}"
        nodes.append(helper.make_node("Add", [prev, "y"], [out], name=f"add{i}"))
        prev = out
    g = helper.make_graph(
        nodes,
        "add_chain",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", width]),
         helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, width])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["batch", width])],
    )
    m = helper.make_model(g, producer_name="tools/node_chain_onnx.py", opset_imports=list(ref.opset_import))
    m.ir_version = ref.ir_version
    onnx.checker.check_model(m)
    onnx.save(m, dst)
    print(f"wrote {dst}: {n} Add nodes (as many as {src} has nodes)")


if __name__ == "__main__":
    main()

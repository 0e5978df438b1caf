"""Split System 1's rewritten `noise_pred.onnx` (optimize_onnx.py v2) at its FiLM parameters
into a condition graph and a body, so that the rover computes the condition of all the
denoising steps of a cycle in one call instead of once per step.

Why: in the v2 graph the condition path (time embedding, time MLP, condition Linear and the
FiLM Gemm, 23 of its 424 nodes) runs once per call on the one condition row the samples
share; the FiLM Gemm alone reads a (64, 2560) matrix, a quarter of the graph's weights, for
that one row. Within a planning cycle the latent is fixed and only the step changes, so the
T rows of a cycle can be computed together, once.

What it writes, from DIR/noise_pred.onnx (nodes and weights copied, nothing recomputed):

- `noise_cond.onnx`: `timestep` (cond,), `latent` (cond, d) -> `film` (cond, F): every node
  that does not depend on `sample`, ending with the FiLM Gemm;
- `noise_body.onnx`: `sample` (batch, H, 2), `film` (cond, F) -> `eps` (batch, H, 2): the
  FiLM Split and the U-Net (cond is 1, shared by every sample, or batch).

`body(sample, cond(t, z))` computes the same nodes on the same values as `noise_pred(sample,
t, z)`, with one exchange: each `Min(x, c)` of a constant `c` (Mish's clamp at 20) is
written as `Clip(x, max = c)`, the same IEEE minimum in ONNX Runtime's faster kernel
(0.79 against 1.33 us per (50, 128) node; `tools/ort_op_costs.py`,
docs/performance.md, "The noise predictor's floor, node kind by node kind"). The split is
refused unless eps is **identical** (bit for bit) to noise_pred.onnx's on
the fixtures and on random inputs at batches 1, 8, 50 and 200, with the condition rows of all
T steps computed in one call of `noise_cond.onnx` (ONNX Runtime's Gemm computes a row the
same way whatever the number of rows; checked here, not assumed). It records the split in
model.json ("noise_split"). The rover uses the pair where model.json says so and
noise_pred.onnx otherwise (the plain path, kept to check against:
`Policy::set_split_noise(false)`).

Usage (from the repository root):

    .venv/bin/python rover/training/split_condition.py rover/models/base [rover/models/v3-base-s0 ...]
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import helper

# One ONNX Runtime session on one thread, as split_encoder.py checks its split.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from split_encoder import session  # noqa: E402

TAG = "split_condition.py v2"  # v2: Min(x, constant) as Clip
NEEDS = "optimize_onnx.py v2"


def split(model):
    g = model.graph
    splits = [n for n in g.node if n.op_type == "Split"]
    if len(splits) != 1:
        raise SystemExit(f"split_condition: {len(splits)} Split nodes, expected the one FiLM Split")
    film = splits[0].input[0]
    uses_sample = {"sample"}
    for n in g.node:
        if any(i in uses_sample for i in n.input):
            uses_sample |= set(n.output)
    cond_nodes = [n for n in g.node if not (set(n.output) & uses_sample) and n is not splits[0]]
    body_nodes = [n for n in g.node if (set(n.output) & uses_sample) or n is splits[0]]
    made_by_cond = {o for n in cond_nodes for o in n.output}
    if film not in made_by_cond:
        raise SystemExit("split_condition: the FiLM parameters do not come from the condition path")
    crossing = ({i for n in body_nodes for i in n.input} & made_by_cond) - {film}
    if crossing:
        raise SystemExit(f"split_condition: the U-Net reads other condition tensors {sorted(crossing)}")
    gemm = next(n for n in cond_nodes if film in n.output)
    weights = {i.name: i for i in g.initializer}
    if gemm.op_type != "Gemm" or gemm.input[1] not in weights:
        raise SystemExit("split_condition: the FiLM parameters are not a Gemm of an initializer")
    width = int(weights[gemm.input[1]].dims[1])
    ins = {i.name: i for i in g.input}
    film_info = helper.make_tensor_value_info("film", onnx.TensorProto.FLOAT, ["cond", width])

    def graph(nodes, inputs, outputs, name):
        need = {i for n in nodes for i in n.input}
        inits = [i for i in g.initializer if i.name in need]
        m = helper.make_model(helper.make_graph(nodes, name, inputs, outputs, inits), producer_name=TAG)
        del m.opset_import[:]
        m.opset_import.extend(model.opset_import)
        m.ir_version = model.ir_version
        return m

    # Clip's bound must be a scalar (a tensor of no dimensions), and an input (opset 11 on).
    opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=0)
    scalars = {i.name for i in g.initializer if len(i.dims) == 0} if opset >= 11 else set()
    cond_nodes = [_clip_for_min(n, scalars) for n in cond_nodes]
    body_nodes = [_clip_for_min(n, scalars) for n in body_nodes]
    cond = graph(cond_nodes, [ins["timestep"], ins["latent"]], [film_info], "noise_cond")
    cond.graph.node.append(helper.make_node("Identity", [film], ["film"], name="/cond/out"))
    body_nodes = [_renamed(n, film, "film") for n in body_nodes]
    body = graph(body_nodes, [ins["sample"], film_info], list(g.output), "noise_body")
    for m in (cond, body):
        onnx.checker.check_model(m)
    return cond, body, width


def _clip_for_min(node, scalars):
    """`Min(x, c)` with `c` a scalar initializer as `Clip(x, max = c)` (the same values:
    both are the IEEE minimum of x and c); any other node as it is."""
    if node.op_type != "Min" or len(node.input) != 2 or node.input[1] not in scalars:
        return node
    return helper.make_node("Clip", [node.input[0], "", node.input[1]], list(node.output), name=node.name)


def _renamed(node, old, new):
    n = onnx.NodeProto()
    n.CopyFrom(node)
    for k, i in enumerate(n.input):
        if i == old:
            n.input[k] = new
    return n


def check(model, cond, body, fixtures, cfg, seed=0):
    """(identical calls, calls, largest |eps(split) - eps(noise_pred)|)."""
    full, cs, bs = session(model), session(cond), session(body)
    steps, H, d = cfg["steps"], cfg["horizon"], cfg["latent_dim"]
    rng = np.random.default_rng(seed)
    latents = [rng.standard_normal((1, d)).astype(np.float32) for _ in range(3)]
    if (fixtures / "noise_latent.npy").exists():
        lat = np.load(fixtures / "noise_latent.npy").astype(np.float32)
        latents += [lat[i : i + 1] for i in range(min(3, lat.shape[0]))]
    same = total = 0
    worst = 0.0
    for z in latents:
        # The condition of every step of a cycle in one call, as the rover computes it.
        table = cs.run(["film"], {"timestep": np.arange(steps, dtype=np.float32), "latent": np.repeat(z, steps, 0)})[0]
        for k in range(steps):
            for b in (1, 8, 50, 200):
                x = (rng.standard_normal((b, H, 2)) * (1 + k % 3)).astype(np.float32)
                want = full.run(["eps"], {"sample": x, "timestep": np.array([k], np.float32), "latent": z})[0]
                got = bs.run(["eps"], {"sample": x, "film": table[k : k + 1]})[0]
                total += 1
                same += bool(np.array_equal(got, want))
                worst = max(worst, float(np.abs(got - want).max()))
    return same, total, worst


def split_dir(d):
    meta_path = d / "model.json"
    meta = json.loads(meta_path.read_text())
    rewritten = (meta.get("noise_pred_graph") or {}).get("rewritten_by", "")
    if not rewritten.endswith(NEEDS):
        print(f"{d}: noise_pred.onnx is not rewritten by {NEEDS} ({rewritten!r}): not split", file=sys.stderr)
        return False
    model = onnx.load(str(d / "noise_pred.onnx"))
    cond, body, width = split(model)
    same, total, worst = check(model, cond, body, d / "fixtures", meta["config"])
    print(f"{d}: split eps identical to noise_pred.onnx's in {same} of {total} calls (max abs difference {worst:.3g})")
    if same != total:
        print(f"{d}: not identical: not written", file=sys.stderr)
        return False
    onnx.save(cond, str(d / "noise_cond.onnx"))
    onnx.save(body, str(d / "noise_body.onnx"))
    meta["noise_split"] = {"split_by": f"rover/training/{TAG}", "film_width": width, "identical_calls_checked": total}
    meta_path.write_text(json.dumps(meta, indent=1) + "\n")
    return True


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", type=Path, help="model directories (noise_pred.onnx, model.json, fixtures/)")
    a = ap.parse_args()
    ok = all([split_dir(d) for d in a.dirs])
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()

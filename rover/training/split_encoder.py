"""Split System 1's exported `encoder.onnx` into a per-frame encoder and a head, so that the
rover encodes each camera frame once instead of once per cycle it stays in the context.

Why: the encoder takes the last C = 4 camera frames and the goal image every cycle and runs
the observation CNN (`FrameEncoder(3, d)` in train.py) on all C frames, although C - 1 of
them were encoded in the previous cycles. The CNN of a frame depends on that frame alone
(no batch statistics: GroupNorm is per sample), so its token can be kept.

What it writes, from the exported graph (no retraining, no torch):

- `frame_enc.onnx`: `frames` (F, 3, S, S), pixels 0..255 -> `tokens` (F, d): the graph's own
  pixel scaling (`x / 127.5 - 1`) and its observation CNN, nodes and weights copied.
- `encoder_head.onnx`: `tokens` (B, C, d), `last` (B, 3, S, S) (the newest context frame,
  pixels), `goal` (B, 3, S, S), `goal_mask` (B,) -> `latent` (B, d): everything else of the
  graph (the goal CNN on the newest frame and the goal, the transformer, the pooling).

`head(frame_enc(frames), last, goal, mask)` computes the same nodes on the same values as
`encoder(obs, goal, mask)`. It refuses to write the pair if their latents differ from the
original's by more than --tol (default 1e-5) on DIR/fixtures and on random inputs, and
records the split in model.json ("encoder_split"). The rover uses the pair where
model.json says so, and `encoder.onnx` otherwise (the plain path, kept to check the split
against: `Policy::set_split_encoder(false)`).

Usage (from the repository root):

    .venv/bin/python rover/training/split_encoder.py rover/models/base [rover/models/finetuned ...]
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, utils

TAG = "split_encoder.py v1"

# Tensor names in train.py's torch.onnx export of Encoder.forward.
OBS_NORM_DIV = "/enc/Div_output_0"  # obs / 127.5
OBS_NORM = "/enc/Sub_output_0"  # obs / 127.5 - 1
OBS_FRAMES = "/enc/Reshape_output_0"  # (B*C, 3, S, S) normalised frames
OBS_TOKENS_FLAT = "/enc/obs_enc/fc/Gemm_output_0"  # (B*C, d)
OBS_TOKENS = "/enc/Reshape_1_output_0"  # (B, C, d)
LAST_NORM = "/enc/Gather_1_output_0"  # normalised obs[:, -1]
GOAL_NORM = "/enc/Sub_1_output_0"  # goal / 127.5 - 1


def node_making(graph, name):
    for n in graph.node:
        if name in n.output:
            return n
    raise SystemExit(f"split_encoder: the graph has no node writing {name!r}: not train.py's export")


def constant_of(graph, name):
    for n in graph.node:
        if n.op_type == "Constant" and name in n.output:
            return n
    raise SystemExit(f"split_encoder: {name!r} is not a Constant")


def scaling(graph, src, dst, prefix):
    """Nodes computing dst = src / 127.5 - 1 with the export's own Div, Sub and constants."""
    div = node_making(graph, OBS_NORM_DIV)
    sub = node_making(graph, OBS_NORM)
    cdiv = constant_of(graph, div.input[1])
    csub = constant_of(graph, sub.input[1])
    nodes = []
    for c, new in ((cdiv, f"{prefix}/div_by"), (csub, f"{prefix}/sub_by")):
        n = onnx.NodeProto()
        n.CopyFrom(c)
        n.name = new
        del n.output[:]
        n.output.append(new)
        nodes.append(n)
    nodes.append(helper.make_node("Div", [src, f"{prefix}/div_by"], [f"{prefix}/scaled"], name=f"{prefix}/Div"))
    nodes.append(helper.make_node("Sub", [f"{prefix}/scaled", f"{prefix}/sub_by"], [dst], name=f"{prefix}/Sub"))
    return nodes


def value_info(name, dims):
    return helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, dims)


def extract(model, inputs, outputs):
    return utils.Extractor(onnx.shape_inference.infer_shapes(model)).extract_model(inputs, outputs)


def prepend(sub, nodes, new_inputs, replaced):
    """sub with the graph inputs `replaced` computed by `nodes` from `new_inputs`."""
    g = sub.graph
    keep = [i for i in g.input if i.name not in replaced]
    del g.input[:]
    g.input.extend(new_inputs + keep)
    old = list(g.node)
    del g.node[:]
    g.node.extend(nodes + old)
    return sub


def split(model, cfg):
    s, c, d = cfg["image_size"], cfg["context"], cfg["latent_dim"]
    g = model.graph
    for name in (OBS_FRAMES, OBS_TOKENS_FLAT, OBS_TOKENS, LAST_NORM, GOAL_NORM):
        node_making(g, name)
    frame = extract(model, [OBS_FRAMES], [OBS_TOKENS_FLAT])
    frame = prepend(frame, scaling(g, "frames", OBS_FRAMES, "/frame"), [value_info("frames", ["F", 3, s, s])], {OBS_FRAMES})
    frame.graph.output[0].name = OBS_TOKENS_FLAT
    frame.graph.node.append(helper.make_node("Identity", [OBS_TOKENS_FLAT], ["tokens"], name="/frame/out"))
    del frame.graph.output[:]
    frame.graph.output.append(value_info("tokens", ["F", d]))
    frame.graph.name = "frame_enc"

    head = extract(model, [OBS_TOKENS, LAST_NORM, GOAL_NORM, "goal_mask"], ["latent"])
    nodes = scaling(g, "last", LAST_NORM, "/last") + scaling(g, "goal", GOAL_NORM, "/goal")
    head = prepend(
        head,
        nodes,
        [value_info("tokens", ["B", c, d]), value_info("last", ["B", 3, s, s]), value_info("goal", ["B", 3, s, s])],
        {LAST_NORM, GOAL_NORM, OBS_TOKENS},
    )
    # The tokens come in under the name the rest of the graph reads.
    for n in head.graph.node:
        for k, i in enumerate(n.input):
            if i == OBS_TOKENS:
                n.input[k] = "tokens"
    head.graph.name = "encoder_head"
    for m in (frame, head):
        del m.opset_import[:]
        m.opset_import.extend(model.opset_import)
        m.ir_version = model.ir_version
        onnx.checker.check_model(m)
    return frame, head


def session(m):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])


def check(model, frame, head, fixtures, cfg, seed=0):
    """Largest |latent(split) - latent(encoder)| over the fixtures and random batches."""
    enc, fe, hd = session(model), session(frame), session(head)
    s, c = cfg["image_size"], cfg["context"]
    feeds = []
    if (fixtures / "obs.npy").exists():
        feeds.append(tuple(np.load(fixtures / f"{k}.npy").astype(np.float32) for k in ("obs", "goal", "goal_mask")))
    rng = np.random.default_rng(seed)
    for b in (1, 3, 8):
        obs = rng.integers(0, 256, size=(b, c, 3, s, s)).astype(np.float32)
        goal = rng.integers(0, 256, size=(b, 3, s, s)).astype(np.float32)
        mask = (rng.random(b) < 0.5).astype(np.float32)
        feeds.append((obs, goal, mask))
    worst = 0.0
    for obs, goal, mask in feeds:
        b = obs.shape[0]
        want = enc.run(["latent"], {"obs": obs, "goal": goal, "goal_mask": mask})[0]
        # One frame at a time, as the rover encodes them.
        tokens = np.stack([fe.run(["tokens"], {"frames": obs[i, j : j + 1]})[0][0] for i in range(b) for j in range(c)])
        tokens = tokens.reshape(b, c, -1)
        got = hd.run(["latent"], {"tokens": tokens, "last": obs[:, -1], "goal": goal, "goal_mask": mask})[0]
        worst = max(worst, float(np.abs(got - want).max()))
    return worst


def split_dir(d, tol):
    meta_path = d / "model.json"
    meta = json.loads(meta_path.read_text())
    model = onnx.load(str(d / "encoder.onnx"))
    frame, head = split(model, meta["config"])
    err = check(model, frame, head, d / "fixtures", meta["config"])
    print(f"{d}: split latent vs encoder.onnx, max abs error {err:.3g}")
    if not err <= tol:
        print(f"{d}: error above --tol {tol}: not written", file=sys.stderr)
        return False
    onnx.save(frame, str(d / "frame_enc.onnx"))
    onnx.save(head, str(d / "encoder_head.onnx"))
    meta["encoder_split"] = {"split_by": f"rover/training/{TAG}", "max_abs_err_vs_encoder": float(f"{err:.3g}")}
    meta_path.write_text(json.dumps(meta, indent=1) + "\n")
    return True


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", type=Path, help="model directories (encoder.onnx, model.json, fixtures/)")
    ap.add_argument("--tol", type=float, default=1e-5)
    a = ap.parse_args()
    ok = all([split_dir(d, a.tol) for d in a.dirs])
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()

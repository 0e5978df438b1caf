#!/usr/bin/env python3
"""A distance head that counts to the goal itself, on a shipped model's own encoder.

The recipe-v3 head counts the frames left until the expert drive *entered* the goal
tolerance (`sim/expert` stopped there), so its zero is the tolerance's edge, and a rover
that declares arrival at a small estimate is as often just outside the tolerance as just
inside (`docs/results.md`, "Arrival on the test worlds"). This tool retrains only the
distance head, on drives that go on to the flag (`gen-drives --end-within 0.3`), with the
label "frames left until the drive's end": zero at the goal itself, about five frames at
the tolerance's edge. The encoder and the noise predictor are the shipped model's,
unchanged (their ONNX files are copied byte for byte), so a rover with the new head samples
and selects exactly as with the old one and differs only in when it declares arrival.

    .venv/bin/python rover/training/dist_head.py \\
        --model rover/models/v3-base-s0 --data /work/data/train-to-goal \\
        --out rover/models/v5-base-s0 --steps 4000 --seed 0

Steps: the latents of every training and held-out frame, once with the drive's deploy-style
goal image (label: frames left, capped at `max_goal_distance`) and once with a future frame
of the same drive as goal (label: the frames between), from the shipped `encoder.onnx` in
ONNX Runtime (cached beside the data, or in `--cache`); then the head, initialised from the shipped
`dist.onnx`, trained on the training drives' latents for `--steps` Adam steps (one thread,
seeded: a rerun on the same machine gives the same head); then `dist.onnx` exported, the
model directory written (the shipped files, the new head, `model.json` with the recipe and
the held-out figures, fixtures' `distance.npy` recomputed).
"""

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train  # noqa: E402  (the data loader, the configuration and the head's shape)


def head_from_onnx(path):
    """The shipped head as a torch module: its three Gemm nodes (`train.py export` writes
    each Linear as one Gemm with transB = 1) give the Linear layers' weights."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    gemms = [n for n in m.graph.node if n.op_type == "Gemm"]
    head = train.DistHead()
    linears = [l for l in head.net if isinstance(l, nn.Linear)]
    if len(gemms) != len(linears) or any(
        len(n.input) != 3 or not any(a.name == "transB" and a.i == 1 for a in n.attribute) for n in gemms
    ):
        sys.exit(f"{path}: not the head train.py exports ({len(linears)} Gemm nodes with bias and transB = 1)")
    with torch.no_grad():
        for node, lin in zip(gemms, linears):
            lin.weight.copy_(torch.from_numpy(inits[node.input[1]].copy()))
            lin.bias.copy_(torch.from_numpy(inits[node.input[2]].copy()))
    return head


def latents(model_dir, data, idx, kind, rng, batch=256):
    """Latents and labels of frames `idx` with the deploy goal (kind 'deploy') or a future
    frame (kind 'future') as goal, from the shipped encoder in ONNX Runtime."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(model_dir / "encoder.onnx"), so, providers=["CPUExecutionProvider"])
    zs, ys = [], []
    p = 1.0 if kind == "deploy" else 0.0
    for i in range(0, len(idx), batch):
        b = idx[i : i + batch]
        obs, goal, _, _, dist = data.batch(b, rng, deploy_goal_prob=p, mask_prob=0.0)
        z = sess.run(
            None,
            {"obs": obs.numpy(), "goal": goal.numpy(), "goal_mask": np.zeros(len(b), np.float32)},
        )[0]
        zs.append(z)
        ys.append(dist.numpy())
    return np.concatenate(zs), np.concatenate(ys)


def figures(head, z, y, near, inside):
    with torch.no_grad():
        est = head(torch.from_numpy(z)).numpy()
    ok = y >= 0
    err = np.abs(est - y)
    return {
        "mae_steps": float(err[ok].mean()),
        "mae_steps_last20": float(err[ok & near].mean()),
        "mae_steps_inside_tolerance": float(err[ok & inside].mean()) if (ok & inside).any() else None,
        "frames": int(ok.sum()),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, type=Path, help="the shipped model directory (encoder, noise predictor, head)")
    ap.add_argument("--data", required=True, type=Path, help="gen-drives directory of drives that go on to the flag")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tolerance", type=float, default=1.0, help="goal tolerance (m), for the held-out figures")
    ap.add_argument("--arrival-steps", type=float, default=None,
                    help="the arrival threshold chosen for the head on the validation worlds, written into model.json")
    ap.add_argument("--cache", type=Path, default=None, help="where the latents are kept (default: the data directory)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    index = json.loads((args.data / "index.json").read_text())
    end = index.get("end_within_m")
    if end is None:
        sys.exit(f"{args.data}: its drives end at the goal tolerance (no end_within_m); generate them with gen-drives --end-within")
    meta = json.loads((args.model / "model.json").read_text())
    for k, v in meta["config"].items():
        if k in train.CONFIG:
            train.CONFIG[k] = v
    train.CONFIG["deploy_distance_label"] = True
    data = train.Drives([str(args.data)])
    # Kept beside the data, never in the model directory or the repository.
    cache = args.cache or args.data
    cache.mkdir(parents=True, exist_ok=True)
    cpath = cache / f"latents-{args.model.name}-seed{args.seed}.npz"
    t0 = time.time()
    if cpath.exists():
        c = dict(np.load(cpath))
        print(f"latents from {cpath}", flush=True)
    else:
        rng = np.random.default_rng(1000 + args.seed)
        c = {}
        for split, idx in (("train", data.train_idx), ("val", data.val_idx)):
            for kind in ("deploy", "future"):
                z, y = latents(args.model, data, idx, kind, rng)
                c[f"{split}_{kind}_z"], c[f"{split}_{kind}_y"] = z, y
                c[f"{split}_{kind}_idx"] = idx
                print(f"{split} {kind}: {len(idx)} latents, {time.time() - t0:.0f} s", flush=True)
        np.savez(cpath, **c)
    # Held-out masks: the last 20 frames of a drive, and frames inside the tolerance.
    poses = []
    for e in index["drives"]:
        if e["written"]:
            poses.append((np.load(args.data / e["dir"] / "poses.npy"), np.array(e["goal"])))
    pose_all = np.concatenate([p[:, :2] for p, _ in poses])
    goal_all = np.concatenate([np.repeat(g[None], len(p), 0) for p, g in poses])
    gdist = np.linalg.norm(pose_all - goal_all, axis=1)
    vi = c["val_deploy_idx"]
    left = data.lens[data.drive_of[vi]] - 1 - data.local[vi]
    near, inside = left < 20, gdist[vi] <= args.tolerance

    shipped = head_from_onnx(args.model / "dist.onnx")
    before = figures(shipped, c["val_deploy_z"], c["val_deploy_y"], near, inside)
    head = head_from_onnx(args.model / "dist.onnx")
    z = torch.from_numpy(np.concatenate([c["train_deploy_z"], c["train_future_z"]]))
    y = torch.from_numpy(np.concatenate([c["train_deploy_y"], c["train_future_y"]]))
    ok = y >= 0
    z, y = z[ok], y[ok]
    opt = torch.optim.Adam(head.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    gen = torch.Generator().manual_seed(args.seed)
    D = train.CONFIG["max_goal_distance"]
    for step in range(args.steps):
        b = torch.randint(0, len(y), (args.batch,), generator=gen)
        loss = (((head(z[b]) - y[b]) / D) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 1000 == 999:
            print(f"step {step + 1} loss {loss.item():.5f}", flush=True)
    head.eval()
    after = figures(head, c["val_deploy_z"], c["val_deploy_y"], near, inside)
    future = figures(head, c["val_future_z"], c["val_future_y"], near, np.zeros_like(near))
    future.pop("mae_steps_inside_tolerance")
    future.pop("mae_steps_last20")
    print("held out, deploy goals: shipped head", json.dumps(before), flush=True)
    print("held out, deploy goals: new head", json.dumps(after), flush=True)

    out = args.out
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(args.model, out)
    lat = torch.randn(2, train.CONFIG["latent_dim"])
    torch.onnx.export(
        head,
        (lat,),
        str(out / "dist.onnx"),
        input_names=["latent"],
        output_names=["distance"],
        dynamic_axes={"latent": {0: "batch"}, "distance": {0: "batch"}},
        opset_version=17,
        dynamo=False,
    )
    import onnxruntime as ort

    sess = ort.InferenceSession(str(out / "dist.onnx"), providers=["CPUExecutionProvider"])
    fl = np.load(out / "fixtures" / "latent.npy")
    np.save(out / "fixtures" / "distance.npy", sess.run(None, {"latent": fl})[0])
    with torch.no_grad():
        torch_est = head(torch.from_numpy(c["val_deploy_z"][:256])).numpy()
    ort_est = sess.run(None, {"latent": c["val_deploy_z"][:256]})[0]
    meta["name"] = out.name
    meta["distance_head"] = {
        "recipe": "dist_head.py: the head alone retrained on the shipped encoder's latents",
        "from_model": args.model.name,
        "label": f"frames left until the expert drive ended within {end} m of the goal (capped at {D})",
        "data": f'{args.data} (gen-drives --end-within {end}, rover/training/README.md "v5")',
        "data_frames": int(data.lens.sum()),
        "steps": args.steps,
        "batch": args.batch,
        "lr": args.lr,
        "seed": args.seed,
        "held_out_deploy_shipped_head": before,
        "held_out_deploy": after,
        "held_out_future": future,
        "torch_vs_onnxruntime_max_abs": float(np.abs(torch_est - ort_est).max()),
    }
    if args.arrival_steps is not None:
        meta["arrival_steps"] = args.arrival_steps
    (out / "model.json").write_text(json.dumps(meta, indent=1))
    print(f"wrote {out} ({time.time() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()

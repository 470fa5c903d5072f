"""Trains one segmentation U-Net on samples exported by
`cardiofuse segmentation dataset`, exports it to ONNX and writes its model card.

    python training/train.py --data DIR [DIR ...] --task cta|spect --out models --seed 7

Several exports (e.g. one per phantom family) train one network together.
The split is by patient: the last `--val-cases` cases of each export are held out
for validation (the held-out *test* figures on the card come from
`cardiofuse eval segmentation` on a separate cohort, see make_models.py).
"""
import argparse
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from unet import UNet

TASKS = {
    # name, card file stem, U-Net width, crop used in training (None: whole image)
    "cta": {"name": "cta-lv-rv-unet", "stem": "cta_unet", "base": 8, "crop": 80},
    "spect": {"name": "spect-polar-lv-unet", "stem": "spect_unet", "base": 8, "crop": None},
}


def dice_per_class(pred, target, classes):
    out = []
    for c in range(1, classes):
        p, t = pred == c, target == c
        denom = p.sum() + t.sum()
        out.append(float(2.0 * (p & t).sum() / denom) if denom > 0 else float("nan"))
    return out


def soft_dice_loss(logits, target, classes):
    prob = logits.softmax(1)
    onehot = F.one_hot(target.long(), classes).permute(0, 3, 1, 2).float()
    dims = (0, 2, 3)
    inter = (prob * onehot).sum(dims)
    denom = prob.sum(dims) + onehot.sum(dims)
    return 1.0 - ((2 * inter + 1.0) / (denom + 1.0))[1:].mean()


def crops(images, targets, size, rng):
    """Random size×size crops; 70% centred near foreground, 30% anywhere."""
    n, h, w = images.shape
    xi = np.empty((n, size, size), np.float32)
    xt = np.empty((n, size, size), np.uint8)
    for s in range(n):
        fg = np.argwhere(targets[s] > 0)
        if len(fg) and rng.random() < 0.7:
            cy, cx = fg[rng.integers(len(fg))]
            y0 = int(np.clip(cy - size // 2 + rng.integers(-size // 4, size // 4 + 1), 0, h - size))
            x0 = int(np.clip(cx - size // 2 + rng.integers(-size // 4, size // 4 + 1), 0, w - size))
        else:
            y0, x0 = rng.integers(0, h - size + 1), rng.integers(0, w - size + 1)
        xi[s] = images[s, y0:y0 + size, x0:x0 + size]
        xt[s] = targets[s, y0:y0 + size, x0:x0 + size]
    return xi, xt


def predict(model, images, batch=32):
    model.eval()
    out = []
    with torch.no_grad():
        for s in range(0, len(images), batch):
            x = torch.from_numpy(images[s:s + batch][:, None])
            out.append(model(x).argmax(1).numpy().astype(np.uint8))
    return np.concatenate(out) if out else np.zeros((0,) + images.shape[1:], np.uint8)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, type=Path, nargs="+",
                    help="export folders (one per family); validation takes the last cases of each")
    ap.add_argument("--task", required=True, choices=TASKS)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--spec", default=Path(__file__).with_name("spec.json"), type=Path)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--val-cases", type=int, default=3)
    ap.add_argument("--time-budget-s", type=float, default=1e9,
                    help="stop after the epoch that passes this wall time")
    ap.add_argument("--version", default="1.0.0")
    ap.add_argument("--provenance", default="{}", help="JSON merged into the card's training record")
    args = ap.parse_args()

    torch.set_num_threads(1)  # the machine is shared: one core
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    task = TASKS[args.task]
    spec = json.loads(args.spec.read_text())[args.task]
    classes = len(spec["classes"])

    parts = {"xtr": [], "ytr": [], "xva": [], "yva": []}
    n_cases = 0
    for folder in args.data:
        images = np.load(folder / f"{args.task}_images.npy")
        targets = np.load(folder / f"{args.task}_targets.npy")
        case = np.load(folder / f"{args.task}_case.npy")
        n = int(case.max()) + 1
        n_cases += n
        val = case >= n - args.val_cases
        parts["xtr"].append(images[~val])
        parts["ytr"].append(targets[~val])
        parts["xva"].append(images[val])
        parts["yva"].append(targets[val])
    xtr, ytr, xva, yva = (np.concatenate(parts[k]) for k in ("xtr", "ytr", "xva", "yva"))
    n_val = args.val_cases * len(args.data)
    print(f"{args.task}: {len(xtr)} training / {len(xva)} validation images "
          f"({n_cases - n_val} / {n_val} cases), {xtr.shape[1:]} px", flush=True)

    model = UNet(classes, base=task["base"])
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=args.epochs)
    # class weights against the background's majority
    freq = np.bincount(ytr.ravel(), minlength=classes).astype(np.float64)
    weight = torch.tensor((freq.sum() / np.maximum(freq, 1)) ** 0.5, dtype=torch.float32)
    weight = weight / weight.mean()
    start = time.time()
    epochs_run = 0
    history = []
    for epoch in range(args.epochs):
        model.train()
        order = rng.permutation(len(xtr))
        total = 0.0
        for s in range(0, len(order), args.batch):
            idx = order[s:s + args.batch]
            xb, yb = xtr[idx], ytr[idx]
            if task["crop"]:
                xb, yb = crops(xb, yb, task["crop"], rng)
            # mild intensity jitter: scanners and reconstructions differ
            gain = rng.uniform(0.9, 1.1, size=(len(xb), 1, 1)).astype(np.float32)
            xb = np.clip(xb * gain + rng.normal(0, 0.02, xb.shape).astype(np.float32), 0, 1)
            x = torch.from_numpy(xb[:, None])
            y = torch.from_numpy(yb.astype(np.int64))
            logits = model(x)
            loss = F.cross_entropy(logits, y, weight=weight) + soft_dice_loss(logits, y, classes)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        sched.step()
        epochs_run += 1
        vd = dice_per_class(predict(model, xva), yva, classes) if len(xva) else []
        history.append({"epoch": epoch + 1, "loss": total / len(xtr), "val_dice": vd})
        print(f"epoch {epoch + 1}: loss {total / len(xtr):.4f} val dice {vd} "
              f"({time.time() - start:.0f} s)", flush=True)
        if time.time() - start > args.time_budget_s:
            print("time budget reached", flush=True)
            break

    model.eval()
    args.out.mkdir(parents=True, exist_ok=True)
    onnx_path = args.out / f"{task['stem']}.onnx"
    h, w = spec["input_size"]
    dummy = torch.zeros(2, 1, h, w)
    torch.onnx.export(model, (dummy,), str(onnx_path), input_names=["image"], output_names=["logits"],
                      dynamic_axes={"image": {0: "batch"}, "logits": {0: "batch"}},
                      opset_version=17, dynamo=False)
    # the exported graph must reproduce PyTorch
    import onnxruntime as ort
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    probe = torch.from_numpy(xva[:3] if len(xva) else xtr[:3])[:, None]
    with torch.no_grad():
        ref = model(probe).numpy()
    got = sess.run(None, {"image": probe.numpy()})[0]
    max_diff = float(np.abs(ref - got).max())
    assert max_diff < 1e-3, f"ONNX export differs from PyTorch by {max_diff}"
    sha = hashlib.sha256(onnx_path.read_bytes()).hexdigest()
    final_val = history[-1]["val_dice"] if history else []
    card = {
        "name": task["name"],
        "version": args.version,
        "file": onnx_path.name,
        "sha256": sha,
        **spec,
        "onnx": {"opset": 17, "input": "image [batch, 1, H, W] float32",
                 "output": "logits [batch, classes, H, W] float32 (softmax → probabilities)"},
        "architecture": {"kind": "2D U-Net", "base_channels": task["base"], "depth": 3,
                         "parameters": int(sum(p.numel() for p in model.parameters()))},
        "training": {
            "seed": args.seed, "epochs": epochs_run, "batch": args.batch, "lr": args.lr,
            "optimiser": "Adam, cosine schedule", "loss": "weighted cross-entropy + soft Dice",
            "train_crop": task["crop"], "training_images": int(len(xtr)),
            "validation_images": int(len(xva)), "validation_cases": args.val_cases,
            "wall_seconds": round(time.time() - start, 1), "torch": torch.__version__,
            "history": history, **json.loads(args.provenance),
        },
        "metrics": {"validation_dice_per_class": dict(zip(spec["classes"][1:], final_val)),
                    "onnx_vs_torch_max_abs_logit_diff": max_diff},
    }
    (args.out / f"{task['stem']}.json").write_text(json.dumps(card, indent=2) + "\n")
    print(f"wrote {onnx_path} ({onnx_path.stat().st_size} bytes, sha256 {sha})", flush=True)


if __name__ == "__main__":
    main()

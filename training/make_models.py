"""Reproduces models/ from nothing but this repository, in one seeded command:

    training/.venv/bin/python training/make_models.py

1. `cardiofuse segmentation dataset` generates the training cohort (phantom preset
   `small`, base seed 1, the per-case seeds of `cardiofuse phantom cohort`) and cuts
   network-ready samples with the service's own pre-processing.
2. train.py trains the SPECT polar U-Net and the CTA slice U-Net (one CPU thread),
   exports ONNX (opset 17, dynamic batch) and writes the model cards.
3. `cardiofuse eval segmentation` runs the exported models through ONNX Runtime on
   held-out cohorts (other seed) and the figures are written into the cards.
"""
import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


def run(cmd, **kw):
    print("+", " ".join(str(c) for c in cmd), flush=True)
    return subprocess.run([str(c) for c in cmd], check=True, cwd=ROOT, **kw)


def ort_dylib():
    import onnxruntime
    capi = Path(onnxruntime.__file__).parent / "capi"
    libs = sorted(capi.glob("libonnxruntime.so.*"))
    if not libs:
        sys.exit(f"no libonnxruntime.so.* in {capi}")
    return libs[0]


_U64 = (1 << 64) - 1


def _mix(z):
    """SplitMix64 finaliser, as src/phantom/rng.rs `mix`."""
    z = (z + 0x9E3779B97F4A7C15) & _U64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _U64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _U64
    return z ^ (z >> 31)


def cohort_case_seed(base_seed, index):
    """Seed of case `index` of a cohort, as src/phantom/rng.rs `cohort_case_seed` (a Rust test
    checks the committed cards' `case_seeds` against it)."""
    return _mix(base_seed ^ _mix((index * 0x2545F4914F6CDD1D) & _U64))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--train-cases", type=int, default=24)
    ap.add_argument("--train-seed", type=int, default=1, help="basic-family training cohort seed")
    ap.add_argument("--clinical-train-cases", type=int, default=20)
    ap.add_argument("--clinical-train-seed", type=int, default=6,
                    help="clinical-family training cohort seed")
    ap.add_argument("--clinical-heldout-seed", type=int, default=8)
    ap.add_argument("--clinical-heldout-small", type=int, default=8)
    ap.add_argument("--clinical-heldout-standard", type=int, default=3)
    ap.add_argument("--heldout-seed", type=int, default=2)
    ap.add_argument("--heldout-small", type=int, default=8)
    ap.add_argument("--heldout-standard", type=int, default=6)
    ap.add_argument("--seed", type=int, default=7, help="training seed (weights, batches)")
    ap.add_argument("--cta-epochs", type=int, default=24)
    ap.add_argument("--spect-epochs", type=int, default=40)
    ap.add_argument("--cta-budget-s", type=float, default=1800)
    ap.add_argument("--data", type=Path, default=ROOT / "training" / "data")
    ap.add_argument("--out", type=Path, default=ROOT / "models")
    ap.add_argument("--skip-train", action="store_true", help="only re-run the held-out evaluation")
    args = ap.parse_args()

    # release: the held-out timings go into the cards
    run(["cargo", "build", "--release", "--quiet"])
    exe = ROOT / "target" / "release" / "cardiofuse"
    env = dict(os.environ, ORT_DYLIB_PATH=str(ort_dylib()))
    if not args.skip_train:
        # domain randomisation: both phantom families, one export each
        cohorts = [("basic", args.train_seed, args.train_cases),
                   ("clinical", args.clinical_train_seed, args.clinical_train_cases)]
        folders, data = [], []
        for family, seed, count in cohorts:
            if count == 0:
                continue
            folder = args.data / family
            command = (f"cardiofuse segmentation dataset --preset small --family {family} "
                       f"--seed {seed} --count {count}")
            run([exe, "segmentation", "dataset", "--preset", "small", "--family", family,
                 "--seed", seed, "--count", count, "--out", folder])
            folders.append(folder)
            exported_family, version = json.loads((folder / "export.json").read_text())["generator"]
            assert exported_family == family, (exported_family, family)
            data.append({"generator": "cardiofuse phantom (preset small)", "family": family,
                         "generator_version": version,
                         "cohort_seed": seed, "cases": count,
                         # every training patient, so `cardiofuse eval` can refuse cohorts that share one
                         "case_seeds": [cohort_case_seed(seed, i) for i in range(count)],
                         "command": command})
        provenance = json.dumps({
            "data": data,
            "command": "training/.venv/bin/python training/make_models.py " + " ".join(sys.argv[1:]),
        })
        # the two networks train side by side, one CPU thread each
        jobs = [
            [PY, "training/train.py", "--data", *folders, "--task", "spect", "--out", args.out,
             "--seed", args.seed, "--epochs", args.spect_epochs, "--provenance", provenance],
            [PY, "training/train.py", "--data", *folders, "--task", "cta", "--out", args.out,
             "--seed", args.seed, "--epochs", args.cta_epochs, "--time-budget-s", args.cta_budget_s,
             "--provenance", provenance],
        ]
        procs = []
        for cmd in jobs:
            print("+", " ".join(str(c) for c in cmd), flush=True)
            procs.append(subprocess.Popen([str(c) for c in cmd], cwd=ROOT))
        for p, cmd in zip(procs, jobs):
            if p.wait() != 0:
                sys.exit(f"training failed: {cmd[4:6]}")
    reports = {}
    args.data.mkdir(parents=True, exist_ok=True)
    heldout = [("basic", args.heldout_seed, "small", args.heldout_small),
               ("basic", args.heldout_seed, "standard", args.heldout_standard),
               ("clinical", args.clinical_heldout_seed, "small", args.clinical_heldout_small),
               ("clinical", args.clinical_heldout_seed, "standard", args.clinical_heldout_standard)]
    for family, seed, preset, count in heldout:
        if count == 0:
            continue
        # the basic rows keep their old keys ("small", "standard")
        key = preset if family == "basic" else f"{family}_{preset}"
        report = args.data / f"heldout_{key}.json"
        command = (f"cardiofuse eval segmentation --preset {preset} --family {family} "
                   f"--seed {seed} --count {count}")
        run([exe, "eval", "segmentation", "--preset", preset, "--family", family, "--seed", seed,
             "--count", count, "--cta-card", args.out / "cta_unet.json",
             "--spect-card", args.out / "spect_unet.json", "--out", report],
            env=env, stdout=subprocess.DEVNULL)
        reports[key] = (command, json.loads(report.read_text()))
    for stem, keys in [("cta_unet", ["mean_cta_lv_dice", "mean_cta_rv_dice", "mean_cta_lv_surface_mm",
                                     "mean_cta_seconds"]),
                       ("spect_unet", ["mean_spect_lv_dice", "mean_spect_lv_surface_mm",
                                       "mean_spect_seconds"])]:
        path = args.out / f"{stem}.json"
        card = json.loads(path.read_text())
        held = {}
        for key, (command, r) in reports.items():
            held[key] = {
                "command": command,
                "cases": len(r["cases"]),
                "failed_cases": [c["case"] for c in r["cases"] if c.get("error")],
                **{k: r[k] for k in keys},
                "build": "release profile, ONNX Runtime CPU, 2 intra-op threads",
            }
        card.setdefault("metrics", {})["held_out"] = held
        path.write_text(json.dumps(card, indent=2) + "\n")
        print(stem, json.dumps(held, indent=2), flush=True)


if __name__ == "__main__":
    main()

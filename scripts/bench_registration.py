#!/usr/bin/env python3
"""Side-by-side fine-registration benchmark: cardiofuse vs the Python peers.

Creates its own virtual environment (.venv-bench: probreg==0.3.8, pycpd,
open3d), writes one coarse-aligned case as `x y z` files, runs the SAME files
through open3d (ICP, scaled ICP), probreg (CPD rigid/affine), pycpd (CPD
rigid/affine) and `cardiofuse register`, and prints times, time ratios and
accuracy. Everything runs on one thread (BLAS/OpenMP pinned, `--threads 1`).

The case (same recipe as benches/registration.rs, drawn with numpy): an
LV-sized ellipsoidal shell with an asymmetric bulge; target = N samples,
smoothly warped, mapped by a known similarity (5 deg, scale 1.04, 3.5 mm),
plus 0.3 mm noise; source = M independent samples of the unwarped shell.
Accuracy: mean |T(s) - T_true(s)| over source points ("true_mm"; rigid
models keep the warp's non-affine part) and RMS nearest-target distance.

Usage: python3 scripts/bench_registration.py [--target-points 10000]
       [--source-points 3000] [--cardiofuse target/release/cardiofuse]
       [--skip-slow]   (skip the dense probreg/pycpd CPD runs)
       [--only "probreg cpd affine"]...   (only peers whose name contains the text)
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VENV = ROOT / ".venv-bench"
PEERS = ["probreg==0.3.8", "pycpd", "open3d", "numpy"]
ONE_THREAD = {k: "1" for k in ["OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                               "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"]}


def ensure_venv():
    """Re-executes this script inside .venv-bench (created on first use)."""
    py = VENV / "bin" / "python"
    if Path(sys.prefix).resolve() == VENV.resolve():
        return
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                    *PEERS], check=True)
    env = dict(os.environ, **ONE_THREAD)
    os.execve(str(py), [str(py), __file__, *sys.argv[1:]], env)


def make_case(np, n_target, n_source):
    def shell(n, seed):
        rng = np.random.default_rng(seed)
        z = rng.uniform(-1, 1, n)
        phi = rng.uniform(0, 2 * np.pi, n)
        r = np.sqrt(1 - z * z)
        d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
        bulge = 1 + 0.15 * np.maximum(d[:, 0] + 0.5 * d[:, 1], 0) ** 2 + 0.05 * d[:, 2] * d[:, 1]
        return d * np.array([36.0, 28.0, 22.0]) * bulge[:, None] + np.array([10.0, -20.0, 30.0])

    def warp(p):
        return p + np.stack([2.0 * np.sin(p[:, 1] / 25), 1.5 * np.cos(p[:, 2] / 20),
                             1.0 * np.sin(p[:, 0] / 30)], axis=1)

    axis = np.array([0.04, -0.05, 0.06])
    angle = np.linalg.norm(axis)
    k = axis / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rot = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
    scale, trans = 1.04, np.array([2.0, -1.5, 2.5])

    def truth(p):
        return scale * warp(p) @ rot.T + trans

    rng = np.random.default_rng(7)
    target = truth(shell(n_target, 11)) + rng.normal(0, 0.3, (n_target, 3))
    source = shell(n_source, 12)
    return source, target, truth(source)


def rms_nearest(np, moved, target):
    best = np.empty(len(moved))
    for i in range(0, len(moved), 512):
        d2 = ((moved[i:i + 512, None, :] - target[None, :, :]) ** 2).sum(-1)
        best[i:i + 512] = d2.min(1)
    return float(np.sqrt(best.mean()))


def timed(fn):
    start = time.perf_counter()
    moved = fn()
    return time.perf_counter() - start, moved


def main():
    ensure_venv()
    import numpy as np

    ap = argparse.ArgumentParser()
    ap.add_argument("--target-points", type=int, default=10000)
    ap.add_argument("--source-points", type=int, default=3000)
    ap.add_argument("--cardiofuse", default=str(ROOT / "target" / "release" / "cardiofuse"))
    ap.add_argument("--skip-slow", action="store_true")
    ap.add_argument("--only", action="append", default=[],
                    help="run only the peers whose name contains this text (repeatable)")
    args = ap.parse_args()

    source, target, truth = make_case(np, args.target_points, args.source_points)
    work = Path(tempfile.mkdtemp(prefix="cf-bench-"))
    np.savetxt(work / "source.txt", source, fmt="%.17g")
    np.savetxt(work / "target.txt", target, fmt="%.17g")
    src = np.loadtxt(work / "source.txt")
    tgt = np.loadtxt(work / "target.txt")

    def cardiofuse(method, params):
        out = work / f"{method}.json"
        moved = work / f"{method}_moved.txt"
        cmd = [args.cardiofuse, "register", "--source", str(work / "source.txt"),
               "--target", str(work / "target.txt"), "--method", method,
               "--params", json.dumps(params), "--out", str(out), "--threads", "1",
               "--apply", str(work / "source.txt"), "--apply-out", str(moved)]
        subprocess.run(cmd, check=True)
        report = json.loads(out.read_text())
        return report["registration_time_s"], np.loadtxt(moved)

    import open3d as o3d
    reg = o3d.pipelines.registration

    def o3d_icp(with_scaling):
        def run():
            s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
            t = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
            r = reg.registration_icp(
                s, t, 10.0, np.eye(4),
                reg.TransformationEstimationPointToPoint(with_scaling=with_scaling),
                reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                           max_iteration=50))
            m = np.asarray(r.transformation)
            return src @ m[:3, :3].T + m[:3, 3]
        return run

    def probreg_cpd(kind):
        def run():
            from probreg import cpd
            r = cpd.registration_cpd(src, tgt, tf_type_name=kind, w=0.0, maxiter=150, tol=1e-5)
            return r.transformation.transform(src)
        return run

    def pycpd_cpd(kind):
        def run():
            import pycpd
            cls = pycpd.RigidRegistration if kind == "rigid" else pycpd.AffineRegistration
            r = cls(X=tgt, Y=src, max_iterations=150, tolerance=1e-5, w=0.0)
            moved, _ = r.register()
            return moved
        return run

    # (cardiofuse method, its params, peer name, peer runner, slow?)
    cases = [
        ("icp", {"max_correspondence_distance": 10.0}, "open3d icp", o3d_icp(False), False),
        ("sicp", {"max_correspondence_distance": 10.0}, "open3d icp+scale", o3d_icp(True),
         False),
        ("cpd-rigid", {}, "probreg cpd rigid", probreg_cpd("rigid"), True),
        ("cpd-rigid", {}, "pycpd rigid", pycpd_cpd("rigid"), True),
        ("cpd-affine", {}, "probreg cpd affine", probreg_cpd("affine"), True),
        ("cpd-affine", {}, "pycpd affine", pycpd_cpd("affine"), True),
    ]
    print(f"case: target {len(tgt)} / source {len(src)} points, 1 thread, files in {work}")
    header = (f"{'method':<11} {'peer':<19} {'peer_s':>8} {'cf_s':>8} {'ratio':>7} "
              f"{'peer_true':>9} {'cf_true':>8} {'peer_rms':>8} {'cf_rms':>7}")
    print(header)
    done = {}
    for method, params, peer, runner, slow in cases:
        if slow and args.skip_slow:
            continue
        if args.only and not any(o in peer for o in args.only):
            continue
        if method not in done:
            done[method] = cardiofuse(method, params)
        cf_s, cf_moved = done[method]
        peer_s, peer_moved = timed(runner)
        err = lambda m: float(np.linalg.norm(m - truth, axis=1).mean())
        print(f"{method:<11} {peer:<19} {peer_s:>8.3f} {cf_s:>8.4f} {peer_s / cf_s:>7.1f} "
              f"{err(peer_moved):>9.3f} {err(cf_moved):>8.3f} "
              f"{rms_nearest(np, peer_moved, tgt):>8.3f} {rms_nearest(np, cf_moved, tgt):>7.3f}",
              flush=True)


if __name__ == "__main__":
    main()

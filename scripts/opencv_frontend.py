#!/usr/bin/env python3
"""OpenCV's front end on the same images as `spherevo bench`, and the ratios.

Runs OpenCV (opencv-python-headless, one thread) on the image pairs of the
front-end bench, exported by `cargo run --release --example frontend_pairs -- DIR`
(PNGs named as `spherevo sim --out DIR` names them, plus `pairs.csv`: spherevo's
corners of every first image and their ground-truth positions in the second):

- goodFeaturesToTrack(img_a, 300, qualityLevel=0.01, minDistance=10) (blockSize 3);
- calcOpticalFlowPyrLK(img_a, img_b, pts) with winSize 21x21, maxLevel 2 (3 levels),
  criteria COUNT|EPS 30 / 0.01, on spherevo's corners (so both trackers see the
  same points); one call builds both pyramids (and the previous one's
  derivatives). spherevo's `klt_ms_per_image` builds only the new image's
  pyramid; the Python binding cannot pass prebuilt pyramids, so the script also
  times buildOpticalFlowPyramid(img_a, 21x21, 2, withDerivatives=True) and
  reports the call minus that as OpenCV's cost with the previous pyramid kept
  (an estimate, for the stricter ratio);
- median endpoint error of the tracked points (status 1) against the ground truth.

Then it takes spherevo's figures from `spherevo bench --json` (runs the release
binary, or reads `--spherevo-json FILE`) and prints OpenCV's figures, spherevo's and
the ratios spherevo / OpenCV (the targets: <= 0.5 for corners and KLT, and
spherevo's median endpoint error <= 0.05 px).

Usage: scripts/opencv_frontend.py [--dir DIR] [--reps N] [--spherevo-json FILE]
"""

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import time
from collections import defaultdict

import cv2
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def export_pairs(directory):
    subprocess.run(
        ["cargo", "run", "--release", "--quiet", "--example", "frontend_pairs", "--", directory],
        cwd=ROOT,
        check=True,
    )


def load_pairs(directory):
    path = os.path.join(directory, "pairs.csv")
    groups = defaultdict(lambda: {"pts": [], "gt": []})
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            key = (int(row["camera"]), int(row["frame_a"]), int(row["frame_b"]))
            groups[key]["pts"].append((float(row["x"]), float(row["y"])))
            gt = None
            if row["x_gt"] and row["y_gt"]:
                gt = (float(row["x_gt"]), float(row["y_gt"]))
            groups[key]["gt"].append(gt)
    pairs = []
    for (cam, fa, fb), g in sorted(groups.items()):
        imgs = []
        for n in (fa, fb):
            p = os.path.join(directory, f"cam{cam}", f"{n:06}.png")
            img = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
            if img is None:
                sys.exit(f"{p}: cannot read the image")
            imgs.append(img)
        pts = np.array(g["pts"], dtype=np.float32).reshape(-1, 1, 2)
        pairs.append((imgs[0], imgs[1], pts, g["gt"]))
    if not pairs:
        sys.exit(f"{path}: no image pairs")
    return pairs


def ms(t0):
    return (time.perf_counter() - t0) * 1e3


def run_opencv(pairs, reps):
    cv2.setNumThreads(1)
    win, max_level = (21, 21), 2
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    corners_ms, lk_ms, prev_pyr_ms, epe = [], [], [], []
    found = []
    for a, b, pts, gt in pairs:
        c = cv2.goodFeaturesToTrack(a, 300, 0.01, 10)
        found.append(0 if c is None else len(c))
        for _ in range(reps):
            t0 = time.perf_counter()
            cv2.goodFeaturesToTrack(a, 300, 0.01, 10)
            corners_ms.append(ms(t0))
            t0 = time.perf_counter()
            nxt, status, _ = cv2.calcOpticalFlowPyrLK(
                a, b, pts, None, winSize=win, maxLevel=max_level, criteria=criteria
            )
            lk_ms.append(ms(t0))
            t0 = time.perf_counter()
            cv2.buildOpticalFlowPyramid(a, win, max_level, withDerivatives=True)
            prev_pyr_ms.append(ms(t0))
        for q, s, t in zip(nxt.reshape(-1, 2), status.reshape(-1), gt):
            if t is not None and s == 1:
                epe.append(float(np.hypot(q[0] - t[0], q[1] - t[1])))
    return {
        "image_pairs": len(pairs),
        "corners_found_mean": statistics.mean(found),
        "corners_ms": statistics.median(corners_ms),
        "klt_ms_per_image": statistics.median(lk_ms),
        "prev_pyramid_ms": statistics.median(prev_pyr_ms),
        "klt_prebuilt_prev_ms_per_image": statistics.median(lk_ms) - statistics.median(prev_pyr_ms),
        "epe_px_median": statistics.median(epe) if epe else float("nan"),
        "tracked": len(epe),
    }


def spherevo_figures(json_path):
    if json_path:
        with open(json_path) as f:
            text = f.read()
    else:
        binary = os.path.join(ROOT, "target", "release", "spherevo")
        cmd = [binary] if os.path.exists(binary) else ["cargo", "run", "--release", "--quiet", "--"]
        text = subprocess.run(
            cmd + ["bench", "--json"], cwd=ROOT, check=True, capture_output=True, text=True
        ).stdout
    lines = [l for l in text.splitlines() if l.strip()]
    if not lines:
        sys.exit("spherevo bench printed nothing")
    return json.loads(lines[-1])["frontend"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", default=os.path.join(ROOT, "target", "frontend_pairs"))
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--spherevo-json", help="output of `spherevo bench --json` (default: run it)")
    args = ap.parse_args()
    if not os.path.exists(os.path.join(args.dir, "pairs.csv")):
        export_pairs(args.dir)
    sv = spherevo_figures(args.spherevo_json)
    cvf = run_opencv(load_pairs(args.dir), args.reps)
    print(f"OpenCV {cv2.__version__}, 1 thread, {cvf['image_pairs']} image pairs of the built-in flight")
    print(f"  goodFeaturesToTrack(300, 0.01, 10): {cvf['corners_ms']:.3f} ms ({cvf['corners_found_mean']:.0f} found)")
    print(f"  calcOpticalFlowPyrLK 21x21, 3 levels: {cvf['klt_ms_per_image']:.3f} ms per image "
          f"(the previous image's pyramid with derivatives alone: {cvf['prev_pyramid_ms']:.3f} ms, "
          f"so about {cvf['klt_prebuilt_prev_ms_per_image']:.3f} ms without it)")
    print(f"  median endpoint error: {cvf['epe_px_median']:.4f} px over {cvf['tracked']} tracked points")
    print("spherevo")
    print(f"  corners {sv['corners_ms']:.3f} ms, klt {sv['klt_ms_per_image']:.3f} ms per image, "
          f"median endpoint error {sv['epe_px_median']:.4f} px")
    r_corners = sv["corners_ms"] / cvf["corners_ms"]
    r_klt = sv["klt_ms_per_image"] / cvf["klt_ms_per_image"]
    r_klt_strict = sv["klt_ms_per_image"] / cvf["klt_prebuilt_prev_ms_per_image"]
    print("ratio spherevo / OpenCV (target <= 0.5)")
    print(f"  corners {r_corners:.3f}")
    print(f"  klt     {r_klt:.3f} ({r_klt_strict:.3f} against OpenCV minus its previous pyramid)")
    print(f"  epe     {sv['epe_px_median']:.4f} px (target <= 0.05), OpenCV {cvf['epe_px_median']:.4f} px")
    ok = r_corners <= 0.5 and r_klt <= 0.5 and sv["epe_px_median"] <= 0.05
    print(json.dumps({
        "opencv": cvf,
        "spherevo": sv,
        "ratio": {"corners": r_corners, "klt": r_klt, "klt_vs_prebuilt_prev": r_klt_strict},
        "targets_met": ok,
    }))


if __name__ == "__main__":
    main()

"""Run the exported ensemble problem through small_gicp and Open3D and compare with ours.

Reads target/peers/manifest.json (written by `safemargin bench --export-peers`). Each peer
registers every member's starting swab to the target surface from the identity, exactly as
our ensemble does; member i's error transform is E_i = G_i · P_i. Rates are measured on one
process with one thread and on two processes (this machine has 2 cores; two processes beat
two threads inside one small registration). Agreement: the RMS over members of
|E_i(c) − E_i^ours(c)| at the tumor centre c.
"""
import json
import multiprocessing as mp
import os
import sys
import time

import numpy as np

D = sys.argv[1]
M = json.load(open(os.path.join(D, "manifest.json")))
shape = dict((n, s) for n, s in M["files"])


def load(name):
    return np.fromfile(os.path.join(D, name), dtype="<f8").reshape(shape[name])


TARGET = load("target_xyz_normal.f64")
SOURCES = load("sources.f64")
PERT = load("perturbation.f64")
ICP = M["icp"]
MAX_CORR = 50.0  # mm; ours keeps every correspondence


def small_gicp_runner(kind):
    import small_gicp

    tgt = small_gicp.PointCloud(TARGET[:, :3].copy())
    tree = small_gicp.KdTree(tgt)
    if kind == "PLANE_ICP":
        small_gicp.estimate_normals(tgt, tree)

    def one(i):
        src = small_gicp.PointCloud(SOURCES[i])
        r = small_gicp.align(tgt, src, tree, registration_type=kind, max_correspondence_distance=MAX_CORR,
                             num_threads=1, max_iterations=ICP["max_iterations"],
                             rotation_epsilon=ICP["tol_rotation_rad"], translation_epsilon=ICP["tol_translation_mm"])
        return r.T_target_source, r.iterations

    return one


def open3d_runner(kind):
    import open3d as o3d

    reg = o3d.pipelines.registration
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(TARGET[:, :3].copy()))
    tgt.normals = o3d.utility.Vector3dVector(TARGET[:, 3:].copy())
    est = reg.TransformationEstimationPointToPoint() if kind == "point_to_point" else reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=ICP["tol_rmse_relative"], max_iteration=ICP["max_iterations"])

    def one(i):
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(SOURCES[i]))
        r = reg.registration_icp(src, tgt, MAX_CORR, np.eye(4), est, crit)
        return np.asarray(r.transformation), 0

    return one


PEERS = {
    "small_gicp ICP": lambda: small_gicp_runner("ICP"),
    "small_gicp PLANE_ICP": lambda: small_gicp_runner("PLANE_ICP"),
    "Open3D point-to-point": lambda: open3d_runner("point_to_point"),
    "Open3D point-to-plane": lambda: open3d_runner("point_to_plane"),
}


def run_range(args):
    name, lo, hi = args
    if "Open3D" in name:
        import open3d as o3d
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    one = PEERS[name]()
    out = []
    t0 = time.perf_counter()
    for i in range(lo, hi):
        out.append(one(i))
    return time.perf_counter() - t0, out


def main():
    n = M["members"]
    c = np.append(np.array(M["tumor_centre"]), 1.0)
    ours = {"ours exact": load("ours_exact_error.f64"), "ours grid": load("ours_grid_error.f64")}
    ref = ours["ours exact"]

    def at_centre(E):
        return (E @ c)[:, :3]

    def rms_vs_exact(E):
        return float(np.sqrt(np.mean(np.sum((at_centre(E) - at_centre(ref)) ** 2, axis=1))))

    def spread(E):
        return float(np.sqrt(np.mean(np.sum((at_centre(E) - at_centre(E).mean(axis=0)) ** 2, axis=1))))

    rows = []
    threads = M["threads"]
    rows.append(("ours exact (point-to-triangle BVH)", None, M["ours_exact_registrations_per_s"], M["ours_exact_mean_iterations"], 0.0, spread(ref)))
    rows.append((f"ours grid ({M['ours_grid_mm']} mm)", None, M["ours_grid_registrations_per_s"], M["ours_grid_mean_iterations"], rms_vs_exact(ours["ours grid"]), spread(ours["ours grid"])))
    ctx = mp.get_context("fork")
    best = 0.0
    for name in PEERS:
        secs1, res = run_range((name, 0, n))
        rate1 = n / secs1
        half = n // 2
        with ctx.Pool(2) as pool:
            t0 = time.perf_counter()
            parts = pool.map(run_range, [(name, 0, half), (name, half, n)])
            rate2 = n / (time.perf_counter() - t0)
        G = np.array([r[0] for r in res])
        E = G @ PERT
        iters = float(np.mean([r[1] for r in res])) if "small_gicp" in name else float("nan")
        rows.append((name, rate1, rate2, iters, rms_vs_exact(E), spread(E)))
        best = max(best, rate2)
    print(f"case: {M['case']} | {n} members | {M['swab_points']} swab points | {M['target_points']} target points | ours on {threads} threads, peers on 1 process and on 2 processes")
    print(f"{'method':38s} {'reg/s 1 proc':>12s} {'reg/s 2 cores':>13s} {'ICP it':>7s} {'RMS vs exact at tumor (mm)':>27s} {'spread (mm)':>12s}")
    for name, r1, r2, it, rms, sp in rows:
        r1s = f"{r1:12.0f}" if r1 is not None else f"{'':12s}"
        its = f"{it:7.1f}" if it == it else f"{'':7s}"
        print(f"{name:38s} {r1s} {r2:13.0f} {its} {rms:27.3f} {sp:12.3f}")
    print(f"ratio ours exact / best peer (2 cores): {M['ours_exact_registrations_per_s'] / best:.2f}x")
    print(f"ratio ours grid  / best peer (2 cores): {M['ours_grid_registrations_per_s'] / best:.2f}x")
    json.dump({"rows": [dict(zip(["method", "rate_1proc", "rate_2cores", "icp_iterations", "rms_vs_exact_mm", "spread_mm"], r)) for r in rows],
               "ratio_exact": M["ours_exact_registrations_per_s"] / best, "ratio_grid": M["ours_grid_registrations_per_s"] / best},
              open(os.path.join(D, "peers.json"), "w"), indent=1, default=lambda x: None)


if __name__ == "__main__":
    main()

"""Times open3d's RaycastingScene (Embree) on the mesh and rays `cargo bench --bench mesh`
writes, for the BENCHMARKS.md comparison with the Rust mesh ray caster.

    apt-get install -y libusb-1.0-0    # open3d's wheel links it (Debian)
    pip install open3d
    cargo bench --bench mesh
    python tools/embree_bench.py [target/mesh-bench] [threads, e.g. 1,2]

Reports, per thread count, the median of 5 casts of every ray with Embree's BVH build timed
separately, and how many rays hit. `cast_rays` finds the nearest hit and returns its
distance, geometry and primitive ids, barycentric uv and the triangle's normal: no colour,
no depth image. With `--depth`, also checks its hit distances against the depth images of
`panorama.bin` (the Rust renderer's, written by the bench).
"""

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    folder = Path(args[0] if args else "target/mesh-bench")
    threads = [int(n) for n in (args[1] if len(args) > 1 else "1,2").split(",")]
    mesh = o3d.io.read_triangle_mesh(str(folder / "mesh.ply"))
    triangles = len(mesh.triangles)
    rays = np.fromfile(folder / "rays.f32", dtype=np.float32).reshape(-1, 6)
    t = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    # The BVH is built lazily on the first query: time it with a single ray.
    scene.cast_rays(o3d.core.Tensor(rays[:1]))
    build = time.perf_counter() - t
    print(f"open3d {o3d.__version__} RaycastingScene: {triangles} triangles, BVH build {build:.2f} s")
    tensor = o3d.core.Tensor(rays)
    t_hit = None
    for n in threads:
        times = []
        for _ in range(5):
            t = time.perf_counter()
            ans = scene.cast_rays(tensor, nthreads=n)
            t_hit = ans["t_hit"].numpy()
            times.append(time.perf_counter() - t)
        hits = int(np.isfinite(t_hit).sum())
        m = statistics.median(times)
        print(f"{len(rays)} rays on {n} thread(s): median {m * 1e3:.1f} ms, {len(rays) / m / 1e6:.2f} Mrays/s, {hits} hit")
    if "--depth" in sys.argv and t_hit is not None:
        # panorama.bin: per view 224·224·3 RGB bytes, then 224·224 f32 depths (0 = none or
        # beyond max_depth); the direction has camera z = 1, so t is the planar depth.
        raw = np.fromfile(folder / "panorama.bin", dtype=np.uint8)
        per_view = len(rays) // 12
        views = raw.reshape(12, per_view * 7)
        depth = np.concatenate([v[per_view * 3 :].view(np.float32) for v in views])
        ok = depth > 0
        rel = np.abs(t_hit[ok] - depth[ok]) / depth[ok]
        print(f"depth vs Embree over {ok.sum()} pixels: median rel. diff {np.median(rel):.2e}, "
              f"{(rel > 1e-3).sum()} pixels over 1e-3")


if __name__ == "__main__":
    main()

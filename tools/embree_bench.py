"""Times open3d's RaycastingScene (Embree) on the mesh and rays `cargo bench --bench mesh`
writes, for the BENCHMARKS.md comparison with the Rust mesh ray caster.

    pip install open3d
    cargo bench --bench mesh
    python tools/embree_bench.py [target/mesh-bench]

Reports the median of 5 casts of every ray (nearest hit only, as the renderer needs), with
Embree's BVH build timed separately, and how many rays hit.
"""

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d


def main() -> None:
    folder = Path(sys.argv[1] if len(sys.argv) > 1 else "target/mesh-bench")
    mesh = o3d.io.read_triangle_mesh(str(folder / "mesh.ply"))
    triangles = len(mesh.triangles)
    rays = np.fromfile(folder / "rays.f32", dtype=np.float32).reshape(-1, 6)
    t = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    # The BVH is built lazily on the first query: time it with a single ray.
    scene.cast_rays(o3d.core.Tensor(rays[:1]))
    build = time.perf_counter() - t
    tensor = o3d.core.Tensor(rays)
    times = []
    hits = 0
    for _ in range(5):
        t = time.perf_counter()
        ans = scene.cast_rays(tensor)
        t_hit = ans["t_hit"].numpy()
        times.append(time.perf_counter() - t)
        hits = int(np.isfinite(t_hit).sum())
    m = statistics.median(times)
    print(f"open3d {o3d.__version__} RaycastingScene: {triangles} triangles, BVH build {build:.2f} s")
    print(f"{len(rays)} rays: median {m * 1e3:.1f} ms, {len(rays) / m / 1e6:.2f} Mrays/s, {hits} hit")


if __name__ == "__main__":
    main()

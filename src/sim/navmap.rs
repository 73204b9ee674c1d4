//! The navigable floor map of a house: a grid of cells that an agent of a given radius can
//! stand on, shortest paths over it, and straight-line reachability.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use super::house::Rect;

#[derive(Debug, Clone)]
pub struct NavMap {
    pub x0: f64,
    pub z0: f64,
    pub cell: f64,
    pub nx: usize,
    pub nz: usize,
    navigable: Vec<bool>,
    room: Vec<i32>,
}

impl NavMap {
    /// Cells whose centre lies in a room and keeps `radius` from every obstacle footprint;
    /// only the largest 8-connected component is kept, so any two navigable cells are
    /// joined by a path.
    pub fn build(footprint: &Rect, rooms: &[Rect], obstacles: &[Rect], cell: f64, radius: f64) -> NavMap {
        let nx = (footprint.width() / cell).ceil() as usize;
        let nz = (footprint.depth() / cell).ceil() as usize;
        let mut map = NavMap {
            x0: footprint.x0,
            z0: footprint.z0,
            cell,
            nx,
            nz,
            navigable: vec![false; nx * nz],
            room: vec![-1; nx * nz],
        };
        for (i, j) in map.cells().collect::<Vec<_>>() {
            let (x, z) = map.centre(i, j);
            let room = rooms.iter().position(|r| r.contains(x, z));
            map.room[j * nx + i] = room.map_or(-1, |r| r as i32);
            map.navigable[j * nx + i] = room.is_some() && obstacles.iter().all(|o| o.distance(x, z) >= radius);
        }
        map.keep_largest_component();
        map
    }

    /// A map from per-cell flags (row-major over x then z, `navigable[j * nx + i]`), with no
    /// rooms: for floors cast from meshes rather than built from a house plan.
    pub fn from_flags(x0: f64, z0: f64, cell: f64, nx: usize, nz: usize, navigable: Vec<bool>) -> NavMap {
        assert_eq!(navigable.len(), nx * nz, "one flag per cell");
        NavMap { x0, z0, cell, nx, nz, navigable, room: vec![-1; nx * nz] }
    }

    /// Keeps only the cells joined to `(i, j)` (8-connected, no cutting corners, as paths
    /// move); returns how many there are (0 when `(i, j)` itself is not navigable).
    pub fn keep_component_of(&mut self, i: usize, j: usize) -> usize {
        let mut keep = vec![false; self.nx * self.nz];
        let mut size = 0;
        if i < self.nx && j < self.nz && self.navigable(i, j) {
            keep[j * self.nx + i] = true;
            let mut stack = vec![(i, j)];
            while let Some((ci, cj)) = stack.pop() {
                size += 1;
                for (ni, nj, _) in self.neighbours(ci, cj) {
                    if !keep[nj * self.nx + ni] {
                        keep[nj * self.nx + ni] = true;
                        stack.push((ni, nj));
                    }
                }
            }
        }
        self.navigable = keep;
        size
    }

    pub fn cells(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.nz).flat_map(move |j| (0..self.nx).map(move |i| (i, j)))
    }

    pub fn centre(&self, i: usize, j: usize) -> (f64, f64) {
        (self.x0 + (i as f64 + 0.5) * self.cell, self.z0 + (j as f64 + 0.5) * self.cell)
    }

    pub fn cell_of(&self, x: f64, z: f64) -> Option<(usize, usize)> {
        let fi = ((x - self.x0) / self.cell).floor();
        let fj = ((z - self.z0) / self.cell).floor();
        if fi < 0.0 || fj < 0.0 || fi >= self.nx as f64 || fj >= self.nz as f64 {
            return None;
        }
        Some((fi as usize, fj as usize))
    }

    pub fn navigable(&self, i: usize, j: usize) -> bool {
        self.navigable[j * self.nx + i]
    }

    pub fn room(&self, i: usize, j: usize) -> Option<usize> {
        let r = self.room[j * self.nx + i];
        (r >= 0).then_some(r as usize)
    }

    pub fn is_navigable_at(&self, x: f64, z: f64) -> bool {
        self.cell_of(x, z).is_some_and(|(i, j)| self.navigable(i, j))
    }

    pub fn navigable_cells(&self) -> Vec<(usize, usize)> {
        self.cells().filter(|&(i, j)| self.navigable(i, j)).collect()
    }

    fn neighbours(&self, i: usize, j: usize) -> impl Iterator<Item = (usize, usize, u32)> + '_ {
        const STEPS: [(i64, i64, u32); 8] =
            [(1, 0, 10), (-1, 0, 10), (0, 1, 10), (0, -1, 10), (1, 1, 14), (1, -1, 14), (-1, 1, 14), (-1, -1, 14)];
        STEPS.iter().filter_map(move |&(di, dj, cost)| {
            let (ni, nj) = (i as i64 + di, j as i64 + dj);
            if ni < 0 || nj < 0 || ni >= self.nx as i64 || nj >= self.nz as i64 {
                return None;
            }
            let (ni, nj) = (ni as usize, nj as usize);
            // No cutting corners past blocked cells.
            if !self.navigable(ni, nj) || !self.navigable(ni, j) || !self.navigable(i, nj) {
                return None;
            }
            Some((ni, nj, cost))
        })
    }

    fn keep_largest_component(&mut self) {
        let mut label = vec![usize::MAX; self.nx * self.nz];
        let mut best = (0usize, usize::MAX);
        let mut next = 0;
        for (i, j) in self.cells().collect::<Vec<_>>() {
            if !self.navigable(i, j) || label[j * self.nx + i] != usize::MAX {
                continue;
            }
            let mut stack = vec![(i, j)];
            label[j * self.nx + i] = next;
            let mut size = 0;
            while let Some((ci, cj)) = stack.pop() {
                size += 1;
                for (ni, nj, _) in self.neighbours(ci, cj) {
                    if label[nj * self.nx + ni] == usize::MAX {
                        label[nj * self.nx + ni] = next;
                        stack.push((ni, nj));
                    }
                }
            }
            if size > best.0 {
                best = (size, next);
            }
            next += 1;
        }
        for k in 0..label.len() {
            self.navigable[k] = self.navigable[k] && label[k] == best.1;
        }
    }

    /// Shortest 8-connected grid path (A* with octile costs), as cell centres.
    pub fn grid_path(&self, from: (usize, usize), to: (usize, usize)) -> Option<Vec<(f64, f64)>> {
        if !self.navigable(from.0, from.1) || !self.navigable(to.0, to.1) {
            return None;
        }
        let idx = |i: usize, j: usize| j * self.nx + i;
        let h = |i: usize, j: usize| {
            let (dx, dz) = ((i as i64 - to.0 as i64).unsigned_abs(), (j as i64 - to.1 as i64).unsigned_abs());
            (10 * dx.max(dz) + 4 * dx.min(dz)) as u32
        };
        let mut dist = vec![u32::MAX; self.nx * self.nz];
        let mut prev = vec![usize::MAX; self.nx * self.nz];
        let mut heap = BinaryHeap::new();
        dist[idx(from.0, from.1)] = 0;
        heap.push(Reverse((h(from.0, from.1), 0u32, idx(from.0, from.1))));
        while let Some(Reverse((_, g, k))) = heap.pop() {
            if g > dist[k] {
                continue;
            }
            let (i, j) = (k % self.nx, k / self.nx);
            if (i, j) == to {
                break;
            }
            for (ni, nj, cost) in self.neighbours(i, j) {
                let nk = idx(ni, nj);
                let ng = g + cost;
                if ng < dist[nk] {
                    dist[nk] = ng;
                    prev[nk] = k;
                    heap.push(Reverse((ng + h(ni, nj), ng, nk)));
                }
            }
        }
        let end = idx(to.0, to.1);
        if dist[end] == u32::MAX {
            return None;
        }
        let mut cells = vec![end];
        while *cells.last().unwrap() != idx(from.0, from.1) {
            cells.push(prev[*cells.last().unwrap()]);
        }
        cells.reverse();
        Some(cells.into_iter().map(|k| self.centre(k % self.nx, k / self.nx)).collect())
    }

    /// Whether the straight segment between two floor points stays on navigable cells.
    pub fn line_of_sight(&self, a: (f64, f64), b: (f64, f64)) -> bool {
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let n = (len / (self.cell * 0.25)).ceil().max(1.0) as usize;
        (0..=n).all(|k| {
            let t = k as f64 / n as f64;
            self.is_navigable_at(a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
        })
    }

    /// How far one can walk straight from `p` along unit direction `dir`, up to `max`.
    pub fn free_distance(&self, p: (f64, f64), dir: (f64, f64), max: f64) -> f64 {
        let step = self.cell * 0.25;
        let mut d = 0.0;
        while d + step <= max + 1e-12 {
            let q = (p.0 + (d + step) * dir.0, p.1 + (d + step) * dir.1);
            if !self.is_navigable_at(q.0, q.1) {
                break;
            }
            d += step;
        }
        d
    }

    /// Shortest path as a polyline: the grid path, then pulled tight with line-of-sight
    /// shortcuts (a corner is kept only where the straight line would leave the map).
    pub fn shortest_path(&self, from: (f64, f64), to: (f64, f64)) -> Option<Vec<(f64, f64)>> {
        let a = self.cell_of(from.0, from.1)?;
        let b = self.cell_of(to.0, to.1)?;
        let mut grid = self.grid_path(a, b)?;
        grid[0] = from;
        *grid.last_mut().unwrap() = to;
        let mut out = vec![grid[0]];
        let mut k = 0;
        while k + 1 < grid.len() {
            let mut far = k + 1;
            for m in (k + 2..grid.len()).rev() {
                if self.line_of_sight(grid[k], grid[m]) {
                    far = m;
                    break;
                }
            }
            out.push(grid[far]);
            k = far;
        }
        Some(out)
    }
}

/// Length of a floor polyline.
pub fn polyline_length(path: &[(f64, f64)]) -> f64 {
    path.windows(2).map(|w| ((w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sqrt()).sum()
}

//! A uniform hash grid of point indices with insertion, removal and an exact K-nearest
//! query, for the incremental sampler: the survivors of Eq. 4 change a little at every
//! step, and a grid takes those changes in place (kiddo's mutable tree panics when many
//! points share one coordinate, which projected planes do).
//!
//! Cells hold their points' positions beside the indices: a query reads each cell as one
//! run of memory instead of one load per point from B_t's arrival-ordered array, which on
//! a long episode is far larger than the caches (12 more bytes per survivor).

use super::d2;
use super::CellMap;

pub type Cell = [i32; 3];

/// A point of the grid: its index and position.
#[derive(Clone, Copy, Debug)]
pub struct Entry {
    pub index: u32,
    pub p: [f32; 3],
}

#[derive(Clone)]
pub struct PointGrid {
    cell: f64,
    cells: CellMap<Cell, Vec<Entry>>,
    len: usize,
}

impl PointGrid {
    /// An empty grid of cubic cells with edge `cell` metres. The edge only changes speed:
    /// a few times the typical K-th neighbour distance is a good choice.
    pub fn new(cell: f64) -> Self {
        assert!(cell > 0.0 && cell.is_finite(), "grid cell edge must be positive");
        PointGrid { cell, cells: CellMap::default(), len: 0 }
    }

    pub fn cell_edge(&self) -> f64 {
        self.cell
    }

    pub fn cell_of(&self, p: &[f32; 3]) -> Cell {
        p.map(|v| (v as f64 / self.cell).floor() as i32)
    }

    /// The range of cells a closed ball of `radius` around `p` can touch, inclusive.
    pub fn cells_of_ball(&self, p: &[f32; 3], radius: f64) -> (Cell, Cell) {
        let lo = [0, 1, 2].map(|a| ((p[a] as f64 - radius) / self.cell).floor() as i32);
        let hi = [0, 1, 2].map(|a| ((p[a] as f64 + radius) / self.cell).floor() as i32);
        (lo, hi)
    }

    /// The points of one cell (empty when it holds none).
    pub fn points_of_cell(&self, cell: &Cell) -> &[Entry] {
        self.cells.get(cell).map_or(&[], Vec::as_slice)
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Calls `f` with the points of every non-empty cell in the inclusive box `lo..=hi`, until
    /// it returns true; returns whether it did. Walks the box or the grid's cells, whichever
    /// is smaller.
    pub fn any_in_box(&self, lo: Cell, hi: Cell, mut f: impl FnMut(&[Entry]) -> bool) -> bool {
        let cells: i64 = (0..3).map(|a| (hi[a] as i64 - lo[a] as i64 + 1).max(0)).product();
        if cells > self.cells.len() as i64 {
            return self.cells.iter().any(|(c, list)| (0..3).all(|a| lo[a] <= c[a] && c[a] <= hi[a]) && f(list));
        }
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    if let Some(list) = self.cells.get(&[x, y, z]) {
                        if f(list) {
                            return true;
                        }
                    }
                }
            }
        }
        false
    }

    pub fn insert(&mut self, index: u32, p: &[f32; 3]) {
        self.cells.entry(self.cell_of(p)).or_default().push(Entry { index, p: *p });
        self.len += 1;
    }

    /// Removes `indices` (each present once); `points` gives their positions.
    pub fn remove(&mut self, indices: &[u32], points: &[[f32; 3]]) {
        let mut by_cell: CellMap<Cell, Vec<u32>> = CellMap::default();
        for &i in indices {
            by_cell.entry(self.cell_of(&points[i as usize])).or_default().push(i);
        }
        for (cell, mut gone) in by_cell {
            gone.sort_unstable();
            let list = self.cells.get_mut(&cell).expect("removed point is in the grid");
            let before = list.len();
            list.retain(|e| gone.binary_search(&e.index).is_err());
            assert_eq!(before - list.len(), gone.len(), "removed points are in the grid once");
            if list.is_empty() {
                self.cells.remove(&cell);
            }
        }
        self.len -= indices.len();
    }

    /// The `k` nearest points to `points[me]` other than `me`, ascending by (d², index):
    /// the canonical K nearest, whatever order the cells hold them in. Scans cubic shells of
    /// cells outwards until the k-th is strictly closer than anything outside the shells.
    pub fn nearest(&self, points: &[[f32; 3]], me: u32, k: usize) -> Vec<(f32, u32)> {
        let mut best: Vec<(f32, u32)> = Vec::with_capacity(k + 1);
        if k == 0 {
            return best;
        }
        let p = &points[me as usize];
        let c = self.cell_of(p);
        let mut seen = 0usize;
        let mut r = 0i32;
        loop {
            if r == 0 {
                seen += self.scan(c, p, me, k, &mut best);
            } else {
                for i in -r..=r {
                    for j in -r..=r {
                        if i.abs() == r || j.abs() == r {
                            for l in -r..=r {
                                seen += self.scan([c[0] + i, c[1] + j, c[2] + l], p, me, k, &mut best);
                            }
                        } else {
                            seen += self.scan([c[0] + i, c[1] + j, c[2] - r], p, me, k, &mut best);
                            seen += self.scan([c[0] + i, c[1] + j, c[2] + r], p, me, k, &mut best);
                        }
                    }
                }
            }
            if seen >= self.len {
                return best;
            }
            if best.len() == k {
                // Every unscanned point lies outside the (2r+1)³ block of cells around c.
                let gap = (0..3)
                    .map(|a| {
                        let lo = (c[a] - r) as f64 * self.cell;
                        let hi = (c[a] + r + 1) as f64 * self.cell;
                        (p[a] as f64 - lo).min(hi - p[a] as f64)
                    })
                    .fold(f64::INFINITY, f64::min)
                    - 1e-9;
                // d2 rounds in f32: a margin keeps "strictly closer" true for the computed values.
                if gap > 0.0 && (best[k - 1].0 as f64) < gap * gap * (1.0 - 1e-5) {
                    return best;
                }
            }
            r += 1;
        }
    }

    /// Offers the points of one cell to the sorted `best` (at most `k`); returns how many
    /// points the cell holds.
    fn scan(&self, cell: Cell, p: &[f32; 3], me: u32, k: usize, best: &mut Vec<(f32, u32)>) -> usize {
        let Some(list) = self.cells.get(&cell) else { return 0 };
        for q in list {
            if q.index == me {
                continue;
            }
            let e = (d2(p, &q.p), q.index);
            if best.len() == k {
                let last = best[k - 1];
                if e.0.total_cmp(&last.0).then(e.1.cmp(&last.1)).is_ge() {
                    continue;
                }
                best.pop();
            }
            let at = best.partition_point(|b| b.0.total_cmp(&e.0).then(b.1.cmp(&e.1)).is_lt());
            best.insert(at, e);
        }
        list.len()
    }
}

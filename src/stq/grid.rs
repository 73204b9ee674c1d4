//! A uniform hash grid of point indices with insertion, removal and an exact K-nearest
//! query, for the incremental sampler: the survivors of Eq. 4 change a little at every
//! step, and a grid takes those changes in place (kiddo's mutable tree panics when many
//! points share one coordinate, which projected planes do).
//!
//! Cells hold their points' positions beside the indices: a query reads each cell as one
//! run of memory instead of one load per point from B_t's arrival-ordered array, which on
//! a long episode is far larger than the caches (12 more bytes per survivor).
//!
//! Each cell is kept sorted by x ([`PointGrid::sort_cells`] after inserting), so a query
//! walks a cell outwards from its own x and stops once |Δx| alone rules out the rest:
//! observed surfaces pile up hundreds of points in a cell as an episode re-observes them,
//! and most of them lie too far along x to matter.

use rayon::prelude::*;

use super::{d2, floor_i32};
use super::{CellMap, CellSet};
use crate::geometry::{f32_down, f32_up};

pub type Cell = [i32; 3];

/// A point of the grid: its index and position.
#[derive(Clone, Copy, Debug)]
pub struct Entry {
    pub index: u32,
    pub p: [f32; 3],
}

pub struct PointGrid {
    cell: f64,
    /// Each cell's points ascending by x, except in the cells listed in `unsorted`.
    cells: CellMap<Cell, Vec<Entry>>,
    /// Cells appended to since the last [`PointGrid::sort_cells`].
    unsorted: CellSet<Cell>,
    len: usize,
}

/// A copy whose cells keep the original's spare capacity (a derived clone gives each cell's
/// list none): inserting into the copy then reallocates what inserting into the original
/// would, so a step run on a copy of the sampler costs what it would on the original.
impl Clone for PointGrid {
    fn clone(&self) -> Self {
        PointGrid {
            cell: self.cell,
            cells: clone_lists_with_spare(&self.cells),
            unsorted: self.unsorted.clone(),
            len: self.len,
        }
    }
}

/// A copy of a list with the same spare capacity (a derived clone has none).
pub(crate) fn clone_with_spare<T: Clone>(list: &Vec<T>) -> Vec<T> {
    let mut copy = Vec::with_capacity(list.capacity());
    copy.extend_from_slice(list);
    copy
}

/// A copy of a map of lists in which each list keeps its spare capacity.
pub(crate) fn clone_lists_with_spare<K: Clone + Eq + std::hash::Hash, T: Clone>(
    map: &CellMap<K, Vec<T>>,
) -> CellMap<K, Vec<T>> {
    let mut copy = CellMap::with_capacity_and_hasher(map.capacity(), Default::default());
    copy.extend(map.iter().map(|(key, list)| (key.clone(), clone_with_spare(list))));
    copy
}

impl PointGrid {
    /// An empty grid of cubic cells with edge `cell` metres. The edge only changes speed:
    /// a few times the typical K-th neighbour distance is a good choice.
    pub fn new(cell: f64) -> Self {
        assert!(cell > 0.0 && cell.is_finite(), "grid cell edge must be positive");
        PointGrid { cell, cells: CellMap::default(), unsorted: CellSet::default(), len: 0 }
    }

    pub fn cell_edge(&self) -> f64 {
        self.cell
    }

    pub fn cell_of(&self, p: &[f32; 3]) -> Cell {
        cell_of(self.cell, p)
    }

    /// The range of cells a closed ball of `radius` around `p` can touch, inclusive.
    pub fn cells_of_ball(&self, p: &[f32; 3], radius: f64) -> (Cell, Cell) {
        cells_of_ball(self.cell, p, radius)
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
    pub fn any_in_box(&self, lo: Cell, hi: Cell, f: impl FnMut(&[Entry]) -> bool) -> bool {
        any_in_box(
            lo,
            hi,
            self.cells.iter().map(|(c, list)| (c, list.as_slice())),
            |c| self.cells.get(c).map(Vec::as_slice),
            f,
        )
    }

    /// Adds a point; [`Self::sort_cells`] must follow before the next block query.
    pub fn insert(&mut self, index: u32, p: &[f32; 3]) {
        let cell = self.cell_of(p);
        self.cells.entry(cell).or_default().push(Entry { index, p: *p });
        self.unsorted.insert(cell);
        self.len += 1;
    }

    /// Adds the points `indices` (ascending) of `points` at once: grouped by cell in
    /// parallel, so each cell is looked up once, not once per point. The cells end as
    /// [`Self::insert`] in index order would leave them; [`Self::sort_cells`] must follow.
    pub fn insert_many(&mut self, indices: &[u32], points: &[[f32; 3]]) {
        debug_assert!(indices.windows(2).all(|w| w[0] < w[1]), "indices ascending");
        // In pieces, so rebuilding the grid over all survivors holds one piece's keys, not 28
        // bytes a point.
        for piece in indices.chunks(1 << 20) {
            let keyed = keyed_by_cell(self.cell, piece, points);
            self.append_runs(&keyed);
        }
        self.len += indices.len();
    }

    /// [`Self::insert_many`], also returning the points added as [`FreshPoints`] of this
    /// grid's cells: both come from one sort, of all of `indices` at once (28 bytes a point
    /// while it lasts: for one step's new survivors, not for a rebuild over B_t).
    pub fn insert_fresh(&mut self, indices: &[u32], points: &[[f32; 3]]) -> FreshPoints {
        debug_assert!(indices.windows(2).all(|w| w[0] < w[1]), "indices ascending");
        let keyed = keyed_by_cell(self.cell, indices, points);
        self.append_runs(&keyed);
        self.len += indices.len();
        FreshPoints::from_keyed(self.cell, keyed)
    }

    /// Appends each run of `keyed` (sorted by cell, then x, then index) to its cell. A run
    /// sorted by (x, index) then stably sorted with the cell gives what appending in index
    /// order and sorting does: ties on x keep the older points first, then index order.
    fn append_runs(&mut self, keyed: &[(Cell, Entry)]) {
        for run in keyed.chunk_by(|a, b| a.0 == b.0) {
            let cell = run[0].0;
            self.cells.entry(cell).or_default().extend(run.iter().map(|(_, e)| *e));
            self.unsorted.insert(cell);
        }
    }

    /// Restores every cell's x order after inserts (only the cells inserted into are sorted).
    /// The stable sort finds the sorted run a cell already holds and the appended one
    /// ([`Self::insert_many`] appends runs sorted by x), so it merges the two: linear in the
    /// cell, not n log n.
    pub fn sort_cells(&mut self) {
        let by_x = |list: &mut Vec<Entry>| list.sort_by(|a, b| a.p[0].total_cmp(&b.p[0]));
        if self.unsorted.len() * 8 < self.cells.len() {
            // A few cells: taken out of the map to be sorted in parallel, then put back.
            let mut lists: Vec<(Cell, Vec<Entry>)> =
                self.unsorted.drain().filter_map(|c| self.cells.remove(&c).map(|list| (c, list))).collect();
            lists.par_iter_mut().with_min_len(64).for_each(|(_, list)| by_x(list));
            self.cells.extend(lists);
        } else {
            // Many (a step that adds points all over B_t): one walk over the map hands out the
            // lists in place, without removing and re-inserting each.
            let unsorted = &self.unsorted;
            let mut lists: Vec<&mut Vec<Entry>> =
                self.cells.iter_mut().filter(|(c, _)| unsorted.contains(*c)).map(|(_, list)| list).collect();
            lists.par_iter_mut().with_min_len(64).for_each(|list| by_x(list));
            self.unsorted.clear();
        }
    }

    /// Queries rely on the x order: refused between inserts and [`Self::sort_cells`].
    fn assert_sorted(&self) {
        assert!(self.unsorted.is_empty(), "PointGrid::sort_cells after inserting, before queries");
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
    /// the canonical K nearest, whatever order equal distances come in. Scans cubic shells of
    /// cells outwards until the k-th is strictly closer than anything outside the shells;
    /// within a shell, cells nearest first, and a cell whose box is farther than the k-th
    /// found so far is neither looked up nor scanned (nothing in it can enter the list).
    pub fn nearest(&self, points: &[[f32; 3]], me: u32, k: usize) -> Vec<(f32, u32)> {
        self.assert_sorted();
        let mut best: Vec<(f32, u32)> = Vec::with_capacity(k + 1);
        if k == 0 || self.len == 0 {
            return best;
        }
        let p = &points[me as usize];
        let c = self.cell_of(p);
        let mut shell: Vec<(f64, Cell)> = Vec::with_capacity(26);
        let mut r = 0i32;
        loop {
            if r > 0 && 24 * (r as i64) * (r as i64) > self.cells.len() as i64 {
                // The shell has more cells than the grid holds (a point far from the rest, or
                // cells far smaller than its K-th distance): offer every cell not scanned yet.
                for (cell, list) in &self.cells {
                    if (0..3).any(|a| (cell[a] - c[a]).abs() >= r) {
                        offer_sorted(list, p, me, k, &mut best);
                    }
                }
                return best;
            }
            if r == 0 {
                self.scan(c, p, me, k, &mut best);
            } else {
                shell.clear();
                for i in -r..=r {
                    for j in -r..=r {
                        if i.abs() == r || j.abs() == r {
                            for l in -r..=r {
                                let cell = [c[0] + i, c[1] + j, c[2] + l];
                                shell.push((self.box_d2(p, &cell), cell));
                            }
                        } else {
                            for l in [-r, r] {
                                let cell = [c[0] + i, c[1] + j, c[2] + l];
                                shell.push((self.box_d2(p, &cell), cell));
                            }
                        }
                    }
                }
                shell.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
                for &(box_d2, cell) in &shell {
                    if beyond(box_d2, &best, k) {
                        break;
                    }
                    self.scan(cell, p, me, k, &mut best);
                }
            }
            if self.settled(p, c, r, &best, k) {
                return best;
            }
            r += 1;
        }
    }

    /// Whether the k nearest in `best` are final once the (2r+1)³ block of cells around `c`
    /// (`p`'s cell) has been scanned: the k-th is strictly closer than anything outside it.
    fn settled(&self, p: &[f32; 3], c: Cell, r: i32, best: &[(f32, u32)], k: usize) -> bool {
        if best.len() < k {
            return false;
        }
        let gap = (0..3)
            .map(|a| {
                let lo = (c[a] - r) as f64 * self.cell;
                let hi = (c[a] + r + 1) as f64 * self.cell;
                (p[a] as f64 - lo).min(hi - p[a] as f64)
            })
            .fold(f64::INFINITY, f64::min)
            - 1e-9;
        // d2 rounds in f32: a margin keeps "strictly closer" true for the computed values.
        gap > 0.0 && (best[k - 1].0 as f64) < gap * gap * (1.0 - 1e-5)
    }

    /// Squared distance from `p` to the box of `cell`, less a margin for the rounding of
    /// [`Self::cell_of`]'s division: no point filed in the cell is closer.
    fn box_d2(&self, p: &[f32; 3], cell: &Cell) -> f64 {
        let mut s = 0.0;
        for a in 0..3 {
            let x = p[a] as f64;
            let lo = cell[a] as f64 * self.cell;
            let hi = (cell[a] + 1) as f64 * self.cell;
            let d = (lo - x).max(x - hi) - 1e-9;
            if d > 0.0 {
                s += d * d;
            }
        }
        s
    }

    /// Offers the points of one cell to the sorted `best` (at most `k`).
    fn scan(&self, cell: Cell, p: &[f32; 3], me: u32, k: usize, best: &mut Vec<(f32, u32)>) {
        if let Some(list) = self.cells.get(&cell) {
            offer_sorted(list, p, me, k, best);
        }
    }

    /// The cells that hold points, in no particular order.
    pub fn cells(&self) -> impl Iterator<Item = &Cell> {
        self.cells.keys()
    }

    /// The points of the 27 cells around `centre`, looked up once for every query from it.
    pub fn block(&self, centre: Cell) -> Block<'_> {
        self.assert_sorted();
        Block::around(centre, |c| self.points_of_cell(c))
    }

    /// [`Self::nearest`] for a point of `block`'s centre cell from the block alone, or None
    /// when its 27 cells cannot settle the answer (a wider search is needed).
    pub fn nearest_in_block(&self, block: &Block, p: &[f32; 3], me: u32, k: usize) -> Option<Vec<(f32, u32)>> {
        let mut best: Vec<(f32, u32)> = Vec::with_capacity(k + 1);
        if k == 0 || self.len == 0 {
            return Some(best);
        }
        let c = block.centre;
        offer_sorted(block.cells[13], p, me, k, &mut best);
        let mut shell = [(0f64, 0u8); 26];
        let mut n = 0;
        for slot in 0..27u8 {
            if slot != 13 && !block.cells[slot as usize].is_empty() {
                let d = slot_offset(slot as usize);
                shell[n] = (self.box_d2(p, &[c[0] + d[0], c[1] + d[1], c[2] + d[2]]), slot);
                n += 1;
            }
        }
        let shell = &mut shell[..n];
        shell.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        for &(box_d2, slot) in shell.iter() {
            if beyond(box_d2, &best, k) {
                break;
            }
            offer_sorted(block.cells[slot as usize], p, me, k, &mut best);
        }
        self.settled(p, c, 1, &best, k).then_some(best)
    }
}

/// The cell of edge `cell` that holds `p`.
fn cell_of(cell: f64, p: &[f32; 3]) -> Cell {
    p.map(|v| floor_i32(v as f64 / cell))
}

/// The range of cells of edge `cell` a closed ball of `radius` around `p` can touch, inclusive.
fn cells_of_ball(cell: f64, p: &[f32; 3], radius: f64) -> (Cell, Cell) {
    let lo = [0, 1, 2].map(|a| floor_i32((p[a] as f64 - radius) / cell));
    let hi = [0, 1, 2].map(|a| floor_i32((p[a] as f64 + radius) / cell));
    (lo, hi)
}

/// Points keyed by their cell of edge `cell` and sorted by (cell, x, index), in parallel.
fn keyed_by_cell(cell: f64, indices: &[u32], points: &[[f32; 3]]) -> Vec<(Cell, Entry)> {
    let mut keyed: Vec<(Cell, Entry)> = indices
        .par_iter()
        .with_min_len(4096)
        .map(|&i| {
            let p = points[i as usize];
            (cell_of(cell, &p), Entry { index: i, p })
        })
        .collect();
    keyed
        .par_sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.p[0].total_cmp(&b.1.p[0])).then(a.1.index.cmp(&b.1.index)));
    keyed
}

/// [`PointGrid::any_in_box`] over any cell map: `all` walks it, `get` looks one cell up.
fn any_in_box<'a>(
    lo: Cell,
    hi: Cell,
    all: impl ExactSizeIterator<Item = (&'a Cell, &'a [Entry])>,
    get: impl Fn(&Cell) -> Option<&'a [Entry]>,
    mut f: impl FnMut(&[Entry]) -> bool,
) -> bool {
    let cells: i64 = (0..3).map(|a| (hi[a] as i64 - lo[a] as i64 + 1).max(0)).product();
    if cells > all.len() as i64 {
        let mut all = all;
        return all.any(|(c, list)| (0..3).all(|a| lo[a] <= c[a] && c[a] <= hi[a]) && f(list));
    }
    for x in lo[0]..=hi[0] {
        for y in lo[1]..=hi[1] {
            for z in lo[2]..=hi[2] {
                if let Some(list) = get(&[x, y, z]) {
                    if f(list) {
                        return true;
                    }
                }
            }
        }
    }
    false
}

/// One step's new points, grouped by the cells of a [`PointGrid`] of the same edge: one array
/// sorted by (cell, x, index) and each cell's range in it. Built from the sort that inserts
/// them into the grid ([`PointGrid::insert_fresh`]), so it costs no per-cell allocation, and
/// its blocks look up small map values instead of lists.
pub struct FreshPoints {
    cell: f64,
    entries: Vec<Entry>,
    /// Each cell's points: `entries[start..end]`.
    ranges: CellMap<Cell, (u32, u32)>,
}

impl FreshPoints {
    /// The points `indices` of `points` in cells of edge `cell`.
    pub fn new(cell: f64, indices: &[u32], points: &[[f32; 3]]) -> Self {
        FreshPoints::from_keyed(cell, keyed_by_cell(cell, indices, points))
    }

    fn from_keyed(cell: f64, keyed: Vec<(Cell, Entry)>) -> Self {
        assert!(keyed.len() <= u32::MAX as usize, "fresh points fit u32 ranges");
        let mut ranges = CellMap::default();
        let mut start = 0;
        for run in keyed.chunk_by(|a, b| a.0 == b.0) {
            ranges.insert(run[0].0, (start as u32, (start + run.len()) as u32));
            start += run.len();
        }
        let entries = keyed.into_iter().map(|(_, e)| e).collect();
        FreshPoints { cell, entries, ranges }
    }

    pub fn cell_edge(&self) -> f64 {
        self.cell
    }

    /// The cells that hold fresh points, in no particular order.
    pub fn cells(&self) -> impl Iterator<Item = &Cell> {
        self.ranges.keys()
    }

    /// The fresh points of one cell, ascending by x (empty when it holds none).
    pub fn points_of_cell(&self, cell: &Cell) -> &[Entry] {
        self.ranges.get(cell).map_or(&[], |r| self.range(r))
    }

    fn range(&self, &(start, end): &(u32, u32)) -> &[Entry] {
        &self.entries[start as usize..end as usize]
    }

    /// The range of cells a closed ball of `radius` around `p` can touch, inclusive (as the
    /// grid's [`PointGrid::cells_of_ball`]).
    pub fn cells_of_ball(&self, p: &[f32; 3], radius: f64) -> (Cell, Cell) {
        cells_of_ball(self.cell, p, radius)
    }

    /// As [`PointGrid::any_in_box`].
    pub fn any_in_box(&self, lo: Cell, hi: Cell, f: impl FnMut(&[Entry]) -> bool) -> bool {
        let all = self.ranges.iter().map(|(c, r)| (c, self.range(r)));
        any_in_box(lo, hi, all, |c| self.ranges.get(c).map(|r| self.range(r)), f)
    }

    /// As [`PointGrid::block`].
    pub fn block(&self, centre: Cell) -> Block<'_> {
        Block::around(centre, |c| self.points_of_cell(c))
    }
}

/// The points of the 27 cells around one cell ([`PointGrid::block`]).
pub struct Block<'a> {
    pub centre: Cell,
    cells: [&'a [Entry]; 27],
}

impl<'a> Block<'a> {
    /// The 27 cells around `centre`, each looked up by `points_of_cell`.
    fn around(centre: Cell, points_of_cell: impl Fn(&Cell) -> &'a [Entry]) -> Self {
        let mut cells: [&[Entry]; 27] = [&[]; 27];
        for (slot, cell) in cells.iter_mut().enumerate() {
            let d = slot_offset(slot);
            *cell = points_of_cell(&[centre[0] + d[0], centre[1] + d[1], centre[2] + d[2]]);
        }
        // The 27 lists lie scattered over the heap: request them all before the first scan.
        for cell in &cells {
            prefetch(cell);
        }
        Block { centre, cells }
    }

    /// The points of the centre cell.
    pub fn own(&self) -> &'a [Entry] {
        self.cells[13]
    }

    /// Whether the inclusive cell box lies within the 27 cells.
    pub fn covers(&self, lo: Cell, hi: Cell) -> bool {
        (0..3).all(|a| lo[a] >= self.centre[a] - 1 && hi[a] <= self.centre[a] + 1)
    }

    /// Calls `f` with each point of the x slab `x_lo..=x_hi` (as [`x_slab`] cuts it) of each
    /// cell of a box that [`Self::covers`] accepts. Where each slab starts is found by a walk
    /// from where the last call's started in the same cell, kept in `cursors`: a cell's own
    /// points, visited in their x order, ask for slabs that start a step or two apart, and the
    /// walk replaces two binary searches a cell (each a chain of dependent loads) with a few
    /// steps.
    // The negated comparisons are the point: they are `x_slab`'s, NaN included.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn each_in_slab(
        &self,
        lo: Cell,
        hi: Cell,
        x_lo: f64,
        x_hi: f64,
        cursors: &mut SlabCursors,
        mut f: impl FnMut(&Entry),
    ) {
        let (x_lo, x_hi) = (f32_down(x_lo), f32_up(x_hi));
        let c = self.centre;
        for x in lo[0]..=hi[0] {
            for y in lo[1]..=hi[1] {
                for z in lo[2]..=hi[2] {
                    let slot = ((x - c[0] + 1) * 9 + (y - c[1] + 1) * 3 + (z - c[2] + 1)) as usize;
                    let list = self.cells[slot];
                    // The first point at or past x_lo: `x_slab`'s start, walked to.
                    let mut at = (cursors.at[slot] as usize).min(list.len());
                    // The tests are the negations of `x_slab`'s, so a NaN bound or coordinate
                    // falls where it does there.
                    while at > 0 && !(list[at - 1].p[0] < x_lo) {
                        at -= 1;
                    }
                    while at < list.len() && list[at].p[0] < x_lo {
                        at += 1;
                    }
                    cursors.at[slot] = at as u32;
                    for q in &list[at..] {
                        if !(q.p[0] <= x_hi) {
                            break;
                        }
                        f(q);
                    }
                }
            }
        }
    }
}

/// Where the last x slab started in each cell of a [`Block`] ([`Block::each_in_slab`]); a
/// fresh set for each block. Any start is valid (the walk finds the slab from anywhere), so a
/// stale set costs steps, never points.
#[derive(Default)]
pub struct SlabCursors {
    at: [u32; 27],
}

/// The cells at or next to any of `cells` (the 27 around each), ascending, each once.
pub fn cells_around(mut cells: Vec<Cell>) -> Vec<Cell> {
    cells.par_sort_unstable();
    cells.dedup();
    let mut around: Vec<Cell> = cells
        .par_iter()
        .with_min_len(1024)
        .flat_map_iter(|c| (0..27).map(slot_offset).map(move |d| [c[0] + d[0], c[1] + d[1], c[2] + d[2]]))
        .collect();
    around.par_sort_unstable();
    around.dedup();
    around
}

/// Asks the CPU to bring `data`'s cache lines in (a hint: no effect on the results, and
/// none at all off x86-64).
#[inline(always)]
pub fn prefetch<T>(data: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let (start, bytes) = (data.as_ptr() as *const i8, std::mem::size_of_val(data));
        for offset in (0..bytes).step_by(64) {
            // SAFETY: prefetching is a hint that never faults; every address lies in `data`.
            unsafe { _mm_prefetch(start.add(offset), _MM_HINT_T0) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = data;
}

/// The cell offset of slot `slot` of a [`Block`] (x major, z minor; slot 13 the centre).
fn slot_offset(slot: usize) -> [i32; 3] {
    let s = slot as i32;
    [s / 9 - 1, s / 3 % 3 - 1, s % 3 - 1]
}

/// Whether a cell whose box is `box_d2` from the query holds nothing that can enter the full
/// `best` (d2 rounds in f32: the margin keeps "farther" true for the computed values).
#[inline]
fn beyond(box_d2: f64, best: &[(f32, u32)], k: usize) -> bool {
    best.len() == k && box_d2 * (1.0 - 1e-5) > best[k - 1].0 as f64
}

/// Whether a point `dx` away along x alone (f64 of the f32 coordinates) has an f32 d² strictly
/// above `bound`: d² rounds down by at most a few parts in 10⁷, inside the margin, and the
/// floor keeps |Δx| far above where its f32 square could underflow.
#[inline]
fn beyond_along_x(dx: f64, bound: f32) -> bool {
    dx * dx > bound as f64 * (1.0 + 1e-5) + 1e-30
}

/// The points of a cell's list (as [`PointGrid::block`] and [`PointGrid::any_in_box`] hand
/// them out, sorted by x) with x in `lo..=hi`.
pub fn x_slab(list: &[Entry], lo: f64, hi: f64) -> &[Entry] {
    // f32 bounds no tighter than `lo` and `hi`: the searches compare in f32 and lose nothing
    // in the range (they may keep a point an ulp outside it, which the caller's test rejects).
    let (lo, hi) = (f32_down(lo), f32_up(hi));
    let list = &list[list.partition_point(|q| q.p[0] < lo)..];
    &list[..list.partition_point(|q| q.p[0] <= hi)]
}

/// A neighbour (d², index) as one integer whose order is the canonical one, `total_cmp` on
/// d² then the index: comparisons and sorts of lists become integer ones, without branches
/// on the tie.
#[inline(always)]
pub fn order_key(d2: f32, index: u32) -> u64 {
    // `total_cmp`'s own map of the bits to a signed integer, then shifted to unsigned.
    let b = d2.to_bits() as i32;
    let t = b ^ (((b >> 31) as u32) >> 1) as i32;
    (((t as u32) ^ 0x8000_0000) as u64) << 32 | index as u64
}

/// The (d², index) of an [`order_key`], bit for bit.
#[inline(always)]
pub fn from_order_key(key: u64) -> (f32, u32) {
    let t = ((key >> 32) as u32 ^ 0x8000_0000) as i32;
    let b = t ^ (((t >> 31) as u32) >> 1) as i32;
    (f32::from_bits(b as u32), key as u32)
}

/// Cells up to this long are scanned whole by [`offer_sorted`].
const SHORT_CELL: usize = 32;

/// [`offer`] for a cell sorted by x: while `best` is not full, first the points nearest `p`'s
/// x from both sides until it is; then from there outwards in both directions, each
/// direction stopping once |Δx| alone puts a point beyond the full `best` (so are all after
/// it). Offers a subset of the points that contains every one `offer` would keep, so `best`
/// ends the same.
#[inline]
fn offer_sorted(list: &[Entry], p: &[f32; 3], me: u32, k: usize, best: &mut Vec<(f32, u32)>) {
    // A short cell is cheaper to scan whole than to search and walk.
    if list.len() <= SHORT_CELL {
        return offer(list, p, me, k, best);
    }
    let x = p[0];
    let mid = list.partition_point(|q| q.p[0] < x);
    // A `best` not yet full (the query's own cell) is first filled from up to k points around
    // `p`'s x, from both sides (clipped at the list's ends; `me` may be among them): its k-th
    // is then a tighter bound for the walks than k points from one side give (fewer points
    // walked, and fewer inserted). A full `best` walks from `mid` at once, so a cell wholly on
    // one side of `p` stops at its first point when that is already too far.
    let (lo, hi) =
        if best.len() < k { (mid.saturating_sub(k / 2), (mid + k.div_ceil(2)).min(list.len())) } else { (mid, mid) };
    offer(&list[lo..hi], p, me, k, best);
    for q in &list[hi..] {
        if best.len() == k && beyond_along_x(q.p[0] as f64 - x as f64, best[k - 1].0) {
            break;
        }
        offer_one(q, p, me, k, best);
    }
    for q in list[..lo].iter().rev() {
        if best.len() == k && beyond_along_x(x as f64 - q.p[0] as f64, best[k - 1].0) {
            break;
        }
        offer_one(q, p, me, k, best);
    }
}

/// Offers `list` to the sorted `best` (at most `k` by (d², index)), `me` left out.
#[inline]
fn offer(list: &[Entry], p: &[f32; 3], me: u32, k: usize, best: &mut Vec<(f32, u32)>) {
    for q in list {
        offer_one(q, p, me, k, best);
    }
}

#[inline(always)]
fn offer_one(q: &Entry, p: &[f32; 3], me: u32, k: usize, best: &mut Vec<(f32, u32)>) {
    if q.index == me {
        return;
    }
    let e = (d2(p, &q.p), q.index);
    if best.len() == k {
        let last = best[k - 1];
        if e.0.total_cmp(&last.0).then(e.1.cmp(&last.1)).is_ge() {
            return;
        }
        best.pop();
    }
    let at = best.partition_point(|b| b.0.total_cmp(&e.0).then(b.1.cmp(&e.1)).is_lt());
    best.insert(at, e);
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The first k other points by (d², index), by sorting all of them.
    fn brute_force(points: &[[f32; 3]], me: usize, k: usize) -> Vec<(f32, u32)> {
        let mut all: Vec<(f32, u32)> =
            (0..points.len()).filter(|&j| j != me).map(|j| (d2(&points[me], &points[j]), j as u32)).collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        all.truncate(k);
        all
    }

    /// Both queries against brute force on clustered points with exact duplicates (ties broken
    /// by index) and far outliers (wider than a block), at cell edges from far below to far
    /// above the K-th distance, so the shell pruning, the block's fallback and the
    /// exhaustion stop are all taken.
    #[test]
    fn nearest_queries_match_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut points: Vec<[f32; 3]> = Vec::new();
        for _ in 0..6 {
            let c: [f32; 3] = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            for _ in 0..150 {
                points.push([0, 1, 2].map(|a| c[a] + rng.random_range(-0.05f32..0.05)));
            }
        }
        for i in 0..40 {
            points.push(points[i * 7]);
        }
        for _ in 0..10 {
            points.push([0, 1, 2].map(|_| rng.random_range(-1.5f32..1.5)));
        }
        for _ in 0..3 {
            points.push([0, 1, 2].map(|_| rng.random_range(-30.0f32..30.0)));
        }
        for edge in [0.002, 0.025, 0.05, 0.2, 0.7, 50.0] {
            let mut grid = PointGrid::new(edge);
            for (i, p) in points.iter().enumerate() {
                grid.insert(i as u32, p);
            }
            grid.sort_cells();
            for k in [1, 16] {
                let mut settled = 0;
                for me in 0..points.len() {
                    let want = brute_force(&points, me, k);
                    assert_eq!(grid.nearest(&points, me as u32, k), want, "nearest, edge {edge}, k {k}, point {me}");
                    let block = grid.block(grid.cell_of(&points[me]));
                    if let Some(got) = grid.nearest_in_block(&block, &points[me], me as u32, k) {
                        assert_eq!(got, want, "nearest_in_block, edge {edge}, k {k}, point {me}");
                        settled += 1;
                    }
                }
                // The block settles most queries except where cells are far smaller than the
                // K-th distance.
                if edge >= 0.2 {
                    assert!(settled > points.len() / 2, "edge {edge}, k {k}: {settled} settled by the block");
                }
            }
        }
    }

    /// The integer keys sort as `total_cmp` then the index does, over finite, infinite, zero
    /// and NaN d² of both signs, and give the pair back bit for bit.
    #[test]
    fn order_keys_sort_as_the_canonical_order() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let special = [0.0f32, -0.0, 1.0, -1.0, f32::MIN_POSITIVE, 1e-45, f32::MAX, f32::INFINITY, f32::NEG_INFINITY];
        let mut pairs: Vec<(f32, u32)> = Vec::new();
        for &d in &special {
            for idx in [0, 1, 7, u32::MAX] {
                pairs.push((d, idx));
            }
        }
        pairs.push((f32::NAN, 3));
        pairs.push((-f32::NAN, 3));
        for _ in 0..2000 {
            let d = f32::from_bits(rng.random::<u32>());
            pairs.push((d, rng.random_range(0..4)));
            pairs.push((rng.random_range(0.0f32..1e-3), rng.random_range(0..4)));
        }
        for &(d, i) in &pairs {
            let back = from_order_key(order_key(d, i));
            assert_eq!((back.0.to_bits(), back.1), (d.to_bits(), i), "{d} {i}");
        }
        for (a, b) in pairs.iter().zip(pairs.iter().skip(1).chain(pairs.iter().rev())) {
            let want = a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
            assert_eq!(order_key(a.0, a.1).cmp(&order_key(b.0, b.1)), want, "{a:?} {b:?}");
        }
    }

    /// The f32 slab holds every point whose x (as f64) lies in the f64 range, at ranges
    /// whose ends fall between, on and next to the f32 coordinates.
    #[test]
    fn x_slab_keeps_the_whole_range() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut list: Vec<Entry> =
            (0..400).map(|i| Entry { index: i, p: [rng.random_range(-1.0f32..1.0), 0.0, 0.0] }).collect();
        list.sort_by(|a, b| a.p[0].total_cmp(&b.p[0]));
        for _ in 0..2000 {
            let a = list[rng.random_range(0..list.len())].p[0] as f64;
            let lo = a + rng.random_range(-1e-7..1e-7) * [0.0, 1.0][rng.random_range(0..2)];
            let hi = lo + rng.random_range(0.0..0.3);
            let slab = x_slab(&list, lo, hi);
            let want = list.iter().filter(|q| (q.p[0] as f64) >= lo && (q.p[0] as f64) <= hi).count();
            let got = slab.iter().filter(|q| (q.p[0] as f64) >= lo && (q.p[0] as f64) <= hi).count();
            assert_eq!(got, want, "range {lo}..={hi}");
        }
    }

    /// The walked slabs of a block are `x_slab`'s, cell by cell, whatever order the queries
    /// come in (ascending x as a cell's points ask, descending, random) and however the cursors
    /// were left: cells with many equal x, one point, and none; boxes of one to all 27 cells;
    /// NaN bounds now and then.
    #[test]
    fn walked_slabs_are_the_binary_searched_ones() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let mut grid = PointGrid::new(0.1);
        let mut index = 0;
        for x in 0..3 {
            for y in 0..3 {
                for z in 0..3 {
                    // Cell (x, y, z) holds 0, 1 or up to 300 points, x on a coarse lattice.
                    let n = [0, 1, rng.random_range(2..300)][(x + y + z) % 3];
                    for _ in 0..n {
                        let at = |c: i32, r: f32| (c as f32 + r) * 0.1;
                        let p =
                            [at(x as i32, rng.random_range(0..20) as f32 / 20.0), at(y as i32, 0.5), at(z as i32, 0.5)];
                        grid.insert(index, &p);
                        index += 1;
                    }
                }
            }
        }
        grid.sort_cells();
        let block = grid.block([1, 1, 1]);
        let mut cursors = SlabCursors::default();
        for order in 0..3 {
            let mut centres: Vec<f64> = (0..500).map(|_| rng.random_range(-0.05..0.35)).collect();
            match order {
                0 => centres.sort_by(f64::total_cmp),
                1 => centres.sort_by(|a, b| b.total_cmp(a)),
                _ => {}
            }
            for c in centres {
                let r = rng.random_range(0.0..0.12);
                let lo = [0, 1, 2].map(|_| rng.random_range(0..3));
                let hi = lo.map(|l| rng.random_range(l..3));
                // Now and then a NaN bound: the walk must fall where the searches do.
                let (x_lo, x_hi) = match rng.random_range(0..25) {
                    0 => (f64::NAN, c + r),
                    1 => (c - r, f64::NAN),
                    _ => (c - r, c + r),
                };
                let mut got: Vec<u32> = Vec::new();
                block.each_in_slab(lo, hi, x_lo, x_hi, &mut cursors, |q| got.push(q.index));
                let mut want: Vec<u32> = Vec::new();
                for x in lo[0]..=hi[0] {
                    for y in lo[1]..=hi[1] {
                        for z in lo[2]..=hi[2] {
                            want.extend(x_slab(grid.points_of_cell(&[x, y, z]), x_lo, x_hi).iter().map(|q| q.index));
                        }
                    }
                }
                assert_eq!(got, want, "order {order}, slab {x_lo}..={x_hi}, box {lo:?}..={hi:?}");
            }
        }
    }

    /// A copy keeps every cell's spare capacity, and the same points in the same order.
    #[test]
    fn a_copy_keeps_each_cells_spare_capacity() {
        let mut grid = PointGrid::new(0.1);
        for i in 0..1000u32 {
            grid.insert(i, &[(i % 37) as f32 * 0.013, (i % 11) as f32 * 0.03, 0.0]);
        }
        grid.sort_cells();
        assert!(grid.cells.values().any(|l| l.capacity() > l.len()), "some cell has spare capacity to keep");
        let copy = grid.clone();
        assert_eq!(copy.len(), grid.len());
        for (cell, list) in &grid.cells {
            let other = &copy.cells[cell];
            assert_eq!(other.capacity(), list.capacity(), "cell {cell:?}");
            assert!(other.iter().zip(list).all(|(a, b)| a.index == b.index && a.p == b.p));
            assert_eq!(other.len(), list.len());
        }
    }

    /// The fresh points `insert_fresh` returns, and those `FreshPoints::new` builds, are the
    /// grid of the added points alone: the same cells, each in the same order, by cell lookup,
    /// by block and by box walk (a box smaller and one larger than the map); the grid they
    /// were added to ends as one-by-one inserts leave it.
    #[test]
    fn fresh_points_are_the_grid_of_the_points_added() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let points: Vec<[f32; 3]> = (0..6000)
            .map(|_| [rng.random_range(0..30) as f32 * 0.01, rng.random_range(0.0..0.4), rng.random_range(0.0..0.4)])
            .collect();
        let (old, new): (Vec<u32>, Vec<u32>) = (0..points.len() as u32).partition(|i| i % 4 != 0);
        let mut grid = PointGrid::new(0.05);
        grid.insert_many(&old, &points);
        grid.sort_cells();
        let mut want_grid = grid.clone();
        let fresh = grid.insert_fresh(&new, &points);
        grid.sort_cells();
        for &i in &new {
            want_grid.insert(i, &points[i as usize]);
        }
        want_grid.sort_cells();
        let mut alone = PointGrid::new(0.05);
        alone.insert_many(&new, &points);
        alone.sort_cells();
        let ids = |list: &[Entry]| list.iter().map(|e| e.index).collect::<Vec<u32>>();
        for (cell, list) in &want_grid.cells {
            assert_eq!(ids(grid.points_of_cell(cell)), ids(list), "grid cell {cell:?}");
        }
        for built in [fresh, FreshPoints::new(0.05, &new, &points)] {
            assert_eq!(built.cells().count(), alone.cells.len());
            for (cell, list) in &alone.cells {
                assert_eq!(ids(built.points_of_cell(cell)), ids(list), "fresh cell {cell:?}");
                let (a, b) = (built.block(*cell), alone.block(*cell));
                for slot in 0..27 {
                    assert_eq!(ids(a.cells[slot]), ids(b.cells[slot]), "block of {cell:?}, slot {slot}");
                }
            }
            for (lo, hi) in [([1, 2, 0], [3, 4, 2]), ([-100, -100, -100], [100, 100, 100])] {
                let (mut got, mut want) = (Vec::new(), Vec::new());
                built.any_in_box(lo, hi, |list| {
                    got.extend(ids(list));
                    false
                });
                alone.any_in_box(lo, hi, |list| {
                    want.extend(ids(list));
                    false
                });
                got.sort_unstable();
                want.sort_unstable();
                assert!(!want.is_empty());
                assert_eq!(got, want, "box {lo:?}..={hi:?}");
            }
        }
    }

    /// `insert_many` leaves every cell as one-by-one inserts in index order do: same points,
    /// same order (equal x included), over pieces, into cells that already hold points, and
    /// into a few cells of a large grid (the other way `sort_cells` takes).
    #[test]
    fn insert_many_orders_cells_as_single_inserts() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // Few distinct x values, so equal x within a cell is common; over 2²⁰ points in the
        // first batch, so it is inserted in two pieces.
        let mut points: Vec<[f32; 3]> = (0..(3 << 20) / 2 + 3000)
            .map(|_| [rng.random_range(0..40) as f32 * 0.01, rng.random_range(0.0..0.3), rng.random_range(0.0..0.3)])
            .collect();
        let (first, second): (Vec<u32>, Vec<u32>) = (0..points.len() as u32).partition(|i| i % 3 != 0);
        let third: Vec<u32> = (points.len() as u32..points.len() as u32 + 12).collect();
        points.extend((0..12).map(|j| [[0.01, 0.26][j % 2], 0.02 + 0.001 * (j / 4) as f32, 0.2]));
        let mut one = PointGrid::new(0.05);
        let mut many = PointGrid::new(0.05);
        for ids in [&first, &second, &third] {
            for &i in ids.iter() {
                one.insert(i, &points[i as usize]);
            }
            one.sort_cells();
            many.insert_many(ids, &points);
            many.sort_cells();
        }
        assert_eq!(one.len(), many.len());
        assert_eq!(one.cells.len(), many.cells.len());
        for (cell, list) in &one.cells {
            let got: Vec<u32> = many.points_of_cell(cell).iter().map(|e| e.index).collect();
            let want: Vec<u32> = list.iter().map(|e| e.index).collect();
            assert_eq!(got, want, "cell {cell:?}");
        }
    }
}

//! Search-Then-Query over an episode's growing B_t, step by step, recomputing only what the
//! step's changes can reach. Each step gives exactly the result of [`search_then_query`]
//! on B_t ∩ radius (same kept points in the same order, same density bits, flags and
//! threshold); `tests/stq.rs` checks that on every step of several episodes.
//!
//! What a step changes, and what is recomputed:
//! - the radius window moves with the camera: points enter and leave it (only the new points
//!   and those in buckets the window's sphere cuts are tested, see `window`);
//! - occupancy counts change only in the voxels of entering/leaving points; Eq. 4 is
//!   re-tested for entering points and for the window points within reach of a voxel whose
//!   occupied state flipped;
//! - the K nearest survivors of a point change only if one of them was removed (then it is
//!   re-queried, like the new survivors) or a new survivor is closer than its K-th
//!   neighbour (then the newcomers, listed by survivor-grid cell from the sort that inserts
//!   them, are merged into its list); only survivors in grid cells next to a change, and the few
//!   whose K-th ball is wider than a cell (kept as a list while rows are written, not found
//!   by a pass over B_t), are looked at, and their lists are rewritten in place;
//! - a peak flag (K density lookups) changes only where a list or a density changed: it is
//!   kept per point and recomputed for the rewritten rows and the standing peaks that list
//!   one when the step removed nothing (no density fell; finding those reads the rows of the
//!   last step's Λ, so it grows with Λ), else for the survivors in and next to the cells
//!   whose rows were rewritten, and for the wide ones;
//! - the Γ quantile (a parallel histogram, then one select in a bin) and the output are
//!   recomputed over all survivors every step: linear passes, cheap next to the neighbour
//!   queries.
//!
//! [`search_then_query`]: super::search_then_query

use rayon::prelude::*;

use super::grid::{
    cells_around, clone_lists_with_spare, clone_with_spare, from_order_key, order_key, prefetch, x_slab, Block, Cell,
    Entry, FreshPoints, PointGrid, SlabCursors,
};
use super::window::RadiusWindow;
use super::{density_of, eq4_neighbourhood, near_occupied, quantile, voxel_key, StqParams, StqResult};
use super::{CellMap, CellSet};

type Voxel = (i32, i32, i32);

/// Per-task buffers of the neighbour update, reused from survivor to survivor.
#[derive(Default)]
struct Scratch {
    /// Newcomers within the survivor's K-th distance, as [`order_key`]s.
    fresh: Vec<u64>,
    /// Where the newcomers' x slabs started in the cell's block, for the next survivor.
    cursors: SlabCursors,
    /// (survivor, now wide) for each wide flag that changes.
    flips: Vec<(u32, bool)>,
    /// The survivors whose rows were rewritten (on a step that removed nothing).
    rows: Vec<u32>,
}

/// What one task of the neighbour update reports: its wide flags that changed, and the rows
/// it rewrote (on a step that removed nothing) or the cells holding them (on one that did).
#[derive(Default)]
struct Rewrites {
    flips: Vec<(u32, bool)>,
    rows: Vec<u32>,
    cells: Vec<Cell>,
}

/// The neighbour lists (`kk` slots a point) and densities of B_t, read and written in place
/// by parallel tasks. Each survivor lies in one cell of the survivor grid, and the wide
/// survivors the update visits lie outside the cells it visits, so giving each task one cell
/// (or a chunk of those wide survivors) gives every row to one task: no row is read or
/// written by two tasks, which is what the `unsafe` methods require of their callers.
struct RowSlots<'a> {
    lists: *mut (f32, u32),
    density: *mut f32,
    points: usize,
    kk: usize,
    _owns: std::marker::PhantomData<&'a mut [(f32, u32)]>,
}

// SAFETY: the tasks touch disjoint rows (see above); the pointers outlive them by `'a`.
unsafe impl Sync for RowSlots<'_> {}

impl<'a> RowSlots<'a> {
    fn new(lists: &'a mut [(f32, u32)], density: &'a mut [f32], kk: usize) -> Self {
        assert_eq!(lists.len(), density.len() * kk, "kk list slots a point");
        RowSlots {
            lists: lists.as_mut_ptr(),
            density: density.as_mut_ptr(),
            points: density.len(),
            kk,
            _owns: std::marker::PhantomData,
        }
    }

    /// The first `k` entries of row `i`.
    ///
    /// # Safety
    /// No other task writes row `i` while the slice lives.
    unsafe fn read(&self, i: usize, k: usize) -> &[(f32, u32)] {
        assert!(i < self.points && k <= self.kk);
        std::slice::from_raw_parts(self.lists.add(i * self.kk), k)
    }

    /// The first `k` entries of row `i`, to be changed in place.
    ///
    /// # Safety
    /// No other task reads or writes row `i` while the slice lives.
    #[allow(clippy::mut_from_ref)]
    unsafe fn row_mut(&self, i: usize, k: usize) -> &mut [(f32, u32)] {
        assert!(i < self.points && k <= self.kk);
        std::slice::from_raw_parts_mut(self.lists.add(i * self.kk), k)
    }

    /// Sets row `i`'s density.
    ///
    /// # Safety
    /// As [`Self::row_mut`].
    unsafe fn set_density(&self, i: usize, density: f32) {
        assert!(i < self.points);
        *self.density.add(i) = density;
    }

    /// Sets row `i`'s first entries to `nb` and its density.
    ///
    /// # Safety
    /// No other task reads or writes row `i` meanwhile.
    unsafe fn write(&self, i: usize, nb: &[(f32, u32)], density: f32) {
        self.row_mut(i, nb.len()).copy_from_slice(nb);
        self.set_density(i, density);
    }

    /// Asks for row `i`'s cache lines (a hint; reads nothing).
    ///
    /// # Safety
    /// As [`Self::read`].
    unsafe fn prefetch(&self, i: usize) {
        prefetch(self.read(i, self.kk));
    }
}

pub struct IncrementalStq {
    params: StqParams,
    /// B_t in arrival order; indices into it are the point ids.
    xyz: Vec<[f32; 3]>,
    /// Which points of B_t are within the radius of the last step's centre.
    window: RadiusWindow,
    /// Window points per occupancy voxel.
    occupancy: CellMap<Voxel, Vec<u32>>,
    occupied_voxels: usize,
    /// Passed Eq. 4 at the last step (implies in the window).
    searched: Vec<bool>,
    survivors: PointGrid,
    /// k = min(K, survivors − 1) of the last step.
    k: usize,
    /// Canonical neighbours of each survivor as (d², index), `params.k` slots per point,
    /// first `k` valid. The d² are kept so a merge does not re-read the neighbours'
    /// positions, scattered over B_t.
    neighbours: Vec<(f32, u32)>,
    density: Vec<f32>,
    /// Λ membership of each survivor at the last step (its density at least that of each of
    /// its K nearest).
    peak: Vec<bool>,
    /// The survivors whose `peak` is set, ascending: Λ at the last step, listed by `sample`.
    peak_ids: Vec<u32>,
    /// One bit a point: the rows rewritten this step, set while the peaks are rechecked on a
    /// step that removed nothing and cleared after.
    rewritten: Vec<u64>,
    /// Survivors whose K-th ball reaches past one cell edge of the survivor grid
    /// ([`is_wide`]), as a flag per point and a list, kept up to date as rows are written so
    /// that finding them is not a pass over B_t. Valid for the cell edge `wide_edge`.
    wide: Vec<bool>,
    wide_ids: Vec<u32>,
    wide_edge: f64,
    /// This step's added and removed survivors as flags per point: set for the step's
    /// changes and cleared after them, so a step costs its changes here, not a pass over B_t.
    is_added: Vec<bool>,
    is_removed: Vec<bool>,
    /// The survivors' ids and densities, rebuilt every step in buffers kept from step to
    /// step: a fresh allocation of B_t's size each step costs its page faults again.
    survivor_list: Vec<u32>,
    survivor_density: Vec<f32>,
}

/// A copy with the same spare capacity as the original (a derived clone would have none), so
/// the copy's next step costs what the original's would: the benchmark times step 15 on
/// copies of the state after step 14.
impl Clone for IncrementalStq {
    fn clone(&self) -> Self {
        IncrementalStq {
            params: self.params.clone(),
            xyz: clone_with_spare(&self.xyz),
            window: self.window.clone(),
            occupancy: clone_lists_with_spare(&self.occupancy),
            occupied_voxels: self.occupied_voxels,
            searched: clone_with_spare(&self.searched),
            survivors: self.survivors.clone(),
            k: self.k,
            neighbours: clone_with_spare(&self.neighbours),
            density: clone_with_spare(&self.density),
            peak: clone_with_spare(&self.peak),
            peak_ids: clone_with_spare(&self.peak_ids),
            rewritten: clone_with_spare(&self.rewritten),
            wide: clone_with_spare(&self.wide),
            wide_ids: clone_with_spare(&self.wide_ids),
            wide_edge: self.wide_edge,
            is_added: clone_with_spare(&self.is_added),
            is_removed: clone_with_spare(&self.is_removed),
            survivor_list: clone_with_spare(&self.survivor_list),
            survivor_density: clone_with_spare(&self.survivor_density),
        }
    }
}

impl IncrementalStq {
    pub fn new(params: &StqParams) -> Self {
        // A first guess at the grid edge; `tune_grid` adapts it to the points.
        let cell = (params.voxel / 4.0).max(1e-3);
        IncrementalStq {
            params: params.clone(),
            xyz: Vec::new(),
            window: RadiusWindow::new(params.radius),
            occupancy: CellMap::default(),
            occupied_voxels: 0,
            searched: Vec::new(),
            survivors: PointGrid::new(cell),
            k: 0,
            neighbours: Vec::new(),
            density: Vec::new(),
            peak: Vec::new(),
            peak_ids: Vec::new(),
            rewritten: Vec::new(),
            wide: Vec::new(),
            wide_ids: Vec::new(),
            wide_edge: f64::NAN,
            is_added: Vec::new(),
            is_removed: Vec::new(),
            survivor_list: Vec::new(),
            survivor_density: Vec::new(),
        }
    }

    /// B_t so far: the indices of [`StqResult::keep`] point into it.
    pub fn points(&self) -> &[[f32; 3]] {
        &self.xyz
    }

    /// Adds the step's new points (B_t = B_{t−1} ∪ new) and samples B_t within the radius
    /// of `centre`. `keep` holds indices into [`Self::points`], ascending.
    pub fn step(&mut self, new_points: &[[f32; 3]], centre: [f64; 3]) -> StqResult {
        let kk = self.params.k;
        let n = self.xyz.len() + new_points.len();
        assert!(n <= u32::MAX as usize, "B_t indices fit in u32");
        self.xyz.extend_from_slice(new_points);
        self.searched.resize(n, false);
        self.neighbours.resize(n * kk, (0.0, 0));
        self.density.resize(n, 0.0);
        self.peak.resize(n, false);
        self.rewritten.resize(n.div_ceil(64), 0);
        self.wide.resize(n, false);
        self.is_added.resize(n, false);
        self.is_removed.resize(n, false);
        let (entering, leaving) = self.window.step(&self.xyz, &centre);
        let flipped = self.update_occupancy(&entering, &leaving);
        let (added, removed) = self.update_search(&entering, &leaving, &flipped);
        let survivors = self.update_neighbours(&added, &removed);
        let result = self.sample(&survivors);
        self.survivor_list = survivors;
        result
    }

    /// Updates the voxels' window points; returns the voxels whose occupied state flipped.
    fn update_occupancy(&mut self, entering: &[u32], leaving: &[u32]) -> Vec<Voxel> {
        let s = self.params.voxel;
        let min = self.params.occupancy_min_points as usize;
        let mut before: CellMap<Voxel, usize> = CellMap::default();
        let mut gone: CellMap<Voxel, Vec<u32>> = CellMap::default();
        for &i in leaving {
            gone.entry(voxel_key(&self.xyz[i as usize], s)).or_default().push(i);
        }
        for (v, mut ids) in gone {
            ids.sort_unstable();
            let list = self.occupancy.get_mut(&v).expect("a leaving point is in its voxel");
            before.entry(v).or_insert(list.len());
            list.retain(|i| ids.binary_search(i).is_err());
        }
        for &i in entering {
            let v = voxel_key(&self.xyz[i as usize], s);
            let list = self.occupancy.entry(v).or_default();
            before.entry(v).or_insert(list.len());
            list.push(i);
        }
        let mut flipped = Vec::new();
        for (v, old) in before {
            let now = self.occupancy.get(&v).map_or(0, Vec::len);
            if now == 0 {
                self.occupancy.remove(&v);
            }
            if (old >= min) != (now >= min) {
                if now >= min {
                    self.occupied_voxels += 1;
                } else {
                    self.occupied_voxels -= 1;
                }
                flipped.push(v);
            }
        }
        flipped.sort_unstable();
        flipped
    }

    /// Re-tests Eq. 4 where it can have changed; returns the survivors added and removed,
    /// ascending.
    fn update_search(&mut self, entering: &[u32], leaving: &[u32], flipped: &[Voxel]) -> (Vec<u32>, Vec<u32>) {
        let params = &self.params;
        let mut dirty: CellSet<Voxel> = CellSet::default();
        for v in flipped {
            dirty.extend(eq4_neighbourhood(*v, params).filter(|w| self.occupancy.contains_key(w)));
        }
        let mut retest: Vec<u32> = entering.to_vec();
        for v in &dirty {
            retest.extend_from_slice(&self.occupancy[v]);
        }
        retest.sort_unstable();
        retest.dedup();
        let min = params.occupancy_min_points as usize;
        let occupancy = &self.occupancy;
        let occupied = |v: &Voxel| occupancy.get(v).is_some_and(|l| l.len() >= min);
        let status: Vec<bool> = retest
            .par_iter()
            .with_min_len(1024)
            .map(|&i| near_occupied(&self.xyz[i as usize], params, occupied))
            .collect();
        let mut added = Vec::new();
        let mut removed: Vec<u32> = leaving.iter().copied().filter(|&i| self.searched[i as usize]).collect();
        for (&i, &now) in retest.iter().zip(&status) {
            let was = self.searched[i as usize];
            if now && !was {
                added.push(i);
            } else if was && !now {
                removed.push(i);
            }
        }
        removed.sort_unstable();
        for &i in &added {
            self.searched[i as usize] = true;
        }
        for &i in &removed {
            self.searched[i as usize] = false;
        }
        (added, removed)
    }

    /// Updates the survivor grid and the K nearest of every survivor whose neighbour set the
    /// changes can reach: new survivors and those that lost a neighbour are re-queried;
    /// those with a newcomer within their K-th distance merge the newcomers into their list
    /// (the K nearest of S ∪ A are the K nearest of (K nearest of S) ∪ A).
    /// Returns the survivors' ids, ascending.
    fn update_neighbours(&mut self, added: &[u32], removed: &[u32]) -> Vec<u32> {
        self.survivors.remove(removed, &self.xyz);
        for &i in removed {
            self.wide[i as usize] = false;
        }
        let n = self.survivors.len() + added.len();
        let k = if n == 0 { 0 } else { self.params.k.min(n - 1) };
        let requery_all = k != self.k;
        // The peak recheck after a step that removed nothing needs the rewritten rows, after
        // one that did the cells holding them (`peaks_after_growth`, `peaks_to_update`).
        let grew = removed.is_empty();
        // The newcomers by survivor-grid cell, for the merges; a full re-query needs none.
        let fresh = if requery_all {
            self.survivors.insert_many(added, &self.xyz);
            None
        } else {
            Some(self.survivors.insert_fresh(added, &self.xyz))
        };
        self.survivors.sort_cells();
        let mut all = std::mem::take(&mut self.survivor_list);
        self.survivor_ids(&mut all);
        self.tune_grid(&all, k);
        let edge = self.survivors.cell_edge();
        let changes = !added.is_empty() || !removed.is_empty();
        if !requery_all && !changes {
            return all;
        }
        if !requery_all && self.wide_edge != edge {
            self.find_wide(&all);
        }
        if !requery_all {
            self.mark_changes(added, removed, true);
        }
        // The lists are written in place by the tasks below, each the only one to read or
        // write its rows; taken out of `self` so nothing else reaches them meanwhile.
        let mut neighbours = std::mem::take(&mut self.neighbours);
        let mut density = std::mem::take(&mut self.density);
        let slots = RowSlots::new(&mut neighbours, &mut density, self.params.k);
        let this = &*self;
        let grid = &self.survivors;
        let query = |block: &Block, e: &Entry| {
            grid.nearest_in_block(block, &e.p, e.index, k).unwrap_or_else(|| grid.nearest(&this.xyz, e.index, k))
        };
        // Notes when survivor `i`'s wide flag flips with its new list `nb`.
        let note_wide = |i: u32, nb: &[(f32, u32)], flips: &mut Vec<(u32, bool)>| {
            let wide = k > 0 && is_wide(nb[k - 1].0, edge);
            if wide != this.wide[i as usize] {
                flips.push((i, wide));
            }
        };
        // Writes survivor `i`'s new list and notes when its wide flag flips.
        let write = |i: u32, nb: &[(f32, u32)], flips: &mut Vec<(u32, bool)>| {
            // SAFETY: row `i` belongs to the calling task alone (see `RowSlots`).
            unsafe { slots.write(i as usize, nb, density_of(nb)) };
            note_wide(i, nb, flips);
        };
        let rewrites: Vec<Rewrites> = if requery_all {
            // Every survivor re-queried, cell by cell: the 27 cells around are looked up once.
            let cells: Vec<Cell> = grid.cells().copied().collect();
            cells
                .par_iter()
                .with_min_len(16)
                .map(|c| {
                    let block = grid.block(*c);
                    let mut flips = Vec::new();
                    for e in block.own() {
                        write(e.index, &query(&block, e), &mut flips);
                    }
                    // Every peak is recomputed after a full re-query: no cells to note.
                    Rewrites { flips, rows: Vec::new(), cells: Vec::new() }
                })
                .collect()
        } else {
            let (is_added, is_removed) = (&this.is_added, &this.is_removed);
            // Rebuilt in the survivor grid's cells if `tune_grid` changed them.
            let newcomers = match fresh {
                Some(fresh) if fresh.cell_edge() == edge => fresh,
                _ => FreshPoints::new(edge, added, &this.xyz),
            };
            let old = this.k;
            let (cells, wide) = this.candidates(&newcomers, removed);
            // Survivor `e`'s list if it changes: re-queried when it is new or lost a
            // neighbour, the newcomers merged in otherwise. `e` carries the position, so
            // B_t's arrival-ordered array is not read. Returns whether the row was rewritten.
            let update = |e: &Entry, blocks: Option<(&Block, &Block)>, scratch: &mut Scratch| -> bool {
                let i = e.index as usize;
                // SAFETY (every access to row `i` below): the row belongs to the calling task
                // alone, and each slice read from it is dropped before it is written.
                let requery = is_added[i]
                    || (!removed.is_empty()
                        && unsafe { slots.read(i, old) }.iter().any(|&(_, j)| is_removed[j as usize]));
                if requery {
                    let nb = match blocks {
                        Some((_, block)) => query(block, e),
                        None => grid.nearest(&this.xyz, e.index, k),
                    };
                    write(e.index, &nb, &mut scratch.flips);
                    if grew {
                        scratch.rows.push(e.index);
                    }
                    true
                } else if this.find_newcomers(
                    e,
                    unsafe { slots.read(i, old) },
                    &newcomers,
                    blocks.map(|b| b.0),
                    scratch,
                ) {
                    // SAFETY: as above; the slice read for the bound is gone, and `row` is the
                    // only reference to the row while it lives.
                    let row = unsafe { slots.row_mut(i, old) };
                    merge_in_place(row, &scratch.fresh);
                    let density = density_of(row);
                    unsafe { slots.set_density(i, density) };
                    note_wide(e.index, row, &mut scratch.flips);
                    if grew {
                        scratch.rows.push(e.index);
                    }
                    true
                } else {
                    false
                }
            };
            let update = &update;
            let newcomers = &newcomers;
            let mut rewrites: Vec<Rewrites> = cells
                .par_iter()
                .with_min_len(16)
                .map(|c| {
                    let near = newcomers.block(*c);
                    let block = grid.block(*c);
                    let mut scratch = Scratch::default();
                    // The cell's survivors' rows and flags lie scattered over arrays of up to a
                    // gigabyte: ask for all that will be read or written before the first, so
                    // their cache misses overlap instead of queueing one by one.
                    for e in block.own() {
                        let i = e.index as usize;
                        prefetch(std::slice::from_ref(&is_added[i]));
                        prefetch(std::slice::from_ref(&this.wide[i]));
                        // SAFETY: the cell's rows belong to this task.
                        unsafe { slots.prefetch(i) };
                    }
                    let mut wrote = false;
                    for e in block.own() {
                        wrote |= update(e, Some((&near, &block)), &mut scratch);
                    }
                    Rewrites {
                        flips: scratch.flips,
                        rows: scratch.rows,
                        cells: if wrote && !grew { vec![*c] } else { Vec::new() },
                    }
                })
                .collect();
            rewrites.par_extend(wide.par_chunks(256).map(|chunk| {
                let mut scratch = Scratch::default();
                let mut cells = Vec::new();
                for &i in chunk {
                    let e = Entry { index: i, p: this.xyz[i as usize] };
                    if update(&e, None, &mut scratch) && !grew {
                        cells.push(grid.cell_of(&e.p));
                    }
                }
                Rewrites { flips: scratch.flips, rows: scratch.rows, cells }
            }));
            rewrites
        };
        drop(slots);
        if !requery_all {
            self.mark_changes(added, removed, false);
        }
        self.neighbours = neighbours;
        self.density = density;
        self.k = k;
        // Every row whose K-th changed was written above, against this edge.
        let mut became_wide = Vec::new();
        let mut written_cells = Vec::new();
        let mut written_rows = Vec::new();
        for Rewrites { flips, rows, cells } in rewrites {
            written_cells.extend(cells);
            written_rows.extend(rows);
            for (i, wide) in flips {
                self.wide[i as usize] = wide;
                if wide {
                    became_wide.push(i);
                }
            }
        }
        let flags = &self.wide;
        self.wide_ids.retain(|&i| flags[i as usize]);
        self.wide_ids.extend(became_wide);
        self.wide_edge = edge;
        if requery_all {
            self.update_peaks(&all);
        } else if grew {
            let ids = self.peaks_after_growth(written_rows);
            self.update_peaks(&ids);
        } else {
            self.update_peaks(&self.peaks_to_update(written_cells));
        }
        all
    }

    /// Whether survivor `i` is a peak: its density at least that of each of its K nearest.
    fn is_peak(&self, i: u32) -> bool {
        let (i, kk) = (i as usize, self.params.k);
        let d = self.density[i];
        self.neighbours[i * kk..i * kk + self.k].iter().all(|&(_, j)| d >= self.density[j as usize])
    }

    fn update_peaks(&mut self, ids: &[u32]) {
        let flags: Vec<bool> = ids.par_iter().with_min_len(4096).map(|&i| self.is_peak(i)).collect();
        for (&i, f) in ids.iter().zip(flags) {
            self.peak[i as usize] = f;
        }
    }

    /// The survivors whose peak flag can have changed on a step that removed survivors (so a
    /// density may have fallen), given the cells that hold the rows rewritten this step (a
    /// density changes only when its row is rewritten). A rewritten row's flag can change, and
    /// so can the flag of a survivor that lists a rewritten row. A survivor that is not wide
    /// has its K nearest within its cell and the 26 around it, so that needs one of those
    /// cells to hold a rewritten row; a wide one is always looked at.
    fn peaks_to_update(&self, written: Vec<Cell>) -> Vec<u32> {
        let near = cells_around(written);
        let grid = &self.survivors;
        let mut ids: Vec<u32> = near
            .par_iter()
            .with_min_len(64)
            .flat_map_iter(|c| grid.points_of_cell(c).iter().map(|e| e.index))
            .collect();
        ids.extend_from_slice(&self.wide_ids);
        ids
    }

    /// [`Self::peaks_to_update`] on a step that removed nothing: the rewritten `rows`, and the
    /// standing peaks that list one of them.
    ///
    /// Every rewritten row then merged newcomers in or is new: a merge only brings neighbours
    /// closer, so no density fell (each of the K distances is at most what it was, and the
    /// rounded sum and quotient are monotonic). A survivor whose row stands and that was not a
    /// peak still has a neighbour denser than itself (that neighbour's density did not fall);
    /// a standing peak none of whose K nearest was rewritten compares the same densities as
    /// before. So only the rows and the peaks that list one change, and finding those reads
    /// Λ's rows and a bitmap of the rows, not the cells around them.
    fn peaks_after_growth(&mut self, mut rows: Vec<u32>) -> Vec<u32> {
        debug_assert!(self.rewritten.iter().all(|&w| w == 0), "the bitmap is cleared after each step");
        let bit = |i: u32| (i as usize / 64, 1u64 << (i % 64));
        for &i in &rows {
            let (w, b) = bit(i);
            self.rewritten[w] |= b;
        }
        let (kk, k) = (self.params.k, self.k);
        let (rewritten, neighbours) = (&self.rewritten, &self.neighbours);
        let is_rewritten = |i: u32| {
            let (w, b) = bit(i);
            rewritten[w] & b != 0
        };
        let listing: Vec<u32> = self
            .peak_ids
            .par_iter()
            .with_min_len(4096)
            .copied()
            .filter(|&i| {
                let row = &neighbours[i as usize * kk..i as usize * kk + k];
                !is_rewritten(i) && row.iter().any(|&(_, j)| is_rewritten(j))
            })
            .collect();
        for &i in &rows {
            let (w, _) = bit(i);
            self.rewritten[w] = 0;
        }
        rows.extend(listing);
        rows
    }

    /// The survivors whose K nearest this step's added (`newcomers`, in the survivor grid's
    /// cells) and removed survivors can change:
    /// those in a survivor-grid cell at or next to a cell that holds an added or removed
    /// point, and those whose K-th ball reaches further than one cell edge. Any other
    /// survivor's ball lies within its cell and the 26 around it, where nothing changed, so
    /// skipping it is exact; on a long episode most of B_t is skipped this way instead of
    /// being looked at point by point. Returned as the touched cells that hold survivors
    /// (ascending), and the wide survivors outside them. The cell sets are sorted vectors built in parallel, not hash sets.
    fn candidates(&self, newcomers: &FreshPoints, removed: &[u32]) -> (Vec<Cell>, Vec<u32>) {
        let grid = &self.survivors;
        debug_assert_eq!(newcomers.cell_edge(), grid.cell_edge());
        // The newcomers' cells are the grid's keys already, each once: only the removed
        // points need their cells found.
        let mut changed: Vec<Cell> = newcomers.cells().copied().collect();
        changed.par_extend(removed.par_iter().with_min_len(4096).map(|&i| grid.cell_of(&self.xyz[i as usize])));
        let touched = cells_around(changed);
        let cells: Vec<Cell> =
            touched.par_iter().with_min_len(1024).filter(|c| !grid.points_of_cell(c).is_empty()).copied().collect();
        debug_assert_eq!(self.wide_edge, grid.cell_edge());
        let wide: Vec<u32> = self
            .wide_ids
            .par_iter()
            .with_min_len(1024)
            .copied()
            .filter(|&i| touched.binary_search(&grid.cell_of(&self.xyz[i as usize])).is_err())
            .collect();
        (cells, wide)
    }

    /// The wide survivors ([`is_wide`]) for the grid's current cell edge, by a pass over all
    /// of them: only when the edge has changed since they were last found.
    fn find_wide(&mut self, all: &[u32]) {
        let edge = self.survivors.cell_edge();
        self.wide.iter_mut().for_each(|w| *w = false);
        self.wide_ids = all.par_iter().with_min_len(4096).filter(|&&i| is_wide(self.kth(i), edge)).copied().collect();
        for &i in &self.wide_ids {
            self.wide[i as usize] = true;
        }
        self.wide_edge = edge;
    }

    /// The newcomers that enter survivor `e`'s list `kept` (its K nearest at the last step),
    /// into `scratch.fresh` as ascending [`order_key`]s; false when there are none, so the
    /// list stands (a newcomer that enters the list has d² at most the old K-th, so it lies in
    /// that closed ball). `near`, the newcomers around the survivor's cell, saves the grid
    /// lookups when the ball stays within it.
    fn find_newcomers(
        &self,
        e: &Entry,
        kept: &[(f32, u32)],
        newcomers: &FreshPoints,
        near: Option<&Block>,
        scratch: &mut Scratch,
    ) -> bool {
        let k = self.k;
        if k == 0 {
            return false;
        }
        let p = &e.p;
        let Scratch { fresh, cursors, .. } = scratch;
        let (kth, last) = kept[k - 1];
        let bound = order_key(kth, last);
        let radius = kth_ball_radius(kth);
        let (lo, hi) = newcomers.cells_of_ball(p, radius);
        fresh.clear();
        // The newcomers' cells are sorted by x: only the slab |Δx| ≤ radius can be in the ball.
        let (x_lo, x_hi) = (p[0] as f64 - radius, p[0] as f64 + radius);
        // Each key is written and kept only when it is below the bound, without a branch on
        // it: about one candidate in six enters, in no order the predictor can learn.
        let mut offer = |q: &Entry| {
            let key = order_key(super::d2(p, &q.p), q.index);
            if fresh.len() == fresh.capacity() {
                fresh.reserve(64);
            }
            // SAFETY: the slot at `len` lies within the capacity just ensured; `len` grows by
            // one only over the key just written there.
            unsafe {
                fresh.as_mut_ptr().add(fresh.len()).write(key);
                fresh.set_len(fresh.len() + (key < bound) as usize);
            }
        };
        match near.filter(|n| n.covers(lo, hi)) {
            Some(near) => near.each_in_slab(lo, hi, x_lo, x_hi, cursors, offer),
            None => {
                newcomers.any_in_box(lo, hi, |list| {
                    x_slab(list, x_lo, x_hi).iter().for_each(&mut offer);
                    false
                });
            }
        }
        fresh.sort_unstable();
        !fresh.is_empty()
    }

    /// Rebuilds the survivor grid when its cell edge is off by more than 2× from 2.5× the
    /// typical K-th neighbour distance (the median over a fixed sample of survivors). B_t
    /// densifies as steps re-observe surfaces, so the best edge changes over an episode.
    /// Only speed depends on the edge; on the default 15-step episode 2.5× measured faster
    /// than 1×, 1.5× and 4× (fewer cells to look up against more points to compare).
    fn tune_grid(&mut self, ids: &[u32], k: usize) {
        if k == 0 || ids.is_empty() {
            return;
        }
        let stride = ids.len().div_ceil(64);
        let mut kth: Vec<f64> = ids
            .par_iter()
            .step_by(stride)
            .map(|&i| self.survivors.nearest(&self.xyz, i, k).last().map_or(0.0, |e| (e.0 as f64).sqrt()))
            .collect();
        kth.sort_by(|a, b| a.total_cmp(b));
        let target = (2.5 * kth[kth.len() / 2]).max(1e-4);
        let edge = self.survivors.cell_edge();
        if edge > 2.0 * target || edge < 0.5 * target {
            let mut grid = PointGrid::new(target);
            grid.insert_many(ids, &self.xyz);
            grid.sort_cells();
            self.survivors = grid;
        }
    }

    /// d² of survivor `i`'s k-th neighbour at the last step (0 with no neighbours).
    fn kth(&self, i: u32) -> f32 {
        match self.k {
            0 => 0.0,
            k => self.neighbours[i as usize * self.params.k + k - 1].0,
        }
    }

    /// Sets (or clears) the flags of this step's added and removed survivors.
    fn mark_changes(&mut self, added: &[u32], removed: &[u32], on: bool) {
        for &i in added {
            self.is_added[i as usize] = on;
        }
        for &i in removed {
            self.is_removed[i as usize] = on;
        }
    }

    /// The survivors' ids, ascending, into `out` (its capacity reused). Counted in fixed
    /// pieces first, so each piece writes straight into its part of `out`: a parallel
    /// filter's collect would grow and copy pieces of B_t's size instead.
    fn survivor_ids(&self, out: &mut Vec<u32>) {
        const PIECE: usize = 1 << 16;
        let pieces = self.searched.par_chunks(PIECE);
        let counts: Vec<usize> = pieces.clone().map(|piece| piece.iter().filter(|&&s| s).count()).collect();
        out.clear();
        out.resize(counts.iter().sum(), 0);
        let mut parts = Vec::with_capacity(counts.len());
        let mut rest = out.as_mut_slice();
        for &c in &counts {
            let (part, tail) = rest.split_at_mut(c);
            parts.push(part);
            rest = tail;
        }
        parts.into_par_iter().zip(pieces).enumerate().for_each(|(p, (part, piece))| {
            let ids = piece.iter().enumerate().filter(|(_, &s)| s).map(|(i, _)| (p * PIECE + i) as u32);
            for (slot, i) in part.iter_mut().zip(ids) {
                *slot = i;
            }
        });
    }

    /// Γ ∪ Λ over the current survivors; also lists Λ in `peak_ids` for the next step.
    fn sample(&mut self, ids: &[u32]) -> StqResult {
        self.peak_ids.clear();
        if self.occupied_voxels == 0 {
            // Eq. 4 needs an occupied voxel nearby: there are no survivors, so no Λ to keep.
            debug_assert!(ids.is_empty());
            return StqResult::default();
        }
        let mut dens = std::mem::take(&mut self.survivor_density);
        ids.par_iter().with_min_len(4096).map(|&i| self.density[i as usize]).collect_into_vec(&mut dens);
        let threshold = quantile(&dens, self.params.density_quantile);
        // In pieces of the survivors in parallel, joined in order: a pass over all of B_t's
        // survivors, so not left to one thread.
        const PIECE: usize = 1 << 16;
        let flags = &self.peak;
        let parts: Vec<(StqResult, Vec<u32>)> = ids
            .par_chunks(PIECE)
            .zip(dens.par_chunks(PIECE))
            .map(|(ids, dens)| {
                let (mut part, mut peaks) = (StqResult::default(), Vec::new());
                for (&i, &d) in ids.iter().zip(dens) {
                    let (dense, peak) = (d >= threshold, flags[i as usize]);
                    if peak {
                        peaks.push(i);
                    }
                    if dense || peak {
                        part.keep.push(i as usize);
                        part.density.push(d);
                        part.dense.push(dense);
                        part.peak.push(peak);
                    }
                }
                (part, peaks)
            })
            .collect();
        let kept = parts.iter().map(|p| p.0.keep.len()).sum();
        let mut out = StqResult {
            keep: Vec::with_capacity(kept),
            density: Vec::with_capacity(kept),
            dense: Vec::with_capacity(kept),
            peak: Vec::with_capacity(kept),
            searched: ids.len(),
            threshold,
        };
        for (part, peaks) in parts {
            out.keep.extend(part.keep);
            out.density.extend(part.density);
            out.dense.extend(part.dense);
            out.peak.extend(part.peak);
            self.peak_ids.extend(peaks);
        }
        self.survivor_density = dens;
        out
    }
}

/// Merges the ascending keys `fresh` into the ascending list `row` in place, keeping its
/// length: `row` ends as the first `row.len()` of the union by (d², index). Backwards, from
/// the largest of both, so each entry moves at most once and entries below the smallest
/// fresh key are not touched; the first `fresh.len()` taken (the union's largest) are
/// dropped. No key of `fresh` is in `row` (a newcomer was in no list).
fn merge_in_place(row: &mut [(f32, u32)], fresh: &[u64]) {
    let k = row.len();
    // Positions in the union, in `row` and in `fresh`, each one past the next to take.
    let (mut o, mut a, mut b) = (k + fresh.len(), k, fresh.len());
    while b > 0 {
        let take_new = a == 0 || fresh[b - 1] > order_key(row[a - 1].0, row[a - 1].1);
        o -= 1;
        let entry = if take_new { from_order_key(fresh[b - 1]) } else { row[a - 1] };
        // o == a + b before the step, so o ≥ a here (b ≥ 1): the entry written lands at or
        // past `a`, never on row[..a], which is still to be read.
        if o < k {
            row[o] = entry;
        }
        b -= take_new as usize;
        a -= !take_new as usize;
    }
}

/// Whether a survivor whose k-th neighbour is `kth` (d²) away can have neighbours beyond the
/// 27 cells around its own, of edge `edge`: such a survivor is looked at wherever the step's
/// changes lie. The margin keeps the ball's cell range within the 27 whatever the rounding
/// of the divisions in `cells_of_ball`.
fn is_wide(kth: f32, edge: f64) -> bool {
    kth_ball_radius(kth) >= edge * (1.0 - 1e-6)
}

/// A radius whose closed ball holds every point with `d2` at most `kth` (the f32 rounding of
/// `d2` is far below the margin).
fn kth_ball_radius(kth: f32) -> f64 {
    (kth as f64).sqrt() * (1.0 + 1e-6) + 1e-9
}

#[cfg(test)]
mod tests {
    use rand::seq::SliceRandom;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The survivor ids written piece by piece into a reused buffer equal a plain filter,
    /// across several pieces and a partial last one, whatever the buffer held before.
    #[test]
    fn survivor_ids_match_a_filter_across_pieces() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut stq = IncrementalStq::new(&StqParams::default());
        let mut out: Vec<u32> = (0..1000).rev().collect();
        for n in [0, 1, 65_536, 3 * 65_536 + 17] {
            stq.searched = (0..n).map(|i| i % 65_536 == 65_535 || rng.random_bool(0.3)).collect();
            stq.survivor_ids(&mut out);
            let want: Vec<u32> = (0..n).filter(|&i| stq.searched[i]).map(|i| i as u32).collect();
            assert_eq!(out, want, "{n} points");
        }
    }

    /// The in-place merge keeps what merging both lists and cutting to the list's length does:
    /// fresh keys below, among and above the list's, more fresh keys than the list holds, ties
    /// on d² broken by index, empty lists of either kind.
    #[test]
    fn merge_in_place_matches_a_sorted_union() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for _ in 0..3000 {
            let k = rng.random_range(0..20);
            let f = rng.random_range(0..30);
            // Few distinct d², so ties are common; distinct indices across both lists.
            let mut ids: Vec<u32> = (0..(k + f) as u32).collect();
            ids.shuffle(&mut rng);
            let d2 = |rng: &mut ChaCha8Rng| rng.random_range(0..8) as f32 * 0.25;
            let mut row: Vec<(f32, u32)> = ids[..k].iter().map(|&i| (d2(&mut rng), i)).collect();
            row.sort_by_key(|e| order_key(e.0, e.1));
            let mut fresh: Vec<u64> = ids[k..].iter().map(|&i| order_key(d2(&mut rng), i)).collect();
            fresh.sort_unstable();
            let mut want: Vec<u64> = row.iter().map(|e| order_key(e.0, e.1)).chain(fresh.iter().copied()).collect();
            want.sort_unstable();
            want.truncate(k);
            merge_in_place(&mut row, &fresh);
            let got: Vec<u64> = row.iter().map(|e| order_key(e.0, e.1)).collect();
            assert_eq!(got, want, "k {k}, {f} fresh");
        }
    }

    /// The step's change marks are cleared again after it: a stale mark would not change
    /// results (a marked survivor is re-queried, which is exact) but would cost a re-query.
    #[test]
    fn change_marks_are_cleared_after_each_step() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let params = StqParams { radius: 1.0, occupancy_min_points: 2, k: 4, ..StqParams::default() };
        let mut stq = IncrementalStq::new(&params);
        for t in 0..6 {
            let centre = [0.4 * t as f64, 0.0, 0.0];
            let new: Vec<[f32; 3]> = (0..400)
                .map(|_| {
                    [
                        centre[0] as f32 + rng.random_range(-1.0..1.0),
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                    ]
                })
                .collect();
            stq.step(&new, centre);
            assert!(stq.is_added.iter().chain(&stq.is_removed).all(|&m| !m), "step {t}: marks left set");
        }
    }
}

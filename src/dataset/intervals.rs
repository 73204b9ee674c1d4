//! Datasets stored as step intervals (`primitives`, `gaussians`): an episode's per-step
//! sets (P′_t, its Gaussians) hold mostly the same rows from one step to the next, so each
//! row is stored once for the run of consecutive steps over which it is present with
//! unchanged values: `episode_id, first_step, last_step, point, <values>`, sorted by
//! (episode_id, point, first_step) so a row's unchanged columns sit together and compress. The set at step t is the rows with
//! first_step ≤ t ≤ last_step; `point` (the row's index in the episode's B_t, in
//! `point_cloud` order) orders it. Storage grows with what changes, not with Σ_t |P′_t|.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Result};
use arrow::array::{Array, ArrayRef, RecordBatch, StringArray, UInt32Array};
use arrow::row::{RowConverter, SortField};

use super::{column, open_part, spec, PartWriter};

/// The columns in front of the values.
const KEYS: [&str; 4] = ["episode_id", "first_step", "last_step", "point"];

/// A row present since `first` with unchanged values; `at` = (batch, row) in `opened`.
struct Open {
    point: u32,
    first: u32,
    row: Vec<u8>,
    at: (usize, usize),
}

struct Closed {
    first: u32,
    last: u32,
    point: u32,
    at: (usize, usize),
}

/// Turns per-step sets into interval rows. Rows are written per episode, when the next
/// episode starts or at [`IntervalWriter::finish`].
pub struct IntervalWriter {
    converter: RowConverter,
    episode: Option<String>,
    prev_step: Option<u32>,
    /// Sorted by point.
    open: Vec<Open>,
    /// The value rows that opened an interval, one batch (columns) per step that opened any.
    opened: Vec<Vec<ArrayRef>>,
    closed: Vec<Closed>,
}

impl IntervalWriter {
    /// For a `writer` whose schema starts with the interval keys.
    pub fn new(writer: &PartWriter) -> Result<Self> {
        let schema = writer.schema();
        let names: Vec<&str> = schema.fields().iter().take(KEYS.len()).map(|f| f.name().as_str()).collect();
        if names != KEYS {
            bail!("an interval dataset's schema starts with {}, not {}", KEYS.join(", "), names.join(", "));
        }
        let fields = schema.fields().iter().skip(KEYS.len()).map(|f| SortField::new(f.data_type().clone())).collect();
        Ok(IntervalWriter {
            converter: RowConverter::new(fields)?,
            episode: None,
            prev_step: None,
            open: Vec::new(),
            opened: Vec::new(),
            closed: Vec::new(),
        })
    }

    /// The set of step `step` of `episode`: `points` ascending, `values` the value columns
    /// (schema order after the keys), one row per point. Steps of an episode come in
    /// increasing order, episodes one after another.
    pub fn step(
        &mut self,
        writer: &mut PartWriter,
        episode: &str,
        step: u32,
        points: &[u32],
        values: &[ArrayRef],
    ) -> Result<()> {
        if self.episode.as_deref() != Some(episode) {
            self.flush_episode(writer)?;
            self.episode = Some(episode.to_string());
        } else if self.prev_step.is_some_and(|p| step <= p) {
            bail!("episode {episode}: step {step} comes after step {}", self.prev_step.unwrap_or(0));
        }
        if points.windows(2).any(|w| w[0] >= w[1]) {
            bail!("episode {episode} step {step}: points are not strictly ascending");
        }
        if values.iter().any(|v| v.len() != points.len()) {
            bail!("episode {episode} step {step}: {} points but value columns of other lengths", points.len());
        }
        let contiguous = self.prev_step.is_some_and(|p| p + 1 == step);
        let rows = self.converter.convert_columns(values)?;
        let mut open = Vec::with_capacity(points.len());
        let mut fresh: Vec<u32> = Vec::new();
        let mut old = std::mem::take(&mut self.open).into_iter().peekable();
        for (i, &point) in points.iter().enumerate() {
            while let Some(o) = old.next_if(|o| o.point < point) {
                self.close(o);
            }
            let row = rows.row(i);
            match old.next_if(|o| o.point == point) {
                Some(o) if contiguous && o.row == row.as_ref() => open.push(o),
                prev => {
                    if let Some(o) = prev {
                        self.close(o);
                    }
                    let at = (self.opened.len(), fresh.len());
                    fresh.push(i as u32);
                    open.push(Open { point, first: step, row: row.as_ref().to_vec(), at });
                }
            }
        }
        for o in old {
            self.close(o);
        }
        if !fresh.is_empty() {
            let idx = UInt32Array::from(fresh);
            self.opened.push(values.iter().map(|v| arrow::compute::take(v, &idx, None)).collect::<Result<_, _>>()?);
        }
        self.open = open;
        self.prev_step = Some(step);
        Ok(())
    }

    /// Writes the last episode's rows.
    pub fn finish(&mut self, writer: &mut PartWriter) -> Result<()> {
        self.flush_episode(writer)
    }

    fn close(&mut self, o: Open) {
        let last = self.prev_step.expect("an open row has a previous step");
        self.closed.push(Closed { first: o.first, last, point: o.point, at: o.at });
    }

    fn flush_episode(&mut self, writer: &mut PartWriter) -> Result<()> {
        for o in std::mem::take(&mut self.open) {
            self.close(o);
        }
        let Some(episode) = self.episode.take() else { return Ok(()) };
        let mut closed = std::mem::take(&mut self.closed);
        closed.sort_unstable_by_key(|c| (c.point, c.first));
        let opened = std::mem::take(&mut self.opened);
        let value_columns = writer.schema().fields().len() - KEYS.len();
        for chunk in closed.chunks(1 << 16) {
            let n = chunk.len();
            let mut columns: Vec<ArrayRef> = vec![
                Arc::new(StringArray::from(vec![episode.as_str(); n])),
                Arc::new(UInt32Array::from_iter_values(chunk.iter().map(|c| c.first))),
                Arc::new(UInt32Array::from_iter_values(chunk.iter().map(|c| c.last))),
                Arc::new(UInt32Array::from_iter_values(chunk.iter().map(|c| c.point))),
            ];
            let at: Vec<(usize, usize)> = chunk.iter().map(|c| c.at).collect();
            for k in 0..value_columns {
                let sources: Vec<&dyn Array> = opened.iter().map(|b| b[k].as_ref()).collect();
                columns.push(arrow::compute::interleave(&sources, &at)?);
            }
            writer.write(&RecordBatch::try_new(writer.schema(), columns)?)?;
        }
        self.prev_step = None;
        Ok(())
    }
}

/// Calls `f(episode_id, step, rows)` for every step of every episode of an interval part
/// that has rows: `rows` are the episode's rows with first_step ≤ step ≤ last_step,
/// ordered by `point` (all columns, keys included).
pub fn for_each_step(
    path: &Path,
    dataset_name: &str,
    mut f: impl FnMut(&str, u32, &RecordBatch) -> Result<()>,
) -> Result<()> {
    let reader = open_part(path, spec(dataset_name)?, 1 << 16)?;
    let mut episode: Vec<RecordBatch> = Vec::new();
    let mut current: Option<(String, usize)> = None;
    let mut row = 0usize;
    let mut last_id: Option<String> = None;
    for batch in reader {
        let batch = batch?;
        let ids = column::<StringArray>(&batch, "episode_id", path)?.clone();
        let mut start = 0;
        for i in 0..batch.num_rows() {
            let id = ids.value(i);
            if last_id.as_deref().is_some_and(|pid| id < pid) {
                bail!("{}: row {}: rows are not sorted by episode_id", path.display(), row + i);
            }
            if last_id.as_deref() != Some(id) {
                if i > start {
                    episode.push(batch.slice(start, i - start));
                }
                if let Some((pid, first_row)) = current.take() {
                    replay_episode(path, &pid, first_row, &std::mem::take(&mut episode), &mut f)?;
                }
                current = Some((id.to_string(), row + i));
                start = i;
                last_id = Some(id.to_string());
            }
        }
        if batch.num_rows() > start {
            episode.push(batch.slice(start, batch.num_rows() - start));
        }
        row += batch.num_rows();
    }
    if let Some((pid, first_row)) = current {
        replay_episode(path, &pid, first_row, &episode, &mut f)?;
    }
    Ok(())
}

/// Sweeps one episode's rows step by step, in first_step order.
fn replay_episode(
    path: &Path,
    id: &str,
    first_row: usize,
    batches: &[RecordBatch],
    f: &mut impl FnMut(&str, u32, &RecordBatch) -> Result<()>,
) -> Result<()> {
    if batches.is_empty() {
        return Ok(());
    }
    let all = arrow::compute::concat_batches(&batches[0].schema(), batches)?;
    let first = column::<UInt32Array>(&all, "first_step", path)?;
    let last = column::<UInt32Array>(&all, "last_step", path)?;
    let point = column::<UInt32Array>(&all, "point", path)?;
    let n = all.num_rows();
    for r in 0..n {
        if first.value(r) > last.value(r) {
            bail!(
                "{}: row {}: first_step {} is after last_step {}",
                path.display(),
                first_row + r,
                first.value(r),
                last.value(r)
            );
        }
    }
    let end = (0..n).map(|r| last.value(r)).max().unwrap_or(0);
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.sort_by_key(|&r| first.value(r as usize));
    let mut active: Vec<u32> = Vec::new();
    let mut next = 0usize;
    let mut t = first.value(order[0] as usize);
    loop {
        active.retain(|&r| last.value(r as usize) >= t);
        while next < n && first.value(order[next] as usize) == t {
            active.push(order[next]);
            next += 1;
        }
        if !active.is_empty() {
            active.sort_unstable_by_key(|&r| point.value(r as usize));
            if let Some(w) = active.windows(2).find(|w| point.value(w[0] as usize) == point.value(w[1] as usize)) {
                bail!(
                    "{}: rows {} and {}: point {} is twice in episode {id} at step {t}",
                    path.display(),
                    first_row + w[0] as usize,
                    first_row + w[1] as usize,
                    point.value(w[0] as usize)
                );
            }
            let rows = arrow::compute::take_record_batch(&all, &UInt32Array::from(active.clone()))?;
            f(id, t, &rows)?;
        }
        if t >= end {
            break;
        }
        // The next step with rows: the next first_step, or t + 1 while rows are active.
        t = if active.is_empty() { first.value(order[next] as usize) } else { t + 1 };
    }
    Ok(())
}

//! Replay memories.
//!
//! [`ReplayMemory`] stores transitions column-wise in preallocated f32
//! vectors (a ring of fixed capacity) and gathers sampled rows into a
//! [`Batch`] of tensors in Rust, with no per-row allocation (or into a
//! [`DynamicsBatch`], the four fields a dynamics model trains on). Sampling is
//! without replacement, from a caller-owned seeded RNG. A memory saves to and
//! loads from a safetensors side file, so a resumed run sees exactly the
//! transitions of the run it continues.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::checkpoint::{self, CheckpointMeta};
use crate::error::{NlbacError, Result};
use crate::rng::SeedRng;

/// Widths of the vector fields of a transition.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TransitionDims {
    /// Observation width.
    pub obs: usize,
    /// Action width.
    pub act: usize,
    /// Lyapunov-net input width.
    pub lyapunov: usize,
}

/// One stored transition (f32, as the networks see it).
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    /// Observation before the step `(obs)`.
    pub obs: Vec<f32>,
    /// Action applied `(act)`.
    pub action: Vec<f32>,
    /// Reward of the step.
    pub reward: f32,
    /// Lyapunov stage cost of the step (the env's `Step::lyapunov_cost`).
    pub lyapunov_cost: f32,
    /// The task's barrier signal of the step (the env's
    /// `Step::barrier_signal`: 0, or negative when a hazard was hit), what a
    /// learned barrier ([`crate::constraint::LearnedBarrier`]) trains on.
    pub barrier_signal: f32,
    /// Lyapunov-net input before the step `(lyapunov)`.
    pub lyapunov_input: Vec<f32>,
    /// Lyapunov-net input after the step `(lyapunov)`.
    pub next_lyapunov_input: Vec<f32>,
    /// Observation after the step `(obs)`.
    pub next_obs: Vec<f32>,
    /// Bootstrap mask (1 unless the next state is terminal).
    pub mask: f32,
    /// Time at the start of the step, seconds.
    pub t: f32,
    /// Time at the end of the step, seconds.
    pub next_t: f32,
}

impl Transition {
    /// The transition of environment step `k` (0-based within its episode):
    /// `obs` before the step, the f32 `action` applied, the env's `step`, and
    /// the bootstrap `mask` (the task's convention, e.g.
    /// [`crate::task::MaskConvention::mask`]); times are `k dt` and
    /// `(k + 1) dt` seconds.
    pub fn from_step(obs: &[f64], action: &[f32], step: &crate::env::Step, k: f64, dt: f64, mask: f32) -> Self {
        let f32v = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        Self {
            obs: f32v(obs),
            action: action.to_vec(),
            reward: step.reward as f32,
            lyapunov_cost: step.lyapunov_cost as f32,
            barrier_signal: step.barrier_signal as f32,
            lyapunov_input: f32v(&step.lyapunov_input_before),
            next_lyapunov_input: f32v(&step.lyapunov_input_after),
            next_obs: f32v(&step.obs),
            mask,
            t: (k * dt) as f32,
            next_t: ((k + 1.0) * dt) as f32,
        }
    }
}

/// A sampled batch; every tensor has `B` rows, scalars are `(B, 1)`.
#[derive(Clone, Debug)]
pub struct Batch {
    /// `(B, obs)`
    pub obs: Tensor,
    /// `(B, act)`
    pub action: Tensor,
    /// `(B, 1)`
    pub reward: Tensor,
    /// `(B, 1)`
    pub lyapunov_cost: Tensor,
    /// `(B, 1)`, see [`Transition::barrier_signal`]
    pub barrier_signal: Tensor,
    /// `(B, lyapunov)`
    pub lyapunov_input: Tensor,
    /// `(B, lyapunov)`
    pub next_lyapunov_input: Tensor,
    /// `(B, obs)`
    pub next_obs: Tensor,
    /// `(B, 1)`
    pub mask: Tensor,
    /// `(B, 1)` seconds
    pub t: Tensor,
    /// `(B, 1)` seconds
    pub next_t: Tensor,
}

/// The fields a dynamics model trains on: `next_obs` from `(obs, action, t)`.
/// Every tensor has `B` rows, as in [`Batch`].
#[derive(Clone, Debug)]
pub struct DynamicsBatch {
    /// `(B, obs)`
    pub obs: Tensor,
    /// `(B, act)`
    pub action: Tensor,
    /// `(B, 1)` seconds
    pub t: Tensor,
    /// `(B, obs)`
    pub next_obs: Tensor,
}

impl Batch {
    /// The fields of [`DynamicsBatch`] (the same tensors, shared).
    pub fn dynamics(&self) -> DynamicsBatch {
        DynamicsBatch { obs: self.obs.clone(), action: self.action.clone(), t: self.t.clone(), next_obs: self.next_obs.clone() }
    }
}

/// `idx`'s rows of a column of width `W`, copied row by row (a fixed-size
/// copy per row, where `extend_from_slice` of a run-time width calls memcpy).
fn rows_of<const W: usize>(col: &[f32], idx: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(idx.len() * W);
    for &i in idx {
        out.extend_from_slice(&col[i * W..][..W]);
    }
    out
}

/// Column numbers of the fields, in the order of [`FIELDS`].
const OBS: usize = 0;
const ACTION: usize = 1;
const REWARD: usize = 2;
const LYAPUNOV_COST: usize = 3;
const LYAPUNOV_INPUT: usize = 4;
const NEXT_LYAPUNOV_INPUT: usize = 5;
const NEXT_OBS: usize = 6;
const MASK: usize = 7;
const T: usize = 8;
const NEXT_T: usize = 9;
const BARRIER_SIGNAL: usize = 10;

const FIELDS: [&str; 11] =
    ["obs", "action", "reward", "lyapunov_cost", "lyapunov_input", "next_lyapunov_input", "next_obs", "mask", "t", "next_t", "barrier_signal"];

/// Fields a side file may lack: it was written before the field existed
/// (`barrier_signal`: by hand-written-constraint runs, which never read it),
/// and loads with the field all zero.
const ADDED_FIELDS: [usize; 1] = [BARRIER_SIGNAL];

/// A fixed-capacity ring of transitions.
pub struct ReplayMemory {
    dims: TransitionDims,
    capacity: usize,
    columns: Vec<Vec<f32>>,
    len: usize,
    position: usize,
}

impl ReplayMemory {
    /// An empty memory; storage grows on demand up to `capacity` rows.
    pub fn new(dims: TransitionDims, capacity: usize) -> Self {
        Self { dims, capacity, columns: vec![Vec::new(); FIELDS.len()], len: 0, position: 0 }
    }

    fn widths(&self) -> [usize; 11] {
        let d = self.dims;
        [d.obs, d.act, 1, 1, d.lyapunov, d.lyapunov, d.obs, 1, 1, 1, 1]
    }

    /// Number of stored transitions.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the memory is empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Store a transition, overwriting the oldest once full.
    pub fn push(&mut self, tr: &Transition) -> Result<()> {
        if self.capacity == 0 {
            return Err(NlbacError::InvalidArgument("replay memory has capacity 0".into()));
        }
        let rows: [&[f32]; 11] = [
            &tr.obs,
            &tr.action,
            std::slice::from_ref(&tr.reward),
            std::slice::from_ref(&tr.lyapunov_cost),
            &tr.lyapunov_input,
            &tr.next_lyapunov_input,
            &tr.next_obs,
            std::slice::from_ref(&tr.mask),
            std::slice::from_ref(&tr.t),
            std::slice::from_ref(&tr.next_t),
            std::slice::from_ref(&tr.barrier_signal),
        ];
        for ((name, row), w) in FIELDS.iter().zip(rows.iter()).zip(self.widths()) {
            if row.len() != w {
                return Err(NlbacError::shape(format!("transition.{name}"), w, row.len()));
            }
            if row.iter().any(|v| !v.is_finite()) {
                return Err(NlbacError::NonFinite(format!("transition.{name} = {row:?}")));
            }
        }
        let widths = self.widths();
        for (k, row) in rows.iter().enumerate() {
            let col = &mut self.columns[k];
            if self.len < self.capacity {
                col.extend_from_slice(row);
            } else {
                let w = widths[k];
                col[self.position * w..(self.position + 1) * w].copy_from_slice(row);
            }
        }
        self.len = (self.len + 1).min(self.capacity);
        self.position = (self.position + 1) % self.capacity.max(1);
        Ok(())
    }

    /// `k` distinct row indices, uniformly without replacement.
    pub fn sample_indices(&self, rng: &mut SeedRng, k: usize) -> Result<Vec<usize>> {
        if k > self.len {
            return Err(NlbacError::InvalidArgument(format!("cannot sample {k} transitions from a memory of {}", self.len)));
        }
        Ok(rand::seq::index::sample(rng, self.len, k).into_vec())
    }

    /// Gather the rows `idx` into a batch of f32 tensors.
    pub fn gather(&self, idx: &[usize]) -> Result<Batch> {
        self.check_rows(idx)?;
        let column = |field: usize| self.gather_column(field, idx);
        Ok(Batch {
            obs: column(OBS)?,
            action: column(ACTION)?,
            reward: column(REWARD)?,
            lyapunov_cost: column(LYAPUNOV_COST)?,
            barrier_signal: column(BARRIER_SIGNAL)?,
            lyapunov_input: column(LYAPUNOV_INPUT)?,
            next_lyapunov_input: column(NEXT_LYAPUNOV_INPUT)?,
            next_obs: column(NEXT_OBS)?,
            mask: column(MASK)?,
            t: column(T)?,
            next_t: column(NEXT_T)?,
        })
    }

    /// Gather the rows `idx` of the four fields a dynamics model trains on
    /// (the same tensors as those of [`ReplayMemory::gather`]; the NODE's
    /// 32768-row batches need no more than these).
    pub fn gather_dynamics(&self, idx: &[usize]) -> Result<DynamicsBatch> {
        self.check_rows(idx)?;
        Ok(DynamicsBatch {
            obs: self.gather_column(OBS, idx)?,
            action: self.gather_column(ACTION, idx)?,
            t: self.gather_column(T, idx)?,
            next_obs: self.gather_column(NEXT_OBS, idx)?,
        })
    }

    /// Whether row `i + 1` continues row `i` in one episode: it was stored
    /// right after it (not across the ring's write position) and starts
    /// where row `i` ended (`obs == next_obs` and `t == next_t`, exactly).
    fn continues(&self, i: usize) -> bool {
        let j = i + 1;
        if j >= self.len || (self.len == self.capacity && j == self.position) {
            return false;
        }
        let w = self.dims.obs;
        self.columns[NEXT_OBS][i * w..(i + 1) * w] == self.columns[OBS][j * w..(j + 1) * w] && self.columns[NEXT_T][i] == self.columns[T][j]
    }

    /// The rows that start a window of `h` consecutive steps of one episode
    /// (see [`ReplayMemory::gather_windows`]), in row order.
    pub fn window_starts(&self, h: usize) -> Vec<usize> {
        if h == 0 || self.len < h {
            return Vec::new();
        }
        let cont: Vec<bool> = (0..self.len).map(|i| self.continues(i)).collect();
        let mut run = 0usize; // consecutive continuations ending at row i
        let mut starts = Vec::new();
        for i in (0..self.len).rev() {
            run = if cont[i] { run + 1 } else { 0 };
            if run + 1 >= h {
                starts.push(i);
            }
        }
        starts.reverse();
        starts
    }

    /// The windows of `h` steps starting at the rows `first` (from
    /// [`ReplayMemory::window_starts`]): `h` dynamics batches, batch `j`
    /// holding row `first[b] + j` in row `b`.
    pub fn gather_windows(&self, first: &[usize], h: usize) -> Result<Vec<DynamicsBatch>> {
        if let Some(&bad) = first.iter().find(|&&i| (0..h.saturating_sub(1)).any(|j| !self.continues(i + j))) {
            return Err(NlbacError::InvalidArgument(format!("row {bad} does not start {h} consecutive steps of one episode")));
        }
        (0..h).map(|j| self.gather_dynamics(&first.iter().map(|&i| i + j).collect::<Vec<_>>())).collect()
    }

    fn check_rows(&self, idx: &[usize]) -> Result<()> {
        match idx.iter().find(|&&i| i >= self.len) {
            Some(i) => Err(NlbacError::InvalidArgument(format!("row {i} is beyond the memory length {}", self.len))),
            None => Ok(()),
        }
    }

    /// Rows `idx` (checked by [`ReplayMemory::check_rows`]) of one field as a
    /// `(B, width)` tensor.
    fn gather_column(&self, field: usize, idx: &[usize]) -> Result<Tensor> {
        let (col, w) = (&self.columns[field], self.widths()[field]);
        let rows = match w {
            1 => idx.iter().map(|&i| col[i]).collect(),
            2 => rows_of::<2>(col, idx),
            3 => rows_of::<3>(col, idx),
            4 => rows_of::<4>(col, idx),
            5 => rows_of::<5>(col, idx),
            6 => rows_of::<6>(col, idx),
            _ => {
                let mut out = Vec::with_capacity(idx.len() * w);
                for &i in idx {
                    out.extend_from_slice(&col[i * w..(i + 1) * w]);
                }
                out
            }
        };
        Ok(Tensor::from_vec(rows, (idx.len(), w), &crate::device::current())?)
    }

    /// Write the memory to a safetensors side file (atomically).
    pub fn save(&self, path: &Path, meta: &CheckpointMeta) -> Result<()> {
        let dev = Device::Cpu;
        let mut tensors = Vec::new();
        for ((name, col), w) in FIELDS.iter().zip(&self.columns).zip(self.widths()) {
            let rows = col.len() / w.max(1);
            tensors.push((format!("memory.{name}"), Tensor::from_vec(col.clone(), (rows, w), &dev)?));
        }
        let mut meta = meta.clone();
        meta.state = serde_json::json!({ "len": self.len, "position": self.position, "capacity": self.capacity });
        checkpoint::save(path, &meta, &tensors)
    }

    /// Read a memory written by [`ReplayMemory::save`]; the widths must match.
    pub fn load(path: &Path, dims: TransitionDims, capacity: usize) -> Result<Self> {
        let ck = checkpoint::load(path)?;
        let state = &ck.meta.state;
        let get = |k: &str| {
            state
                .get(k)
                .and_then(|v| v.as_u64())
                .map(|v| v as usize)
                .ok_or_else(|| NlbacError::checkpoint(path, format!("memory side file lacks `{k}` in its state")))
        };
        let (len, position, saved_capacity) = (get("len")?, get("position")?, get("capacity")?);
        if saved_capacity != capacity || len > capacity || position >= capacity.max(1) {
            return Err(NlbacError::checkpoint(
                path,
                format!("memory saved with capacity {saved_capacity} (len {len}, position {position}); this run uses capacity {capacity}"),
            ));
        }
        let mut mem = Self::new(dims, capacity);
        let groups: BTreeMap<String, Tensor> = ck.group("memory");
        for (k, (name, w)) in FIELDS.iter().zip(mem.widths()).enumerate() {
            let Some(t) = groups.get(*name) else {
                if ADDED_FIELDS.contains(&k) {
                    mem.columns[k] = vec![0.0; len * w];
                    continue;
                }
                return Err(NlbacError::checkpoint(path, format!("memory side file lacks `memory.{name}`")));
            };
            if t.dims() != [len, w] {
                return Err(NlbacError::checkpoint(path, format!("memory.{name} has shape {:?}, expected ({len}, {w})", t.dims())));
            }
            mem.columns[k] = t.flatten_all()?.to_vec1::<f32>()?;
        }
        mem.len = len;
        mem.position = position;
        Ok(mem)
    }
}

//! The model side of MBPPO-Lagrangian: the pool of real transitions the
//! ensemble is fit on, and imagined rollouts in the fitted ensemble.
//!
//! Model data: input `[s (state_dim, unscaled SI), a (act_dim, clipped), time
//! feature]` ([`TimeInput`]), target `s' - s` (unscaled), both f32.
//!
//! An imagined rollout starts at a fresh `env.reset()` state (t = 0) and runs
//! `horizon` steps; all rollouts of a batch advance together. Per step: the
//! policy samples `a` (raw, kept for the log-likelihood), the model gets `a`
//! clipped to the action box, the ensemble samples `s' = s + delta` (a random
//! elite per row, or a fixed member per row for validation), and reward and
//! cost come in closed form from `(s, a, s')`
//! ([`crate::env::TransitionSignals`], measured on `s'` like the real env).
//! Time advances by repeated addition of `dt`, as in the env. A path ends at
//! the horizon with a bootstrap on `V(s_H)`, `V_c(s_H)`, or earlier, without
//! one, at a terminal state of the task ([`crate::env::Signals::terminated`]:
//! the goal of Unicycle and PVTOL). With a model domain ([`StateBox`]), a
//! path is also **cut** before its first predicted state outside the box:
//! that step is not stored, and the path ends bootstrapped on the values of
//! its last state inside (the model is only trusted near the data it was fit
//! on; a cut rollout is not a complete episode, see [`Imagined::cut`]).
//! An ended row keeps drawing its noise with
//! the others, so a batch's random draws do not depend on where its paths
//! end; the batch stops once every path has ended.
//!
//! Randomness, in order per rollout batch: one reset draw per rollout, then
//! per step the policy noise `(N, act_dim)`, then per row the elite (random
//! elites only) and the model noise `(state_dim)`.

use candle_core::{Device, Tensor};

use super::config::TimeInput;
use crate::algo::on_policy::buffer::RolloutBuffer;
use crate::algo::on_policy::run::{clip_action, RealTransition};
use crate::algo::on_policy::CostSignal;
use crate::checkpoint::Checkpoint;
use crate::env::{Env, TransitionSignals};
use crate::error::{NlbacError, Result};
use crate::model::{Ensemble, Members};
use crate::nn::gaussian::DiagGaussianPolicy;
use crate::nn::normalize::ObsNormalizer;
use crate::rng::{standard_normal_f32, SeedRng};

/// Every real transition so far (the original's `env_pool`; no capacity
/// limit is reached in a 60 000-step run). States f64, row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EnvPool {
    state_dim: usize,
    act_dim: usize,
    state: Vec<f64>,
    action: Vec<f64>,
    time: Vec<f64>,
    next_state: Vec<f64>,
}

impl EnvPool {
    /// An empty pool.
    pub fn new(state_dim: usize, act_dim: usize) -> Self {
        Self { state_dim, act_dim, ..Self::default() }
    }

    /// Transitions stored.
    pub fn len(&self) -> usize {
        self.time.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.time.is_empty()
    }

    /// Store one real transition.
    pub fn push(&mut self, t: &RealTransition) -> Result<()> {
        if t.state.len() != self.state_dim || t.step.state.len() != self.state_dim {
            return Err(NlbacError::shape("env pool state", self.state_dim, format!("{} -> {}", t.state.len(), t.step.state.len())));
        }
        if t.action.len() != self.act_dim {
            return Err(NlbacError::shape("env pool action", self.act_dim, t.action.len()));
        }
        self.state.extend_from_slice(t.state);
        self.action.extend_from_slice(t.action);
        self.time.push(t.time);
        self.next_state.extend_from_slice(&t.step.state);
        Ok(())
    }

    /// The model's training data `(inputs (N, in), targets (N, state_dim))`,
    /// row-major f32 (see the module docs).
    pub fn model_data(&self, time: TimeInput) -> (Vec<f32>, Vec<f32>) {
        let (sd, ad) = (self.state_dim, self.act_dim);
        let mut x = Vec::with_capacity(self.len() * (sd + ad + time.width()));
        let mut y = Vec::with_capacity(self.len() * sd);
        for i in 0..self.len() {
            let s = &self.state[i * sd..(i + 1) * sd];
            model_input(s, &self.action[i * ad..(i + 1) * ad], self.time[i], time, &mut x);
            y.extend(s.iter().zip(&self.next_state[i * sd..(i + 1) * sd]).map(|(a, b)| (b - a) as f32));
        }
        (x, y)
    }

    /// The box spanned by every stored state and next state, widened on each
    /// side by `margin` times the dimension's range (state units). `None`
    /// for an empty pool.
    pub fn state_box(&self, margin: f64) -> Option<StateBox> {
        if self.is_empty() {
            return None;
        }
        let sd = self.state_dim;
        let mut low = vec![f64::INFINITY; sd];
        let mut high = vec![f64::NEG_INFINITY; sd];
        for row in self.state.chunks_exact(sd).chain(self.next_state.chunks_exact(sd)) {
            for (j, &v) in row.iter().enumerate() {
                low[j] = low[j].min(v);
                high[j] = high[j].max(v);
            }
        }
        for (l, h) in low.iter_mut().zip(high.iter_mut()) {
            let pad = margin * (*h - *l);
            *l -= pad;
            *h += pad;
        }
        Some(StateBox { low, high })
    }

    /// Checkpoint tensors under `prefix.` (`state`, `next_state` `(N,
    /// state_dim)`, `action` `(N, act_dim)`, `time` `(N)`, all f64); empty
    /// when the pool is.
    pub fn export(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        if self.is_empty() {
            return Ok(Vec::new());
        }
        let (n, dev) = (self.len(), Device::Cpu);
        Ok(vec![
            (format!("{prefix}.state"), Tensor::from_vec(self.state.clone(), (n, self.state_dim), &dev)?),
            (format!("{prefix}.action"), Tensor::from_vec(self.action.clone(), (n, self.act_dim), &dev)?),
            (format!("{prefix}.time"), Tensor::from_vec(self.time.clone(), n, &dev)?),
            (format!("{prefix}.next_state"), Tensor::from_vec(self.next_state.clone(), (n, self.state_dim), &dev)?),
        ])
    }

    /// Restore `rows` transitions written by [`EnvPool::export`].
    pub fn import(&mut self, ck: &Checkpoint, prefix: &str, rows: usize) -> Result<()> {
        *self = Self::new(self.state_dim, self.act_dim);
        if rows == 0 {
            return Ok(());
        }
        let get = |name: &str, shape: &[usize]| -> Result<Vec<f64>> {
            let v = ck.tensor(&format!("{prefix}.{name}"), shape)?.flatten_all()?.to_vec1::<f64>()?;
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(NlbacError::checkpoint(&ck.path, format!("`{prefix}.{name}` element {i} is {}", v[i])));
            }
            Ok(v)
        };
        self.state = get("state", &[rows, self.state_dim])?;
        self.action = get("action", &[rows, self.act_dim])?;
        self.time = get("time", &[rows])?;
        self.next_state = get("next_state", &[rows, self.state_dim])?;
        Ok(())
    }
}

/// Append the model input of `(state, action, t)` to `row`.
pub fn model_input(state: &[f64], action: &[f64], t: f64, time: TimeInput, row: &mut Vec<f32>) {
    row.extend(state.iter().map(|&v| v as f32));
    row.extend(action.iter().map(|&v| v as f32));
    time.push(t, row);
}

/// An axis-aligned box of states (state units, `state_dim` bounds each):
/// where the model is trusted.
#[derive(Clone, Debug, PartialEq)]
pub struct StateBox {
    /// Lower bound per state dimension.
    pub low: Vec<f64>,
    /// Upper bound per state dimension.
    pub high: Vec<f64>,
}

impl StateBox {
    /// True when every coordinate of `state` is finite and inside the box
    /// (bounds included).
    pub fn contains(&self, state: &[f64]) -> bool {
        state.iter().zip(self.low.iter().zip(&self.high)).all(|(v, (l, h))| v.is_finite() && v >= l && v <= h)
    }
}

/// Everything an imagined rollout needs besides the policy and the model.
pub struct Imagination<'a> {
    /// A scratch copy of the environment: its `reset` draws the start
    /// states, its `state_to_obs` maps states to the policy's observations.
    pub env: &'a mut dyn Env,
    /// Reward and cost of a predicted transition.
    pub signals: &'a dyn TransitionSignals,
    /// The per-step cost the constraint sees.
    pub cost_signal: CostSignal,
    /// The model's time feature.
    pub time_input: TimeInput,
    /// Steps per rollout.
    pub horizon: usize,
    /// Where predicted states must stay; `None`: paths are never cut.
    pub domain: Option<StateBox>,
}

/// The per-rollout sums of one batch of imagined rollouts.
#[derive(Clone, Debug, PartialEq)]
pub struct Imagined {
    /// Summed reward of each rollout.
    pub returns: Vec<f64>,
    /// Summed cost signal of each rollout.
    pub costs: Vec<f64>,
    /// Summed violation count of each rollout.
    pub violations: Vec<f64>,
    /// Whether each rollout was cut at the model's domain: its sums then
    /// cover only the steps before the cut, not a whole episode.
    pub cut: Vec<bool>,
}

impl Imagined {
    /// The sum of `values` (one per rollout) over the rollouts that were not
    /// cut, and how many those are.
    pub fn complete_sum(&self, values: &[f64]) -> (f64, usize) {
        values.iter().zip(&self.cut).filter(|(_, &c)| !c).fold((0.0, 0), |(s, n), (v, _)| (s + v, n + 1))
    }

    /// The mean of `values` over the rollouts that were not cut (NaN when
    /// every rollout was).
    pub fn complete_mean(&self, values: &[f64]) -> f64 {
        let (sum, n) = self.complete_sum(values);
        if n == 0 {
            f64::NAN
        } else {
            sum / n as f64
        }
    }

    /// The fraction of rollouts that were cut.
    pub fn cut_fraction(&self) -> f64 {
        self.cut.iter().filter(|&&c| c).count() as f64 / self.cut.len().max(1) as f64
    }
}

impl Imagination<'_> {
    /// Run `n` rollouts of `policy` in `model` (member choice `members`:
    /// [`Members::Fixed`] must name one member per rollout), the policy
    /// acting on observations normalised by `obs_norm` (frozen: imagined
    /// observations do not move the statistics); if `buffer` is given, append
    /// each rollout to it, as the policy saw it, as one finished path
    /// (bootstrapped unless it ended at a terminal state; a rollout cut at
    /// its first step leaves no path).
    #[allow(clippy::too_many_arguments)]
    pub fn rollouts(
        &mut self,
        policy: &DiagGaussianPolicy,
        obs_norm: &ObsNormalizer,
        model: &Ensemble,
        n: usize,
        members: Members,
        rng: &mut SeedRng,
        buffer: Option<&mut RolloutBuffer>,
    ) -> Result<Imagined> {
        let spec = self.env.spec().clone();
        let (sd, od, ad) = (spec.state_dim, spec.obs_dim, spec.act_dim);
        let mut states = Vec::with_capacity(n * sd);
        for _ in 0..n {
            self.env.reset(rng)?;
            states.extend_from_slice(self.env.state());
        }
        // Per rollout, per step: observation (f32), raw action, reward, cost.
        let h = self.horizon;
        let mut obs_log = vec![0.0f32; n * h * od];
        let mut act_log = vec![0.0f32; n * h * ad];
        let mut rew_log = vec![0.0f64; n * h];
        let mut cost_log = vec![0.0f64; n * h];
        let mut out = Imagined { returns: vec![0.0; n], costs: vec![0.0; n], violations: vec![0.0; n], cut: vec![false; n] };
        // Steps of each path so far, and whether it is still running.
        let mut path_len = vec![0usize; n];
        let mut running = vec![true; n];
        let mut t = 0.0f64;
        let mut obs = vec![0.0f32; n * od];
        for k in 0..h {
            for r in 0..n {
                let o = obs_norm.normalize(&self.env.state_to_obs(&states[r * sd..(r + 1) * sd]))?;
                obs[r * od..(r + 1) * od].copy_from_slice(&o);
            }
            let obs_t = Tensor::from_vec(obs.clone(), (n, od), &crate::device::current())?;
            let eps = Tensor::from_vec(standard_normal_f32(rng, n * ad), (n, ad), &crate::device::current())?;
            let raw = policy.sample(&obs_t, &eps)?.flatten_all()?.to_vec1::<f32>()?;
            if let Some(bad) = raw.iter().find(|v| !v.is_finite()) {
                return Err(NlbacError::NonFinite(format!("imagined rollout step {k}: the policy produced action {bad}")));
            }
            let mut x = Vec::with_capacity(n * model.in_dim());
            let mut actions = Vec::with_capacity(n * ad);
            for r in 0..n {
                let a = clip_action(&raw[r * ad..(r + 1) * ad], &spec.action_low, &spec.action_high);
                model_input(&states[r * sd..(r + 1) * sd], &a, t, self.time_input, &mut x);
                actions.extend(a);
            }
            let delta = model.sample(&x, members, rng)?;
            for r in 0..n {
                if !running[r] {
                    continue;
                }
                let s = &states[r * sd..(r + 1) * sd];
                let next: Vec<f64> = s.iter().zip(&delta[r * sd..(r + 1) * sd]).map(|(a, d)| a + *d as f64).collect();
                if self.domain.as_ref().is_some_and(|d| !d.contains(&next)) {
                    running[r] = false;
                    out.cut[r] = true;
                    continue;
                }
                let sig = self.signals.signals(s, &actions[r * ad..(r + 1) * ad], &next)?;
                let c = self.cost_signal.pick(sig.safety_cost, sig.violations);
                let i = r * h + k;
                obs_log[i * od..(i + 1) * od].copy_from_slice(&obs[r * od..(r + 1) * od]);
                act_log[i * ad..(i + 1) * ad].copy_from_slice(&raw[r * ad..(r + 1) * ad]);
                rew_log[i] = sig.reward;
                cost_log[i] = c;
                out.returns[r] += sig.reward;
                out.costs[r] += c;
                out.violations[r] += sig.violations as f64;
                states[r * sd..(r + 1) * sd].copy_from_slice(&next);
                path_len[r] = k + 1;
                running[r] = !sig.terminated;
            }
            t += spec.dt;
            if !running.contains(&true) {
                break;
            }
        }
        if let Some(buf) = buffer {
            for r in (0..n).filter(|&r| path_len[r] > 0) {
                for k in 0..path_len[r] {
                    let i = r * h + k;
                    buf.push(&obs_log[i * od..(i + 1) * od], &act_log[i * ad..(i + 1) * ad], rew_log[i], cost_log[i])?;
                }
                let last = obs_norm.normalize(&self.env.state_to_obs(&states[r * sd..(r + 1) * sd]))?;
                buf.finish_path(&last, running[r] || out.cut[r])?;
            }
        }
        Ok(out)
    }
}

//! What the three methods share at update time: the networks, the epoch
//! batch (advantages, returns, the old policy) and the value fit.
//!
//! Per epoch, in safety-starter-agents' order:
//! 1. [`OnPolicyNets::prepare_batch`]: `V`, `V_c` on every stored observation
//!    and on each path's last observation; reward GAE and cost GAE per path
//!    (time-outs bootstrap `V(s_T)`, terminals 0); `A` standardised (mean 0,
//!    std 1), `A_c` only centred; the old policy's `mu`, `log sigma` and
//!    `log pi_old(a|s)` (detached); the epoch's mean episode cost `J_c`.
//! 2. the method's actor update (its cost handling included);
//! 3. [`OnPolicyNets::fit_values`]: `vf_iters` full-batch Adam steps on
//!    `mean (V - R)^2 + mean (V_c - R_c)^2`.

use candle_core::{DType, Device, Tensor};

use super::buffer::{center, gae, mean_std, standardize, RolloutBuffer};
use super::config::OnPolicyConfig;
use crate::checkpoint::Checkpoint;
use crate::error::{NlbacError, Result};
use crate::nn::gaussian::{gaussian_log_prob, DiagGaussianPolicy, TanhMlp};
use crate::nn::normalize::ObsNormalizer;
use crate::nn::{Init, Parameterized};
use crate::optim::{Adam, AdamConfig};
use crate::rng::SeedRng;

/// Checkpoint prefix of the observation normaliser.
const OBS_NORM: &str = "obs_norm";

/// One epoch's data, ready for an actor update. `N` = steps in the epoch.
#[derive(Clone, Debug)]
pub struct EpochBatch {
    /// Observations `(N, obs_dim)`.
    pub obs: Tensor,
    /// Raw (unclipped) policy samples `(N, act_dim)`.
    pub act: Tensor,
    /// Reward advantages, standardised, `(N,)`.
    pub adv: Tensor,
    /// Cost advantages, centred, `(N,)` (positive: more cost than expected).
    pub cost_adv: Tensor,
    /// Discounted reward-to-go (value targets), `(N, 1)`.
    pub ret: Tensor,
    /// Discounted cost-to-go (cost value targets), `(N, 1)`.
    pub cost_ret: Tensor,
    /// `log pi_old(act | obs)`, `(N,)`, detached.
    pub logp_old: Tensor,
    /// The old policy's mean `(N, act_dim)`, detached.
    pub mu_old: Tensor,
    /// The old policy's `log sigma`, repeated per row, `(N, act_dim)`, detached.
    pub log_std_old: Tensor,
    /// Episodes in the epoch.
    pub episodes: usize,
    /// `J_c`: the mean over the epoch's episodes of the summed per-step cost.
    pub ep_cost_mean: f64,
    /// The mean episode length, steps.
    pub ep_len_mean: f64,
    /// The limit `d` (`J_c <= d` satisfied).
    pub cost_limit: f64,
}

impl EpochBatch {
    /// `N`.
    pub fn len(&self) -> usize {
        self.obs.dims()[0]
    }

    /// True for an empty batch.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `J_c - d`: positive when the constraint is violated.
    pub fn cost_gap(&self) -> f64 {
        self.ep_cost_mean - self.cost_limit
    }
}

/// The value losses of one fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ValueFit {
    /// `mean (V - R)^2` before the first step.
    pub loss_v: f64,
    /// ... after the last step.
    pub loss_v_after: f64,
    /// `mean (V_c - R_c)^2` before the first step.
    pub loss_vc: f64,
    /// ... after the last step.
    pub loss_vc_after: f64,
    /// Explained variance of the reward returns after the fit,
    /// `1 - Var(R - V) / Var(R)` (1: exact, 0: no better than their mean).
    pub explained_v: f64,
    /// ... of the cost returns, `1 - Var(R_c - V_c) / Var(R_c)`.
    pub explained_vc: f64,
}

impl ValueFit {
    /// A fit that did not happen (every field NaN), for rows without an update.
    pub const NONE: ValueFit =
        ValueFit { loss_v: f64::NAN, loss_v_after: f64::NAN, loss_vc: f64::NAN, loss_vc_after: f64::NAN, explained_v: f64::NAN, explained_vc: f64::NAN };

    /// The row columns, in order: `loss_v, loss_v_after, loss_vc,
    /// loss_vc_after, explained_v, explained_vc`.
    pub const COLUMNS: [&'static str; 6] = ["loss_v", "loss_v_after", "loss_vc", "loss_vc_after", "explained_v", "explained_vc"];

    /// The values of [`ValueFit::COLUMNS`].
    pub fn values(&self) -> [f64; 6] {
        [self.loss_v, self.loss_v_after, self.loss_vc, self.loss_vc_after, self.explained_v, self.explained_vc]
    }
}

/// `1 - Var(target - prediction) / Var(target)` (NaN when the targets are constant).
pub fn explained_variance(prediction: &[f64], target: &[f64]) -> f64 {
    let residual: Vec<f64> = target.iter().zip(prediction).map(|(t, p)| t - p).collect();
    let (_, std_t) = mean_std(target);
    let (_, std_r) = mean_std(&residual);
    if std_t > 0.0 {
        1.0 - (std_r * std_r) / (std_t * std_t)
    } else {
        f64::NAN
    }
}

/// The policy, the reward and cost value networks, the value optimizer and
/// the observation normaliser in front of all three networks.
///
/// Checkpoint names: `pi.linear1.weight` ... `pi.log_std`, `v.linear*`,
/// `vc.linear*`, `obs_norm.*` (when normalising); the value Adam's
/// parameters are `v.*` and `vc.*`.
pub struct OnPolicyNets {
    /// The Gaussian policy (`pi`).
    pub policy: DiagGaussianPolicy,
    /// `V(s)`: `(B, obs_dim) -> (B, 1)` (`v`).
    pub value: TanhMlp,
    /// `V_c(s)`: `(B, obs_dim) -> (B, 1)` (`vc`).
    pub cost_value: TanhMlp,
    /// What turns an environment observation into the networks' input
    /// (`obs_norm`); updated by every real observation collected.
    pub obs_norm: ObsNormalizer,
    value_opt: Adam,
}

fn to_f64(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?)
}

fn column(values: Vec<f64>, dev: &Device) -> Result<Tensor> {
    let n = values.len();
    Ok(Tensor::from_vec(values.iter().map(|&v| v as f32).collect::<Vec<f32>>(), (n, 1), dev)?)
}

fn vector(values: &[f64], dev: &Device) -> Result<Tensor> {
    Ok(Tensor::from_vec(values.iter().map(|&v| v as f32).collect::<Vec<f32>>(), values.len(), dev)?)
}

impl OnPolicyNets {
    /// Fresh networks drawn from `rng` in the order policy, `V`, `V_c`.
    pub fn new(obs_dim: usize, act_dim: usize, cfg: &OnPolicyConfig, rng: &mut SeedRng) -> Result<Self> {
        let init = Init::XavierUniform { gain: cfg.init_gain };
        let policy = DiagGaussianPolicy::new(obs_dim, act_dim, &cfg.hidden, cfg.log_std_init, init, rng)?;
        let mut dims = vec![obs_dim];
        dims.extend_from_slice(&cfg.hidden);
        dims.push(1);
        let value = TanhMlp::new(&dims, init, rng)?;
        let cost_value = TanhMlp::new(&dims, init, rng)?;
        let mut params: Vec<_> = value.named_vars().into_iter().map(|(n, v)| (format!("v.{n}"), v)).collect();
        params.extend(cost_value.named_vars().into_iter().map(|(n, v)| (format!("vc.{n}"), v)));
        let value_opt = Adam::new(params, AdamConfig::with_lr(cfg.vf_lr));
        let obs_norm = ObsNormalizer::new(obs_dim, cfg.obs_normalize, cfg.obs_clip)?;
        Ok(Self { policy, value, cost_value, obs_norm, value_opt })
    }

    /// The epoch batch of `buffer` (every path finished), see the module docs.
    pub fn prepare_batch(&self, buffer: &RolloutBuffer, cfg: &OnPolicyConfig) -> Result<EpochBatch> {
        if buffer.is_empty() || buffer.open_len() != 0 {
            return Err(NlbacError::InvalidArgument(format!(
                "epoch batch: need finished paths, the buffer holds {} steps ({} open)",
                buffer.len(),
                buffer.open_len()
            )));
        }
        let dev = crate::device::current();
        let (n, od, ad) = (buffer.len(), buffer.obs_dim(), buffer.act_dim());
        let obs = Tensor::from_vec(buffer.obs().to_vec(), (n, od), &dev)?;
        let act = Tensor::from_vec(buffer.actions().to_vec(), (n, ad), &dev)?;
        let paths = buffer.paths();
        let last: Vec<f32> = paths.iter().flat_map(|p| p.last_obs.iter().copied()).collect();
        let last = Tensor::from_vec(last, (paths.len(), od), &dev)?;
        let values = to_f64(&self.value.forward(&obs)?)?;
        let cost_values = to_f64(&self.cost_value.forward(&obs)?)?;
        let last_v = to_f64(&self.value.forward(&last)?)?;
        let last_vc = to_f64(&self.cost_value.forward(&last)?)?;

        let (mut adv, mut cadv, mut ret, mut cret) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        let (mut cost_sum, mut len_sum) = (0.0, 0.0);
        for (i, ((s, e), p)) in buffer.path_ranges().into_iter().zip(paths).enumerate() {
            let (bv, bvc) = if p.bootstrap { (last_v[i], last_vc[i]) } else { (0.0, 0.0) };
            let (a, r) = gae(&buffer.rewards()[s..e], &values[s..e], bv, cfg.gamma, cfg.lam)?;
            let (ac, rc) = gae(&buffer.costs()[s..e], &cost_values[s..e], bvc, cfg.cost_gamma, cfg.cost_lam)?;
            adv.extend(a);
            ret.extend(r);
            cadv.extend(ac);
            cret.extend(rc);
            cost_sum += buffer.costs()[s..e].iter().sum::<f64>();
            len_sum += (e - s) as f64;
        }
        standardize(&mut adv);
        center(&mut cadv);

        let mu_old = self.policy.mean_net().forward(&obs)?.detach();
        let log_std_old = self.policy.log_std_rows(n)?.detach();
        let logp_old = gaussian_log_prob(&act, &mu_old, &log_std_old)?.detach();
        let episodes = paths.len();
        Ok(EpochBatch {
            obs,
            act,
            adv: vector(&adv, &dev)?,
            cost_adv: vector(&cadv, &dev)?,
            ret: column(ret, &dev)?,
            cost_ret: column(cret, &dev)?,
            logp_old,
            mu_old,
            log_std_old,
            episodes,
            ep_cost_mean: cost_sum / episodes as f64,
            ep_len_mean: len_sum / episodes as f64,
            cost_limit: cfg.cost_limit,
        })
    }

    fn value_losses(&self, batch: &EpochBatch) -> Result<(Tensor, Tensor)> {
        let lv = (self.value.forward(&batch.obs)? - &batch.ret)?.sqr()?.mean_all()?;
        let lvc = (self.cost_value.forward(&batch.obs)? - &batch.cost_ret)?.sqr()?.mean_all()?;
        Ok((lv, lvc))
    }

    /// `iters` full-batch Adam steps on both value losses (summed; the
    /// parameters are disjoint, so this is two independent fits).
    pub fn fit_values(&mut self, batch: &EpochBatch, iters: usize) -> Result<ValueFit> {
        let scalar = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
        let mut before = None;
        for _ in 0..iters {
            let (lv, lvc) = self.value_losses(batch)?;
            if before.is_none() {
                before = Some((scalar(&lv)?, scalar(&lvc)?));
            }
            let grads = (lv + lvc)?.backward()?;
            self.value_opt.step(&grads)?;
        }
        let (lv, lvc) = self.value_losses(batch)?;
        let after = (scalar(&lv)?, scalar(&lvc)?);
        let before = before.unwrap_or(after);
        let explained_v = explained_variance(&to_f64(&self.value.forward(&batch.obs)?)?, &to_f64(&batch.ret)?);
        let explained_vc = explained_variance(&to_f64(&self.cost_value.forward(&batch.obs)?)?, &to_f64(&batch.cost_ret)?);
        Ok(ValueFit { loss_v: before.0, loss_v_after: after.0, loss_vc: before.1, loss_vc_after: after.1, explained_v, explained_vc })
    }

    /// Every network and the value optimizer as checkpoint tensors.
    pub fn export(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = self.policy.export("pi");
        out.extend(self.value.export("v"));
        out.extend(self.cost_value.export("vc"));
        out.extend(self.obs_norm.export(OBS_NORM)?);
        out.extend(self.value_opt.export("optim")?);
        Ok(out)
    }

    /// Load what acting needs: the policy and the observation normaliser.
    pub fn import_policy(policy: &DiagGaussianPolicy, obs_norm: &mut ObsNormalizer, ck: &Checkpoint) -> Result<()> {
        policy.import(&format!("{}: pi", ck.path.display()), &ck.group("pi"))?;
        obs_norm.import(&format!("{}: {OBS_NORM}", ck.path.display()), &ck.group(OBS_NORM))
    }

    /// Restore everything written by [`OnPolicyNets::export`].
    pub fn import(&mut self, ck: &Checkpoint) -> Result<()> {
        Self::import_policy(&self.policy, &mut self.obs_norm, ck)?;
        self.value.import(&format!("{}: v", ck.path.display()), &ck.group("v"))?;
        self.cost_value.import(&format!("{}: vc", ck.path.display()), &ck.group("vc"))?;
        self.value_opt.import("optim", &|name, shape| ck.tensor(name, shape))
    }
}

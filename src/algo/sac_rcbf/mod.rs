//! SAC-RCBF (Emam et al. 2021), a Fig. 1 baseline
//! (spec `baselines.md` §3): SAC on the shared core with a robust
//! CBF-QP safety layer over a GP disturbance model ([`crate::rcbf`]).
//!
//! - [`config`]: [`SacRcbfConfig`] and the [`RcbfMode`] (`baseline`: QP when
//!   acting only; `diff`: also in the actor loss and the critic target);
//! - [`agent`]: [`SacRcbfAgent`], driven by the shared
//!   [`crate::algo::sac::OffPolicyRun`].
//!
//! The original's third mode, model-based 1-step GP rollouts, is not built.

pub mod agent;
pub mod config;

pub use agent::{SacRcbfAgent, SAC_RCBF};
pub use config::{RcbfMode, SacRcbfConfig, StoredAction};

//! The Soft Actor-Critic core shared by NLBAC, SAC-RCBF and LAC.
//!
//! The three off-policy methods compose these pieces instead of holding
//! their own copies:
//! - [`actor`]: [`SacActor`], the tanh-Gaussian policy with its Adam and the
//!   adaptive temperature (NLBAC's primary and backup, SAC-RCBF's and LAC's
//!   actor);
//! - [`critic`]: [`SacCritic`], twin `Q` critics with a Polyak target, the
//!   soft Bellman target and the frozen-critic policy loss (NLBAC,
//!   SAC-RCBF; LAC has a Lyapunov critic instead);
//! - [`run`]: [`OffPolicyRun`], the episode loop over an
//!   [`OffPolicyAgent`] with one [`crate::buffer::ReplayMemory`],
//!   checkpoints and exact resumption (SAC-RCBF, LAC).
//!
//! The replay memory ([`crate::buffer`]) and Polyak/EMA averaging
//! ([`crate::nn::soft_update`]) are shared from their own modules.

pub mod actor;
pub mod controller;
pub mod critic;
pub mod run;

pub use actor::{context, finite, import_policy, named, scalar, SacActor, SacActorConfig};
pub use critic::SacCritic;
pub use run::{OffPolicyAgent, OffPolicyRun};

//! NLBAC: SAC primary controller under CBF + CLF constraints on NODE-predicted
//! states (augmented Lagrangian), plus an RL backup controller that keeps only
//! the CBF constraints and takes over when the two kinds conflict.
//!
//! - [`config`]: every hyperparameter, defaults = the authors' reference run.
//! - [`agent`]: networks, optimizers and one update (randomness from outside).
//! - [`switch`]: the backup switching rule (a trait, supplied by the task; [`NeverSwitch`]).
//! - [`controller`]: the trained primary + backup policies acting together.
//! - [`train`]: the training loop, checkpoints and resumption.
//! - [`trace`]: a loop-level trace of every draw, step and update, for
//!   comparing this loop with another implementation's.

pub mod agent;
pub mod config;
pub mod controller;
pub mod persist;
pub mod switch;
pub mod trace;
pub mod train;

pub use agent::{AgentSpec, NlbacAgent, UpdateInputs, UpdateNoise, UpdateRecord};
pub use config::{NlbacConfig, NodeTime, WarmupActions, HAND_WRITTEN};
pub use controller::NlbacController;
pub use switch::{Acting, BackupSwitch, NeverSwitch};
pub use train::NlbacTrainer;

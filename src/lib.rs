//! # nlbac
//!
//! Stable and safe reinforcement learning with learned dynamics, on Candle.
//!
//! The crate implements NLBAC (Neural-ODE-based Lyapunov-Barrier Actor-Critic):
//! a Soft Actor-Critic controller trained under discrete-time high-order
//! control-barrier-function (safety) and control-Lyapunov-function (stability)
//! constraints, evaluated on states predicted by a neural ODE, and solved with
//! an augmented Lagrangian; plus an RL-trained backup controller that keeps
//! only the barrier constraints.
//!
//! Module map:
//! - [`task`]: the task seam (`Task`: environment, constraints, switching
//!   rule, state map, per-task defaults) and its registry; the built-in
//!   [`task::car_following`] (the paper's Simulated Car Following),
//!   [`task::unicycle`] and [`task::pvtol`], each exact.
//! - [`env`](mod@env): the `Env` trait, `make_env`, replay and closed-form signals.
//! - [`ode`]: vector fields, Butcher-tableau and adaptive solvers with a
//!   separate step-size controller, the `NeuralOde` over any `NeuralField`
//!   (MLP on `[x, u, t]`, control-affine `f(x) + g(x) u`) and any `Solver`,
//!   backprop or continuous-adjoint gradients, multi-step losses.
//! - [`device`]: the device new tensors are created on (CPU by default).
//! - [`nn`]: MLPs, the tanh-Gaussian policy, twin Q, seeded init, fused CPU
//!   kernels with plain-Candle fallbacks (`Kernels`), observation normalisation.
//! - [`optim`]: a PyTorch-exact, checkpointable Adam; conjugate gradient, line search.
//! - [`rng`]: the seeded generator every random draw comes from.
//! - [`constraint`]: the `Constraint` trait (`g <= 0` satisfied), high-order CBFs, CLFs.
//! - [`lagrange`]: multipliers (augmented Lagrangian, gradient ascent).
//! - [`model`]: learned dynamics models (the probabilistic ensemble of MBPPO-Lag).
//! - [`buffer`]: column-wise replay memories with Rust-side batch gathering.
//! - [`algo`]: NLBAC (agent, update, switching-rule trait, trainer), the SAC
//!   core, SAC-RCBF, LAC, PPO-Lag / TRPO-Lag / CPO, MBPPO-Lag, and the registry.
//! - [`rcbf`]: SAC-RCBF's GP disturbance model, CBF-QP and the `RobustCbfModel` a task supplies.
//! - [`record`]: `progress.csv` rows.
//! - [`report`]: reading runs back, seed aggregation, the two-panel figures.
//! - [`cli`]: the `nlbac` subcommands as library functions, and `cli::main`
//!   (the whole command line, for a binary that registers its own tasks).
//! - [`reproduction`]: Fig. 1's table and the paper's claims from committed runs;
//!   [`benchmark`]: the three-task benchmark's tables, likewise.
//! - [`checkpoint`]: safetensors checkpoints with a metadata header.

//! ```
//! use nlbac::env::{make_env, Env};
//! use nlbac::rng::seeded;
//!
//! // The exact Simulated Car Following task: 300 steps of 0.02 s.
//! let mut env = make_env("car-following")?;
//! let obs = env.reset(&mut seeded(0))?;
//! assert_eq!(obs.len(), env.spec().obs_dim);
//! let step = env.step(&[0.5])?;
//! assert!(step.reward.is_finite() && !step.done);
//! # Ok::<(), nlbac::NlbacError>(())
//! ```

pub mod algo;
#[cfg(feature = "mimalloc")]
pub mod allocator;
#[cfg(feature = "report")]
pub mod benchmark;
pub mod buffer;
pub mod checkpoint;
#[cfg(feature = "cli")]
pub mod cli;
pub mod constraint;
pub mod device;
pub mod env;
pub mod error;
pub mod lagrange;
pub mod model;
pub mod nn;
pub mod ode;
pub mod optim;
pub mod provenance;
pub mod rcbf;
pub mod record;
#[cfg(feature = "report")]
pub mod report;
#[cfg(feature = "report")]
pub mod reproduction;
pub mod rng;
pub mod run_dir;
pub mod task;
pub mod util;

pub use error::{NlbacError, Result};

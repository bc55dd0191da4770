//! Which implementation the fused ops run: the hand-written CPU kernels, or
//! the same math composed of ordinary Candle ops.
//!
//! Every op of [`super::fused`], [`super::fused_mlp`] and [`super::ops`]
//! (`linear`, `linear_relu`, `member_linear`, `member_linear_silu`,
//! `mlp_frozen`, `mlp_packed`, `relu`, `hinge`, `sum_of_squares`), the Polyak
//! update of [`super::soft_update`] and the step of [`crate::optim::Adam`]
//! exist twice:
//! - [`Kernels::Fused`] (the default): the CPU kernels, one Candle custom op
//!   per call. Only CPU storage: Candle routes any other device to a custom
//!   op's `cuda_fwd` / `metal_fwd`, which answer with an error naming the op
//!   (`no cuda implementation for nlbac-fused-linear`), and their backward
//!   passes refuse non-CPU tensors with an error as well.
//! - [`Kernels::Plain`]: [`super::plain`], the same math in Candle's own ops
//!   (`matmul`, `broadcast_add`, `silu`, a selection for the ReLU, ...), which
//!   run on any device. The values agree with the fused ops to float
//!   rounding (on the CPU, bit for bit in `tests/kernels.rs`; elsewhere sums
//!   may run in another order); the conventions are the same (ReLU gradient
//!   0 at 0, no NaN through a closed ReLU).
//!
//! The fused form runs when it is selected **and** every operand lives on the
//! CPU; otherwise the plain form runs, so a model on a GPU needs no setting.
//!
//! Selection, first match wins:
//! 1. a thread-local override, [`with_kernels`], for the duration of a closure
//!    (tests, or one model among others in a process);
//! 2. the process default set by [`set_kernels`];
//! 3. the environment variable [`KERNELS_ENV`] (`NLBAC_KERNELS=fused|plain`,
//!    case-insensitive; unset or empty means `fused`), read once, at the
//!    first op that asks;
//! 4. [`Kernels::Fused`].
//!
//! A thread-local override and not only a process-wide switch because
//! parallel work in one process (seeds on threads, Rust's parallel test
//! runner) must be able to choose independently; the process default serves
//! a binary that picks once at start. An op reads the choice on the thread
//! that calls it (training here is single-threaded; Candle's worker threads
//! never read it). Once built, a graph keeps the kernels it was built with
//! for its backward.
//!
//! An invalid value of the variable is an error of [`kernels_from_env`],
//! which a binary should call at start (then [`set_kernels`] with the
//! result). Where nobody did, the first op prints that error as one line to
//! stderr, once, and runs [`Kernels::Fused`]: an op never panics over it.

use std::cell::Cell;
use std::fmt;
use std::str::FromStr;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

use candle_core::Tensor;

use crate::error::{NlbacError, Result};

/// The environment variable naming the process's default kernels.
pub const KERNELS_ENV: &str = "NLBAC_KERNELS";

/// The two implementations of the fused ops (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Kernels {
    /// The CPU kernels of [`super::fused`], [`super::fused_mlp`] and
    /// [`super::ops`] (bit-identical to the golden records).
    #[default]
    Fused,
    /// The compositions of ordinary Candle ops in [`super::plain`].
    Plain,
}

impl Kernels {
    /// `"fused"` or `"plain"`, the spelling its `FromStr` reads.
    pub fn name(self) -> &'static str {
        match self {
            Kernels::Fused => "fused",
            Kernels::Plain => "plain",
        }
    }

    fn code(self) -> u8 {
        match self {
            Kernels::Fused => FUSED,
            Kernels::Plain => PLAIN,
        }
    }
}

impl fmt::Display for Kernels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Kernels {
    type Err = NlbacError;

    /// `fused` or `plain`, ASCII case-insensitive, surrounding blanks ignored.
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "fused" => Ok(Kernels::Fused),
            "plain" => Ok(Kernels::Plain),
            _ => Err(NlbacError::Config(format!("{KERNELS_ENV}={s:?}: expected `fused` or `plain`"))),
        }
    }
}

/// The kernels [`KERNELS_ENV`] asks for: [`Kernels::Fused`] when it is unset
/// or empty, an error naming the value when it is neither `fused` nor
/// `plain` (or not Unicode). Reads the environment on every call.
pub fn kernels_from_env() -> Result<Kernels> {
    match std::env::var(KERNELS_ENV) {
        Err(std::env::VarError::NotPresent) => Ok(Kernels::Fused),
        Err(std::env::VarError::NotUnicode(v)) => Err(NlbacError::Config(format!("{KERNELS_ENV}={v:?}: expected `fused` or `plain`"))),
        Ok(v) if v.trim().is_empty() => Ok(Kernels::Fused),
        Ok(v) => v.parse(),
    }
}

const UNSET: u8 = 0;
const FUSED: u8 = 1;
const PLAIN: u8 = 2;

/// The process default from [`set_kernels`] ([`UNSET`] until it is called).
static PROCESS_DEFAULT: AtomicU8 = AtomicU8::new(UNSET);

/// The environment's choice, read once.
static FROM_ENV: OnceLock<Kernels> = OnceLock::new();

thread_local! {
    /// The override of [`with_kernels`] on this thread.
    static OVERRIDE: Cell<Option<Kernels>> = const { Cell::new(None) };
}

/// Sets the process default: the kernels of every thread outside a
/// [`with_kernels`] scope, from now on (it supersedes [`KERNELS_ENV`]).
pub fn set_kernels(kernels: Kernels) {
    PROCESS_DEFAULT.store(kernels.code(), Ordering::Relaxed);
}

/// The kernels an op called on this thread now selects (see the module
/// docs for the order of the settings).
pub fn kernels() -> Kernels {
    if let Some(k) = OVERRIDE.with(Cell::get) {
        return k;
    }
    match PROCESS_DEFAULT.load(Ordering::Relaxed) {
        FUSED => Kernels::Fused,
        PLAIN => Kernels::Plain,
        _ => *FROM_ENV.get_or_init(|| {
            kernels_from_env().unwrap_or_else(|err| {
                eprintln!("nlbac: {err}; running the fused kernels");
                Kernels::Fused
            })
        }),
    }
}

/// Runs `f` with `kernels` selected on this thread (and only this one),
/// restoring the previous selection when `f` returns or unwinds. Scopes nest.
pub fn with_kernels<R>(kernels: Kernels, f: impl FnOnce() -> R) -> R {
    /// Puts the previous override back on drop (also while unwinding).
    struct Restore(Option<Kernels>);
    impl Drop for Restore {
        fn drop(&mut self) {
            OVERRIDE.with(|o| o.set(self.0));
        }
    }
    let _restore = Restore(OVERRIDE.with(|o| o.replace(Some(kernels))));
    f()
}

/// Whether an op on `operands` runs its fused CPU kernel: selected on this
/// thread, and every operand on the CPU.
pub(crate) fn use_fused(operands: &[&Tensor]) -> bool {
    kernels() == Kernels::Fused && operands.iter().all(|t| t.device().is_cpu())
}

//! When the backup controller takes over.
//!
//! The rule is task-specific, so it is a small trait that a task supplies
//! ([`crate::task::NlbacTaskParts::switch`]); [`NeverSwitch`] is the rule of
//! a task without a backup. The trainer and the controller both ask the rule
//! who acts before each step and show it each step taken. A rule describes
//! itself ([`BackupSwitch::describe`]: its name and parameters) and that
//! description is stored in every NLBAC checkpoint, so a controller rebuilt
//! from the file can be checked to switch as in training.

use serde_json::{json, Value};

use crate::env::Step;

/// Which controller acts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Acting {
    /// The primary (CBF + CLF) controller.
    Primary,
    /// The backup (CBF only) controller.
    Backup,
}

/// A backup-switching rule.
pub trait BackupSwitch: Send {
    /// Start of an episode: the primary acts and counters reset. `episode`
    /// is the 0-based index of a training episode (rules that only switch
    /// after some episodes read it), `None` when a trained controller acts
    /// (evaluation: the rule as at the end of training).
    fn reset(&mut self, episode: Option<u64>);
    /// Who acts at the next step.
    fn acting(&self) -> Acting;
    /// Observe the step just taken by `acting()`.
    fn observe(&mut self, step: &Step);
    /// Steps taken by the backup in the current episode.
    fn backup_steps(&self) -> usize;
    /// The rule's name and parameters, as JSON (`{"rule": ..., ...}`).
    fn describe(&self) -> Value;
    /// Whether the rule may ever hand over to the backup (an agent without
    /// a backup, `backup_controller: false`, accepts only rules that never do).
    fn can_hand_over(&self) -> bool {
        true
    }
}

/// The rule of a task without a backup: the primary always acts.
#[derive(Clone, Copy, Debug, Default)]
pub struct NeverSwitch;

impl BackupSwitch for NeverSwitch {
    fn reset(&mut self, _episode: Option<u64>) {}

    fn acting(&self) -> Acting {
        Acting::Primary
    }

    fn observe(&mut self, _step: &Step) {}

    fn backup_steps(&self) -> usize {
        0
    }

    fn describe(&self) -> Value {
        json!({ "rule": "never" })
    }

    fn can_hand_over(&self) -> bool {
        false
    }
}

//! When the backup controller takes over.
//!
//! The rule is task-specific, so it is a small trait. [`CarFollowingSwitch`]
//! is the reference's rule: after a primary step, hand over to the backup
//! when the rear gap `p4 - p5` is below `unsafe_gap` while the CLF target is
//! reached (`|d - 9.5| < 0.5`), i.e. when safety and stability conflict; the
//! backup hands back after `max_steps`, or after at least `min_steps` once
//! both gaps exceed `unsafe_gap`.

use super::config::BackupSwitchConfig;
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
    /// Start of an episode: the primary acts and counters reset.
    fn reset(&mut self);
    /// Who acts at the next step.
    fn acting(&self) -> Acting;
    /// Observe the step just taken by `acting()`.
    fn observe(&mut self, step: &Step);
    /// Steps taken by the backup in the current episode.
    fn backup_steps(&self) -> usize;
}

/// The reference's rule for Simulated Car Following; gaps are read from the
/// new observation times 100 (positions are observed divided by 100).
pub struct CarFollowingSwitch {
    cfg: BackupSwitchConfig,
    acting: Acting,
    streak: usize,
    episode_backup_steps: usize,
}

impl CarFollowingSwitch {
    /// A switch with the given thresholds.
    pub fn new(cfg: BackupSwitchConfig) -> Self {
        Self { cfg, acting: Acting::Primary, streak: 0, episode_backup_steps: 0 }
    }
}

impl BackupSwitch for CarFollowingSwitch {
    fn reset(&mut self) {
        self.acting = Acting::Primary;
        self.streak = 0;
        self.episode_backup_steps = 0;
    }

    fn acting(&self) -> Acting {
        self.acting
    }

    fn observe(&mut self, step: &Step) {
        let gap_front = step.obs[4] * 100.0 - step.obs[6] * 100.0;
        let gap_rear = step.obs[6] * 100.0 - step.obs[8] * 100.0;
        let unsafe_gap = self.cfg.unsafe_gap;
        match self.acting {
            Acting::Primary => {
                if self.cfg.enabled && gap_rear < unsafe_gap && step.reached {
                    self.acting = Acting::Backup;
                }
            }
            Acting::Backup => {
                self.streak += 1;
                self.episode_backup_steps += 1;
                let both_safe = gap_front > unsafe_gap && gap_rear > unsafe_gap;
                if self.streak >= self.cfg.max_steps || (self.streak >= self.cfg.min_steps && both_safe) {
                    self.acting = Acting::Primary;
                    self.streak = 0;
                }
            }
        }
    }

    fn backup_steps(&self) -> usize {
        self.episode_backup_steps
    }
}

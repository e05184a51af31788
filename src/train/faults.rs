//! Env faults: a simulator that raised, or returned a NaN or infinity, in one env copy. The
//! bridge ends that copy's episode, rebuilds its env and reports the step truncated with a
//! message (`VecStep::errors`); the non-finite values never reach the learner. A run logs
//! each fault and counts them, and stops with an error past `train.max_env_faults`.

use serde::{Deserialize, Serialize};

use crate::env::VecStep;
use crate::error::{Error, Result};

/// The faults a run has survived so far (checkpointed, so a resumed run goes on counting).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct EnvFaults(pub u64);

/// When a step was taken, for the fault's message.
#[derive(Debug, Clone, Copy)]
pub enum When {
    EnvSteps(u64),
    Evaluation,
}

impl std::fmt::Display for When {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            When::EnvSteps(n) => write!(f, "at {n} env steps"),
            When::Evaluation => write!(f, "in evaluation"),
        }
    }
}

impl EnvFaults {
    /// Log and count the faults of `step`, taken `at`; with a `max` (`train.max_env_faults`),
    /// an error once there are more.
    pub fn record(&mut self, step: &VecStep, at: When, max: Option<usize>) -> Result<()> {
        for (i, message) in step.errors.iter().enumerate() {
            let Some(message) = message else { continue };
            self.0 += 1;
            let message = message.trim_end();
            eprintln!(
                "warning: env fault {} {at}, env copy {i}; its episode ended and its env was rebuilt: {message}",
                self.0
            );
            if let Some(max) = max.filter(|&m| self.0 > m as u64) {
                return Err(Error::Msg(format!(
                    "{} env faults, more than train.max_env_faults = {max}: the simulator keeps failing; the last: {message}",
                    self.0
                )));
            }
        }
        Ok(())
    }
}

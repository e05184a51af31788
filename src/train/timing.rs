//! Where a run's wall time goes: seconds per phase, summed over every process that worked on
//! the run (a resumed run carries its checkpoint's sums on). Each metrics row logs them as
//! cumulative `time_<phase>_s` columns, and `cip train` ends with the split on one line.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::train::row::Row;

/// A phase of a run's loop; its index is its place in [`Phase::ALL`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Stepping the env copies and recording their transitions.
    Env,
    /// World-model updates (pixel mode).
    WorldModel,
    /// Actor-critic updates: CIP/Dreamer in imagination, or SAC on the replay.
    ActorCritic,
    /// DirectLiNGAM on the local causal buffer (state mode).
    CausalDiscovery,
    /// Evaluation episodes, the random policy's included.
    Eval,
    /// Writing checkpoints and replays.
    Checkpoint,
}

impl Phase {
    pub const ALL: [Phase; 6] =
        [Phase::Env, Phase::WorldModel, Phase::ActorCritic, Phase::CausalDiscovery, Phase::Eval, Phase::Checkpoint];

    /// The metrics column's middle part: `time_<key>_s`.
    pub fn key(self) -> &'static str {
        match self {
            Phase::Env => "env",
            Phase::WorldModel => "world_model",
            Phase::ActorCritic => "actor_critic",
            Phase::CausalDiscovery => "causal_discovery",
            Phase::Eval => "eval",
            Phase::Checkpoint => "checkpoint",
        }
    }

    fn label(self) -> &'static str {
        match self {
            Phase::Env => "env stepping",
            Phase::WorldModel => "world-model updates",
            Phase::ActorCritic => "actor-critic updates",
            Phase::CausalDiscovery => "causal discovery",
            Phase::Eval => "evaluation",
            Phase::Checkpoint => "checkpoints",
        }
    }
}

/// Seconds per [`Phase`] and in all, as a checkpoint stores them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Timings {
    /// Per phase, in the order of [`Phase::ALL`].
    seconds: [f64; Phase::ALL.len()],
    /// Wall time of the earlier processes; this one's runs from `since`.
    total: f64,
    #[serde(skip, default = "Instant::now")]
    since: Instant,
}

impl Default for Timings {
    fn default() -> Self {
        Timings { seconds: [0.0; Phase::ALL.len()], total: 0.0, since: Instant::now() }
    }
}

/// Equal sums; when each process started does not count.
impl PartialEq for Timings {
    fn eq(&self, other: &Self) -> bool {
        (self.seconds, self.total) == (other.seconds, other.total)
    }
}

impl Timings {
    /// The seconds spent in `phase` so far.
    pub fn get(&self, phase: Phase) -> f64 {
        self.seconds[phase as usize]
    }

    /// Count the time since `started` to `phase`.
    pub fn add(&mut self, phase: Phase, started: Instant) {
        self.seconds[phase as usize] += started.elapsed().as_secs_f64();
    }

    /// The run's wall time so far, earlier processes included.
    pub fn total(&self) -> f64 {
        self.total + self.since.elapsed().as_secs_f64()
    }

    /// What a checkpoint stores: the sums with this process's wall time folded in.
    pub fn saved(&self) -> Timings {
        Timings { total: self.total(), since: Instant::now(), ..self.clone() }
    }

    /// `time_<phase>_s` for every phase that took any time, and `time_total_s`.
    pub fn log_into(&self, row: &mut Row) {
        for phase in Phase::ALL.into_iter().filter(|&p| self.get(p) > 0.0) {
            row.insert(format!("time_{}_s", phase.key()), self.get(phase));
        }
        row.insert("time_total_s".into(), self.total());
    }

    /// "time: 812 s in all: env stepping 96 s (12%), ..., other 4 s (0%)".
    pub fn summary(&self) -> String {
        let total = self.total();
        let share = |s: f64| if total > 0.0 { 100.0 * s / total } else { 0.0 };
        let mut parts: Vec<String> = Phase::ALL
            .into_iter()
            .filter(|&p| self.get(p) > 0.0)
            .map(|p| format!("{} {:.0} s ({:.0}%)", p.label(), self.get(p), share(self.get(p))))
            .collect();
        let other = (total - self.seconds.iter().sum::<f64>()).max(0.0);
        parts.push(format!("other {other:.0} s ({:.0}%)", share(other)));
        format!("time: {total:.0} s in all: {}", parts.join(", "))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_split_sums_phases_and_carries_over_a_resume() {
        assert!(Phase::ALL.iter().enumerate().all(|(i, &p)| p as usize == i), "a phase indexes its seconds");
        let mut t = Timings::default();
        let started = Instant::now();
        std::thread::sleep(std::time::Duration::from_millis(20));
        t.add(Phase::Eval, started);
        let saved: Timings = serde_json::from_str(&serde_json::to_string(&t.saved()).unwrap()).unwrap();
        assert!(saved.get(Phase::Eval) >= 0.02 && saved.total() >= saved.get(Phase::Eval));
        let mut row = Row::new();
        saved.log_into(&mut row);
        // Only the phases that took time, and the total.
        assert_eq!(row.keys().collect::<Vec<_>>(), ["time_eval_s", "time_total_s"]);
        let line = saved.summary();
        assert!(line.starts_with("time: ") && line.contains("evaluation") && line.contains("other"), "{line}");
        assert!(!line.contains("env stepping"), "{line}");
    }
}

//! What `plots/learning_curves.png` shows of a run's metrics rows: the evaluation return
//! first, with its ± std band, the training episodes' return and the random policy's as a
//! dashed line (and the success rate beside it where the task reports one); then every other
//! series in a small chart under its heading. A series with fewer than two points, or one
//! that never changes (a fault count that stays 0), says nothing as a curve and is left out.

use crate::train::plots::{BandPoint, CurvePage, Series};
use crate::train::row::Row;

/// The headings the small charts stand under, in page order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Group {
    WorldModel,
    ActorCritic,
    Cip,
    Speed,
}

impl Group {
    const ALL: [Group; 4] = [Group::WorldModel, Group::ActorCritic, Group::Cip, Group::Speed];

    fn heading(self) -> &'static str {
        match self {
            Group::WorldModel => "world model",
            Group::ActorCritic => "actor-critic",
            Group::Cip => "CIP terms",
            Group::Speed => "speed and faults",
        }
    }

    /// The group of a metrics column; `None` for the ones the return chart shows, the
    /// x axis and the counters.
    fn of(key: &str) -> Option<Group> {
        const SHOWN_ABOVE: &[&str] = &["return", "eval_return", "eval_return_std", "eval_success"];
        const NOT_A_CURVE: &[&str] = &["env_steps", "updates", "wall_s"];
        if SHOWN_ABOVE.contains(&key) || NOT_A_CURVE.contains(&key) || key.starts_with("random_") {
            return None;
        }
        let starts = |prefixes: &[&str]| prefixes.iter().any(|p| key.starts_with(p));
        Some(if starts(&["time_", "updates_per_s", "env_steps_per_s", "env_faults"]) {
            Group::Speed
        } else if starts(&["empowerment", "inverse_", "causal_weight_", "uncontrollable_dims"]) {
            Group::Cip
        } else if starts(&["actor_", "value_", "imag_", "critic_loss", "q", "alpha", "log_alpha", "entropy"]) {
            Group::ActorCritic
        } else {
            Group::WorldModel
        })
    }
}

/// (env steps, value) of `key` in every row that has both.
fn points(rows: &[Row], key: &str) -> Vec<(f64, f64)> {
    rows.iter().filter_map(|r| Some((*r.get("env_steps")?, *r.get(key)?))).collect()
}

/// Whether a series would draw a curve: two finite points at least, not all equal.
fn is_curve(points: &[(f64, f64)]) -> bool {
    let ys: Vec<f64> = points.iter().map(|p| p.1).filter(|y| y.is_finite()).collect();
    ys.len() >= 2 && ys.iter().any(|&y| y != ys[0])
}

/// The page of a run's rows.
pub fn page(rows: &[Row]) -> CurvePage {
    let eval = rows
        .iter()
        .filter_map(|r| {
            let (x, mean) = (*r.get("env_steps")?, *r.get("eval_return")?);
            let std = r.get("eval_return_std").copied().unwrap_or(0.0);
            Some(BandPoint { x, mean, low: mean - std, high: mean + std })
        })
        .collect();
    let mut keys: Vec<&String> = rows.iter().flat_map(|r| r.keys()).collect();
    keys.sort();
    keys.dedup();
    let groups = Group::ALL
        .into_iter()
        .map(|g| {
            let panels: Vec<Series> = keys
                .iter()
                .filter(|k| Group::of(k) == Some(g))
                .map(|k| ((*k).clone(), points(rows, k)))
                .filter(|(_, p)| is_curve(p))
                .collect();
            (g.heading().to_string(), panels)
        })
        .filter(|(_, panels)| !panels.is_empty())
        .collect();
    let success = points(rows, "eval_success");
    CurvePage {
        eval,
        train: points(rows, "return"),
        random: rows.iter().find_map(|r| r.get("random_return").copied()),
        success: if is_curve(&success) { success } else { Vec::new() },
        groups,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(pairs: &[(&str, f64)]) -> Row {
        pairs.iter().map(|(k, v)| (k.to_string(), *v)).collect()
    }

    #[test]
    fn the_return_leads_and_constant_or_single_points_are_left_out() {
        let rows = vec![
            row(&[("env_steps", 0.0), ("random_return", 20.0), ("random_return_std", 3.0)]),
            row(&[("env_steps", 1000.0), ("recon", 9.0), ("env_faults", 0.0), ("actor_loss", 1.0)]),
            row(&[("env_steps", 2000.0), ("recon", 7.0), ("env_faults", 0.0), ("eval_return", 50.0)]),
            row(&[("env_steps", 3000.0), ("recon", 6.0), ("env_faults", 0.0), ("empowerment", 0.3)]),
            row(&[("env_steps", 4000.0), ("empowerment", 0.5), ("eval_return", 80.0), ("eval_return_std", 5.0)]),
            row(&[("env_steps", 4000.0), ("time_env_s", 3.0), ("time_total_s", 9.0)]),
            row(&[("env_steps", 5000.0), ("time_env_s", 5.0), ("time_total_s", 15.0), ("eval_success", 1.0)]),
        ];
        let page = page(&rows);
        assert_eq!(page.random, Some(20.0));
        assert_eq!(page.eval.len(), 2);
        assert_eq!((page.eval[1].low, page.eval[1].high), (75.0, 85.0));
        let names: Vec<(&str, Vec<&str>)> =
            page.groups.iter().map(|(h, p)| (h.as_str(), p.iter().map(|s| s.0.as_str()).collect())).collect();
        // actor_loss has one point and env_faults never moves: neither is drawn, nor a
        // one-point success rate.
        assert_eq!(
            names,
            [
                ("world model", vec!["recon"]),
                ("CIP terms", vec!["empowerment"]),
                ("speed and faults", vec!["time_env_s", "time_total_s"])
            ]
        );
        assert!(page.success.is_empty());
    }

    #[test]
    fn sac_and_cip_sac_columns_find_their_groups() {
        for (key, group) in [
            ("critic_loss", Group::ActorCritic),
            ("alpha", Group::ActorCritic),
            ("q", Group::ActorCritic),
            ("imag_return", Group::ActorCritic),
            ("inverse_q_loss", Group::Cip),
            ("causal_weight_3", Group::Cip),
            ("kl_ar", Group::WorldModel),
            ("updates_per_s", Group::Speed),
        ] {
            assert_eq!(Group::of(key), Some(group), "{key}");
        }
        assert_eq!(Group::of("eval_return_std"), None);
    }
}

//! State-mode causal structure (CIP Sec. 4.1-4.2, Algorithm 1): DirectLiNGAM
//! on [s, a, r] from the local causal buffer gives B, hence
//!
//! - M_sr_i = |B[r, s_i]| and M_ar_j = |B[r, a_j]|;
//! - the causal action weights w_j = (1 + M_ar_j / mean(M_ar)) / 2 ([`action_weights`]), which
//!   weigh the entropies of Eq. 6-7 and the empowerment of Eq. 8 per action dimension;
//! - the uncontrollable set U = { i : M_sr_i < theta } (Eq. 4), whose dimensions are swapped
//!   between paired transitions for counterfactual augmentation. A fit in which no state
//!   dimension reaches the reward swaps nothing (it would replace whole states).

use rand::seq::SliceRandom;
use rand::Rng;

use super::config::CausalConfig;
use super::lingam;
use crate::error::Result;
use crate::linalg::std;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CausalStructure {
    /// w_j per action dimension; their mean is 1.
    pub weights: Vec<f32>,
    /// U: the state dimensions with no effect on the reward.
    pub uncontrollable: Vec<usize>,
    #[serde(with = "crate::nan_json::vec")]
    pub m_sr: Vec<f64>,
    #[serde(with = "crate::nan_json::vec")]
    pub m_ar: Vec<f64>,
}

/// The causal action weights of Eq. 6-7: w_j = (1 + M_ar_j / mean(M_ar)) / 2.
///
/// Eq. 6-7 weigh each action dimension's entropy by M^{a_j -> r} itself. Used raw, the weights
/// would carry the reward's units (|B[r, a_j]| is often 1e-3) and scale the temperature with
/// them, and a dimension with no edge to r would lose its entropy term and collapse. So M_ar
/// is divided by its mean, which makes the weights unit-free and averages them to 1 (alpha
/// keeps SAC's meaning), and half of every weight is uniform: an action with a k times larger
/// effect weighs (1 + k m) / (1 + m) times more (m = M_ar_j / mean, up to (1 + |A|) / 2), and
/// one with none keeps half its entropy. Without any edge to r every weight is 1.
pub fn action_weights(m_ar: &[f64]) -> Vec<f32> {
    let mean = m_ar.iter().sum::<f64>() / m_ar.len().max(1) as f64;
    if mean.is_nan() || mean <= 0.0 {
        return vec![1.0; m_ar.len()];
    }
    m_ar.iter().map(|m| ((1.0 + m / mean) / 2.0) as f32).collect()
}

impl CausalStructure {
    /// Before the first discovery: every weight 1 and nothing swapped (plain SAC).
    pub fn neutral(state_dim: usize, action_dim: usize) -> Self {
        CausalStructure {
            weights: vec![1.0; action_dim],
            uncontrollable: Vec::new(),
            m_sr: vec![f64::NAN; state_dim],
            m_ar: vec![f64::NAN; action_dim],
        }
    }

    /// Whether a discovery has run (the neutral structure has no M^{a->r} yet).
    pub fn discovered(&self) -> bool {
        self.m_ar.iter().all(|m| !m.is_nan())
    }

    /// DirectLiNGAM on the columns [s_1..s_S, a_1..a_A, r]. Constant columns (a state
    /// dimension that never moves) take no part in the fit and count as having no effect.
    pub fn discover(columns: &[Vec<f64>], state_dim: usize, action_dim: usize, cfg: &CausalConfig) -> Result<Self> {
        assert_eq!(columns.len(), state_dim + action_dim + 1, "columns are [s, a, r]");
        let r = state_dim + action_dim;
        let moving: Vec<usize> = (0..columns.len()).filter(|&i| std(&columns[i]) > 1e-8).collect();
        let mut m = vec![0f64; r];
        if moving.contains(&r) {
            let r_row = moving.iter().position(|&i| i == r).expect("the reward column moves");
            let moving_columns: Vec<Vec<f64>> = moving.iter().map(|&i| columns[i].clone()).collect();
            // State mode's second thread ([`crate::threads::install`]); the fit is the same on one.
            let fit =
                crate::threads::install(|| lingam::fit_with_sink(&moving_columns, cfg.reward_sink.then_some(r_row)));
            for (k, &i) in moving.iter().enumerate() {
                if i != r {
                    m[i] = fit.adjacency[r_row][k].abs();
                }
            }
        }
        let (m_sr, m_ar) = (m[..state_dim].to_vec(), m[state_dim..].to_vec());
        let mut uncontrollable: Vec<usize> = (0..state_dim).filter(|&i| m_sr[i] < cfg.theta).collect();
        if uncontrollable.len() == state_dim {
            // No state dimension reaches the reward (in this fit the reward came out upstream
            // of them, or the effects are nonlinear): swapping all of s would pair unrelated
            // states with (a, r), so nothing is swapped until a later fit finds an edge.
            uncontrollable.clear();
        }
        Ok(CausalStructure { weights: action_weights(&m_ar), uncontrollable, m_sr, m_ar })
    }
}

/// Counterfactual rows for the local causal buffer (Algorithm 1, Step 1): of the [s, a, r]
/// rows, round(ratio n) chosen at random are copied, and each state dimension d in `dims` of
/// the copy is taken from a row drawn afresh for that dimension (never the row itself), as
/// Algorithm 1 samples a partner per uncontrollable s^i; a and r stay.
pub fn counterfactual_rows(rows: &[Vec<f32>], dims: &[usize], ratio: f64, rng: &mut impl Rng) -> Vec<Vec<f32>> {
    let n = rows.len();
    if n < 2 || dims.is_empty() {
        return Vec::new();
    }
    let mut chosen: Vec<usize> = (0..n).collect();
    chosen.shuffle(rng);
    chosen.truncate(((ratio * n as f64).round() as usize).min(n));
    chosen
        .into_iter()
        .map(|i| {
            let mut row = rows[i].clone();
            for &d in dims {
                let mut j = rng.random_range(0..n - 1);
                if j >= i {
                    j += 1;
                }
                row[d] = rows[j][d];
            }
            row
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Uniform};

    #[test]
    fn a_structure_before_any_discovery_survives_a_checkpoint() {
        let neutral = CausalStructure::neutral(3, 2);
        let back: CausalStructure = serde_json::from_value(serde_json::to_value(&neutral).unwrap()).unwrap();
        assert!(back.m_sr.iter().all(|m| m.is_nan()) && back.weights == neutral.weights && back.m_sr.len() == 3);
    }

    #[test]
    fn weights_average_one_and_follow_the_effect_on_r() {
        assert!(action_weights(&[0.0, 0.0, 0.0]).iter().all(|&v| v == 1.0));
        assert!(action_weights(&[0.003, 0.003]).iter().all(|&v| (v - 1.0).abs() < 1e-6));
        // (1 + m / mean) / 2 with mean 1.5: 1 + 2 / 3 and 1 - 2 / 3, halved; unit-free.
        for scale in [1.0, 1e-3] {
            let w = action_weights(&[2.0 * scale, 1.0 * scale, 0.0, 3.0 * scale]);
            let want = [(1.0 + 2.0 / 1.5) / 2.0, (1.0 + 1.0 / 1.5) / 2.0, 0.5, (1.0 + 3.0 / 1.5) / 2.0];
            for (got, want) in w.iter().zip(want) {
                assert!((*got as f64 - want).abs() < 1e-6, "{w:?}");
            }
            assert!((w.iter().sum::<f32>() - 4.0).abs() < 1e-5);
        }
    }

    #[test]
    fn discovery_finds_what_drives_the_reward() {
        // s0 -> r, a0 -> r with a strong effect, a1 -> r weakly; s1 and s2 are noise, s2 constant.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let u = Uniform::new(-1.0, 1.0).unwrap();
        let n = 4000;
        let mut cols: Vec<Vec<f64>> = (0..6).map(|_| Vec::with_capacity(n)).collect();
        for _ in 0..n {
            let (s0, s1, a0, a1): (f64, f64, f64, f64) =
                (u.sample(&mut rng), u.sample(&mut rng), u.sample(&mut rng), u.sample(&mut rng));
            let r = 1.5 * s0 + 2.0 * a0 + 0.3 * a1 + 0.1 * u.sample(&mut rng);
            for (c, v) in cols.iter_mut().zip([s0, s1, 0.5, a0, a1, r]) {
                c.push(v);
            }
        }
        let c = CausalStructure::discover(&cols, 3, 2, &CausalConfig::default()).unwrap();
        assert!((c.m_sr[0] - 1.5).abs() < 0.05 && c.m_sr[1] < 0.01 && c.m_sr[2] == 0.0, "{:?}", c.m_sr);
        assert_eq!(c.uncontrollable, vec![1, 2]);
        assert!((c.m_ar[0] - 2.0).abs() < 0.05 && (c.m_ar[1] - 0.3).abs() < 0.05, "{:?}", c.m_ar);
        assert!(c.weights[0] > c.weights[1]);
    }

    #[test]
    fn an_action_with_ten_times_the_effect_on_r_weighs_at_least_twice_as_much() {
        // r = s0 + 1.0 a0 + 0.1 a1 + noise, the actions uniform in [-1, 1] as SAC's are.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let u = Uniform::new(-1.0, 1.0).unwrap();
        let mut cols: Vec<Vec<f64>> = vec![Vec::new(); 5];
        for _ in 0..5000 {
            let (s0, s1, a0, a1): (f64, f64, f64, f64) =
                (u.sample(&mut rng), u.sample(&mut rng), u.sample(&mut rng), u.sample(&mut rng));
            let r = s0 + a0 + 0.1 * a1 + 0.05 * u.sample(&mut rng);
            for (c, v) in cols.iter_mut().zip([s0, s1, a0, a1, r]) {
                c.push(v);
            }
        }
        let c = CausalStructure::discover(&cols, 2, 2, &CausalConfig::default()).unwrap();
        let ratio = c.weights[0] / c.weights[1];
        assert!(ratio >= 2.0, "w = {:?} from M_ar = {:?}: ratio {ratio}", c.weights, c.m_ar);
        assert!((c.weights.iter().sum::<f32>() - 2.0).abs() < 1e-5, "the weights average 1");
    }

    #[test]
    fn counterfactual_rows_draw_a_partner_per_swapped_dimension() {
        // Row i is [i, 100 + i, 200 + i, 300 + i, 400 + i]; dimensions 1 and 2 are swapped.
        let rows: Vec<Vec<f32>> = (0..50).map(|i| (0..5).map(|d| (100 * d + i) as f32).collect()).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let made = counterfactual_rows(&rows, &[1, 2], 0.5, &mut rng);
        assert_eq!(made.len(), 25);
        let mut split = 0;
        for row in &made {
            let i = row[0] as usize;
            assert_eq!((row[3], row[4]), (rows[i][3], rows[i][4]), "a and r stay");
            let (p1, p2) = (row[1] as usize - 100, row[2] as usize - 200);
            assert!(p1 != i && p2 != i && p1 < 50 && p2 < 50, "each swapped value comes from another row");
            split += usize::from(p1 != p2);
        }
        // One partner per row would give p1 == p2 everywhere; fresh ones differ but by chance.
        assert!(split >= 20, "only {split} of 25 rows took their dimensions from two rows");
    }
}

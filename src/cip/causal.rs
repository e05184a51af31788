//! State-mode causal structure (CIP Sec. 4.1-4.2, Algorithm 1): DirectLiNGAM
//! on [s, a, r] from the local causal buffer gives B, hence
//!
//! - M_sr_i = |B[r, s_i]| and M_ar_j = |B[r, a_j]|;
//! - the causal action weights w = softmax(M_ar) * |A| (Sec. 4.2's reweighting), which weigh
//!   the entropies of Eq. 6-7 and the empowerment of Eq. 8 per action dimension;
//! - the uncontrollable set U = { i : M_sr_i < theta } (Eq. 4), whose dimensions are swapped
//!   between paired transitions for counterfactual augmentation. A fit in which no state
//!   dimension reaches the reward swaps nothing (it would replace whole states).

use candle_core::Tensor;

use super::augment::partners;
use super::config::CausalConfig;
use super::lingam;
use crate::error::Result;
use crate::linalg::std;

/// Serde for f64 vectors that may hold NaN (a structure before its first discovery): JSON
/// writes NaN as null, and null is read back as NaN.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        v.iter().map(|x| (!x.is_nan()).then_some(*x)).collect::<Vec<Option<f64>>>().serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<Option<f64>>::deserialize(d)?.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
    }
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CausalStructure {
    /// w_j per action dimension; their mean is 1.
    pub weights: Vec<f32>,
    /// U: the state dimensions with no effect on the reward.
    pub uncontrollable: Vec<usize>,
    #[serde(with = "nan_as_null")]
    pub m_sr: Vec<f64>,
    #[serde(with = "nan_as_null")]
    pub m_ar: Vec<f64>,
}

/// w = softmax(M_ar) * |A| (Sec. 4.2's reweighting of the actions).
pub fn action_weights(m_ar: &[f64]) -> Vec<f32> {
    let max = m_ar.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = m_ar.iter().map(|m| (m - max).exp()).collect();
    let total: f64 = e.iter().sum();
    e.iter().map(|v| (v / total * m_ar.len() as f64) as f32).collect()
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
/// rows, round(ratio n) chosen at random are copied with the state dimensions `dims` taken
/// from another row drawn at random ([`partners`]); a and r stay.
pub fn counterfactual_rows<'a>(
    rows: impl Iterator<Item = &'a Vec<f32>>,
    dims: &[usize],
    ratio: f64,
    rng: &mut impl rand::Rng,
) -> Vec<Vec<f32>> {
    let all: Vec<&Vec<f32>> = rows.collect();
    let partner = partners(all.len(), ratio, rng);
    let mut out = Vec::new();
    for (i, &p) in partner.iter().enumerate() {
        if p as usize != i {
            let mut row = all[i].clone();
            for &d in dims {
                row[d] = all[p as usize][d];
            }
            out.push(row);
        }
    }
    out
}

/// Counterfactual transitions (Sec. 4.1, over the set U of Eq. 4): rows `i` with `partner[i] != i` take the dimensions
/// `dims` of s and of s' from row `partner[i]`; nothing else changes.
pub fn swap_dims(s: &Tensor, s_next: &Tensor, partner: &[u32], dims: &[usize]) -> Result<(Tensor, Tensor)> {
    let (rows, width) = s.dims2()?;
    let mut mask = vec![0f32; rows * width];
    for (i, &p) in partner.iter().enumerate() {
        if p as usize != i {
            for &d in dims {
                mask[i * width + d] = 1.0;
            }
        }
    }
    let mask = Tensor::from_vec(mask, (rows, width), s.device())?;
    let keep = (mask.ones_like()? - &mask)?;
    let idx = Tensor::new(partner, s.device())?;
    let mix = |x: &Tensor| -> Result<Tensor> { Ok(((x * &keep)? + (x.index_select(&idx, 0)? * &mask)?)?) };
    Ok((mix(s)?, mix(s_next)?))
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
    fn weights_are_a_scaled_softmax_that_averages_one() {
        let w = action_weights(&[0.0, 0.0, 0.0]);
        assert!(w.iter().all(|&v| (v - 1.0).abs() < 1e-6));
        let w = action_weights(&[2.0, 0.0]);
        let e = 2f64.exp();
        assert!((w[0] as f64 - 2.0 * e / (e + 1.0)).abs() < 1e-6 && (w.iter().sum::<f32>() - 2.0).abs() < 1e-6);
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
    fn counterfactual_rows_take_only_the_swapped_state_dimensions_from_another_row() {
        let rows: Vec<Vec<f32>> =
            (0..10).map(|i| vec![i as f32, 100.0 + i as f32, 200.0 + i as f32, 300.0 + i as f32]).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let made = counterfactual_rows(rows.iter(), &[1], 0.5, &mut rng);
        assert_eq!(made.len(), 5);
        for row in &made {
            let i = row[0] as usize;
            assert_eq!((row[2], row[3]), (rows[i][2], rows[i][3]), "a and r stay");
            assert!(row[1] != rows[i][1] && rows.iter().any(|r| r[1] == row[1]), "dimension 1 comes from another row");
        }
    }

    #[test]
    fn a_swap_changes_only_the_uncontrollable_dimensions_of_s_and_s_next() {
        let s = Tensor::new(&[[1f32, 2.0, 3.0], [4.0, 5.0, 6.0]], &candle_core::Device::Cpu).unwrap();
        let s1 = (&s + 10.0).unwrap();
        let (a, b) = swap_dims(&s, &s1, &[1, 1], &[0, 2]).unwrap();
        assert_eq!(a.to_vec2::<f32>().unwrap(), vec![vec![4.0, 2.0, 6.0], vec![4.0, 5.0, 6.0]]);
        assert_eq!(b.to_vec2::<f32>().unwrap(), vec![vec![14.0, 12.0, 16.0], vec![14.0, 15.0, 16.0]]);
    }
}

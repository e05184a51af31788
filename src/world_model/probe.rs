//! The identifiability probe (DESIGN 3.6): how much of each ground-truth factor group each
//! latent block explains, as the held-out R^2 of a ridge regression from the block's
//! posterior features [h, E z] to the group's variables.

use std::collections::BTreeMap;

use crate::linalg::cholesky_solve;

/// The held-out R^2 of one (block, group): per variable of the group (None where the
/// variable does not vary), and their mean over the varying ones.
#[derive(Debug, Clone, PartialEq)]
pub struct R2 {
    pub mean: f64,
    pub per_variable: Vec<Option<f64>>,
}

/// R^2 of each (block, group): `table[block][group]`.
pub type R2Table = BTreeMap<String, BTreeMap<String, R2>>;

/// Ridge regression on standardised inputs and targets, fitted on `train` rows.
pub struct Ridge {
    x_mean: Vec<f64>,
    x_std: Vec<f64>,
    y_mean: Vec<f64>,
    /// (d_x, d_y), row-major.
    w: Vec<f64>,
    dx: usize,
    dy: usize,
}

fn column_stats(rows: &[Vec<f64>]) -> (Vec<f64>, Vec<f64>) {
    let d = rows[0].len();
    let n = rows.len() as f64;
    let mean: Vec<f64> = (0..d).map(|j| rows.iter().map(|r| r[j]).sum::<f64>() / n).collect();
    let std = (0..d).map(|j| (rows.iter().map(|r| (r[j] - mean[j]).powi(2)).sum::<f64>() / n).sqrt().max(1e-8)).collect();
    (mean, std)
}

impl Ridge {
    pub fn fit(x: &[Vec<f64>], y: &[Vec<f64>], lambda: f64) -> Ridge {
        let (dx, dy, n) = (x[0].len(), y[0].len(), x.len());
        let (x_mean, x_std) = column_stats(x);
        let (y_mean, _) = column_stats(y);
        let xs: Vec<Vec<f64>> = x.iter().map(|r| r.iter().enumerate().map(|(j, v)| (v - x_mean[j]) / x_std[j]).collect()).collect();
        let mut a = vec![0f64; dx * dx];
        let mut b = vec![0f64; dx * dy];
        for (r, t) in xs.iter().zip(y) {
            for i in 0..dx {
                for j in 0..dx {
                    a[i * dx + j] += r[i] * r[j];
                }
                for c in 0..dy {
                    b[i * dy + c] += r[i] * (t[c] - y_mean[c]);
                }
            }
        }
        for i in 0..dx {
            a[i * dx + i] += lambda * n as f64;
        }
        Ridge { w: cholesky_solve(&a, dx, &b, dy), x_mean, x_std, y_mean, dx, dy }
    }

    pub fn predict(&self, x: &[f64]) -> Vec<f64> {
        (0..self.dy).map(|c| self.y_mean[c] + (0..self.dx).map(|i| (x[i] - self.x_mean[i]) / self.x_std[i] * self.w[i * self.dy + c]).sum::<f64>()).collect()
    }

    /// R^2 on (x, y) per target dimension, and averaged over the dimensions that vary.
    pub fn r2(&self, x: &[Vec<f64>], y: &[Vec<f64>]) -> R2 {
        let (mean, std) = column_stats(y);
        let preds: Vec<Vec<f64>> = x.iter().map(|r| self.predict(r)).collect();
        let per_variable: Vec<Option<f64>> = (0..self.dy)
            .map(|c| {
                (std[c] > 1e-6).then(|| {
                    let res: f64 = preds.iter().zip(y).map(|(p, t)| (t[c] - p[c]).powi(2)).sum();
                    let tot: f64 = y.iter().map(|t| (t[c] - mean[c]).powi(2)).sum();
                    1.0 - res / tot
                })
            })
            .collect();
        let varying: Vec<f64> = per_variable.iter().flatten().copied().collect();
        let mean = if varying.is_empty() { 0.0 } else { varying.iter().sum::<f64>() / varying.len() as f64 };
        R2 { mean, per_variable }
    }
}

/// Ridge penalties tried; the one with the best R^2 on the last fifth of the training rows
/// is refitted on all of them.
const LAMBDAS: [f64; 5] = [1e-4, 1e-3, 1e-2, 1e-1, 1.0];

fn fit_selected(x: &[Vec<f64>], y: &[Vec<f64>]) -> Ridge {
    let cut = x.len() * 4 / 5;
    let best = LAMBDAS
        .iter()
        .map(|&l| (Ridge::fit(&x[..cut], &y[..cut], l).r2(&x[cut..], &y[cut..]).mean, l))
        .fold((f64::NEG_INFINITY, LAMBDAS[0]), |a, b| if b.0 > a.0 { b } else { a })
        .1;
    Ridge::fit(x, y, best)
}

/// Held-out R^2 of every (block, group). `features[block]` and `factors[group]` hold one
/// row per time step; `is_train[i]` says which rows fit the regression (its penalty chosen
/// on a validation part of them); the others score it.
pub fn r2_table(features: &BTreeMap<String, Vec<Vec<f64>>>, factors: &BTreeMap<String, Vec<Vec<f64>>>, is_train: &[bool]) -> R2Table {
    let split = |rows: &Vec<Vec<f64>>| -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let train = rows.iter().zip(is_train).filter(|(_, &t)| t).map(|(r, _)| r.clone()).collect();
        let test = rows.iter().zip(is_train).filter(|(_, &t)| !t).map(|(r, _)| r.clone()).collect();
        (train, test)
    };
    features
        .iter()
        .map(|(block, x)| {
            let (x_train, x_test) = split(x);
            let row = factors
                .iter()
                .map(|(group, y)| {
                    let (y_train, y_test) = split(y);
                    (group.clone(), fit_selected(&x_train, &y_train).r2(&x_test, &y_test))
                })
                .collect();
            (block.clone(), row)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn ridge_recovers_a_linear_map_and_scores_noise_near_zero() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let x: Vec<Vec<f64>> = (0..400).map(|_| (0..3).map(|_| rng.random_range(-1.0..1.0)).collect()).collect();
        let linear: Vec<Vec<f64>> = x.iter().map(|r| vec![2.0 * r[0] - r[2] + 0.5, r[1]]).collect();
        let noise: Vec<Vec<f64>> = (0..400).map(|_| vec![rng.random_range(-1.0..1.0)]).collect();
        let train: Vec<bool> = (0..400).map(|i| i < 300).collect();
        let t = r2_table(&[("block".to_string(), x)].into(), &[("linear".to_string(), linear), ("noise".to_string(), noise)].into(), &train);
        assert!(t["block"]["linear"].mean > 0.999, "{t:?}");
        assert!(t["block"]["linear"].per_variable.iter().all(|r| r.unwrap() > 0.999), "{t:?}");
        assert!(t["block"]["noise"].mean.abs() < 0.1, "{t:?}");
    }
}

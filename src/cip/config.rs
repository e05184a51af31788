//! CIP settings for pixel mode: keys under `[cip]`.

use crate::keys::documented;
use serde::{Deserialize, Serialize};

/// How pixel mode estimates the empowerment E_t of Eq. 5-8, with s_t+1 imagined after the
/// actor's own action. State mode always takes Eq. 8's sampled form with Algorithm 1's phi_c
/// (`agent::sac`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EmpowermentEstimate {
    /// Eq. 8 sampled: E_t = log q(a_t | s_t, s_t+1) - log pi(a_t | s_t), a_t ~ pi(. | s_t).
    Sampled,
    /// Eq. 5 as written: E_t = H(pi(. | s_t)) - H(q(. | s_t, s_t+1)), each entropy on its own;
    /// it joins the imagined reward and reaches the actor through s_t+1 as well.
    Entropies,
}

/// A choice: any of its values.
impl crate::keys::InRange for EmpowermentEstimate {}

documented! {
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    pub struct CipConfig {
        /// Counterfactual augmentation (CIP Sec. 4.1): swapped copies join the local causal
        /// buffer D_c (state mode) or the imagination start states (pixel mode); `false` is the
        /// "w/o Aug" ablation. Pixel mode swaps the an and nn blocks of start states; state mode
        /// adds rows whose uncontrollable dimensions each come from another row to D_c, from
        /// which M^{a->r} is learned again (Algorithm 1, Steps 1-2), while SAC's batches stay
        /// real (Step 3).
        pub augment: bool [Any],
        /// Fraction of imagination start states (pixel) or of the local causal buffer's rows
        /// (state) that get a counterfactual copy.
        pub aug_ratio: f64 [Unit],
        /// Causal action empowerment (CIP Sec. 4.2); `false` is the "w/o Emp" ablation.
        pub empowerment: bool [Any],
        /// alpha of the empowered reward r + alpha E (Eq. 9).
        pub alpha: f64 [NonNegative],
        /// Pixel mode: how E is estimated.
        pub empowerment_estimate: EmpowermentEstimate [Any],
        /// The actor and value read s^r only ("w/i Cs" in the CIP appendix).
        pub mask_instead: bool [Any],
        /// Pixel mode: hidden layers of the inverse dynamics model q(a | s, s').
        pub inverse_hidden: Vec<usize> [Widths],
        /// Pixel mode: Adam learning rate of q.
        pub inverse_lr: f64 [Positive],
        /// Pixel mode: Adam steps of q per agent update, all on that update's real transitions.
        /// A CPU-scale run makes a few hundred updates; with one step each, q never learns to
        /// read a_t from (s_t, s_t+1), and E_t then only pulls pi toward the replay's actions.
        pub inverse_updates: usize [AtLeast(1.0)],
        /// Pixel mode: smallest std of the inverse model's Gaussian over continuous actions. log
        /// q, and so E_t, is at most -log(min_std) - 0.92 per action dimension.
        pub inverse_min_std: f64 [Positive],
    }
}

impl Default for CipConfig {
    fn default() -> Self {
        CipConfig {
            augment: true,
            aug_ratio: 0.5,
            empowerment: true,
            alpha: 0.2,
            empowerment_estimate: EmpowermentEstimate::Sampled,
            mask_instead: false,
            inverse_hidden: vec![256, 256],
            inverse_lr: 3e-4,
            inverse_updates: 1,
            inverse_min_std: 1e-3,
        }
    }
}

documented! {
    /// State-mode causal discovery: keys under `[causal]`.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    pub struct CausalConfig {
        /// Transitions in the local FIFO buffer DirectLiNGAM reads.
        pub sample_size: usize [AtLeast(1.0)],
        /// Env steps between two discoveries.
        pub interval: usize [AtLeast(1.0)],
        /// State dimension i is uncontrollable (swapped) when |B[r, s_i]| < theta (Eq. 4).
        pub theta: f64 [NonNegative],
        /// Fit with the prior knowledge that the reward causes none of s and a (it comes last
        /// in the causal order). Without it the order may put r upstream of the state, which
        /// zeroes B[r, s] and swaps the very dimensions the reward is made of.
        pub reward_sink: bool [Any],
    }
}

impl Default for CausalConfig {
    fn default() -> Self {
        CausalConfig { sample_size: 10_000, interval: 10_000, theta: 0.01, reward_sink: true }
    }
}

//! Counterfactual data augmentation in pixel mode (CIP Sec. 4.1).
//!
//! The uncontrollable, reward-irrelevant set U is the latent blocks `an` and `nn`, as the CIP
//! appendix does for pixels. For a fraction `ratio` of the rows of a batch of states, the
//! (h, z) of those blocks are replaced by the ones of another row drawn from the batch. The
//! reward-relevant blocks never read them (the transition table of `world_model::rssm`), so imagined rewards are unchanged
//! while the policy's inputs vary.

use candle_core::{Result, Tensor};
use rand::seq::SliceRandom;
use rand::Rng;

use crate::world_model::config::{Block, REWARD_IRRELEVANT};
use crate::world_model::rssm::{Rssm, State};

/// The blocks that augmentation swaps.
pub const SWAPPED: &[Block] = REWARD_IRRELEVANT;

/// For each of `n` rows, the row whose swapped blocks it takes: itself, or for
/// round(ratio * n) rows chosen at random, another row drawn at random.
pub fn partners(n: usize, ratio: f64, rng: &mut impl Rng) -> Vec<u32> {
    let mut partner: Vec<u32> = (0..n as u32).collect();
    if n < 2 {
        return partner;
    }
    let mut rows: Vec<usize> = (0..n).collect();
    rows.shuffle(rng);
    for &i in rows.iter().take(((ratio * n as f64).round() as usize).min(n)) {
        let mut j = rng.random_range(0..n - 1);
        if j >= i {
            j += 1;
        }
        partner[i] = j as u32;
    }
    partner
}

/// `state` with the (h, z) of `blocks` taken from row `partner[i]` for every row i.
pub fn swap_blocks(rssm: &Rssm, state: &State, partner: &[u32], blocks: &[Block]) -> Result<State> {
    let idx = Tensor::new(partner, state.h[0].device())?;
    let mut out = state.clone();
    for &b in blocks {
        if let Some(j) = rssm.slot(b) {
            out.h[j] = state.h[j].index_select(&idx, 0)?;
            out.z[j] = state.z[j].index_select(&idx, 0)?;
        }
    }
    Ok(out)
}

/// The counterfactual batch: a fraction `ratio` of the rows get another row's an and nn.
pub fn counterfactual(rssm: &Rssm, state: &State, ratio: f64, rng: &mut impl Rng) -> Result<State> {
    let n = state.h[0].dim(0)?;
    swap_blocks(rssm, state, &partners(n, ratio, rng), SWAPPED)
}

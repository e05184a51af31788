//! The CIP layer: counterfactual swaps leave imagined rewards exactly unchanged, empowerment
//! by hand, and an inverse dynamics model that learns.

use candle_core::{DType, Device, Module, Tensor};
use ifactor_cip::cip::augment::{counterfactual, partners, SWAPPED};
use ifactor_cip::cip::empowerment::{empowered_reward, empowerment, weighted_empowerment, InverseDynamics};
use ifactor_cip::encoder::pixel::PixelConfig;
use ifactor_cip::nn::dist::Target;
use ifactor_cip::nn::noise::Noise;
use ifactor_cip::nn::optim::{Adam, AdamConfig};
use ifactor_cip::nn::params::Params;
use ifactor_cip::world_model::config::REWARD_RELEVANT;
use ifactor_cip::world_model::config::{Block, WorldModelConfig};
use ifactor_cip::world_model::model::WorldModel;
use ifactor_cip::world_model::rssm::{State, Transition};
use rand::SeedableRng;

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect()
}

#[test]
fn swapping_the_irrelevant_blocks_leaves_imagined_rewards_and_continuation_unchanged() {
    let mut cfg =
        WorldModelConfig { continuation: true, hidden: 32, head_hidden: vec![32], vis_frames: 0, ..Default::default() };
    cfg.pixels = PixelConfig { depth: 4, ..PixelConfig::default() };
    let params = Params::new(0);
    let model = WorldModel::new(params.builder(&Device::Cpu), &cfg, 2, false).unwrap();
    let rssm = &model.rssm;
    // Start states: posteriors of random frames.
    let mut noise = Noise::new(1);
    let obs =
        (noise.uniform(&(6, 3, 64, 64, 3).into(), &Device::Cpu).unwrap() * 255.0).unwrap().to_dtype(DType::U8).unwrap();
    let acts = noise.normal(&(6, 3, 2).into(), &Device::Cpu).unwrap();
    let rollout = model.observe(&obs, &acts, &mut noise).unwrap().rollout;
    let start = rollout.states.last().unwrap().clone();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let swapped = counterfactual(rssm, &start, 0.5, &mut rng).unwrap();
    let j = rssm.slot(Block::Nn).unwrap();
    assert_ne!(bits(&start.z[j]), bits(&swapped.z[j]), "the swap changed the nn block");
    let actions: Vec<Tensor> = (0..5).map(|_| noise.normal(&(6, 2).into(), &Device::Cpu).unwrap()).collect();
    // Block by block (the CPU's step) and fused (a GPU's), each on its own.
    for step in [Transition::Blocks(rssm), Transition::Fused(rssm.fused().unwrap())] {
        swapped_rollouts_agree(&step, &model, &actions, &start, &swapped);
    }
}

/// Imagined rewards and continuations from `start` and its swapped copy are bit-identical,
/// and so are the reward-relevant blocks; an differs.
fn swapped_rollouts_agree(step: &Transition, model: &WorldModel, actions: &[Tensor], start: &State, swapped: &State) {
    let rssm = &model.rssm;
    let imagine = |s0: State| {
        let mut noise = Noise::new(9);
        let mut s = s0;
        let mut out = Vec::new();
        for a in actions {
            s = step.imagine(&s, a, &mut noise).unwrap();
            let sr = rssm.feature(&s, REWARD_RELEVANT).unwrap().unwrap();
            out.push((
                bits(&model.reward.forward(&sr).unwrap()),
                bits(&model.cont.as_ref().unwrap().forward(&sr).unwrap()),
            ));
        }
        (out, s)
    };
    let (original, end_a) = imagine(start.clone());
    let (counterfactual_run, end_b) = imagine(swapped.clone());
    assert_eq!(original, counterfactual_run, "imagined rewards and continuation must be exactly unchanged");
    for b in [Block::Ar, Block::Nr] {
        let j = rssm.slot(b).unwrap();
        assert_eq!(bits(&end_a.z[j]), bits(&end_b.z[j]));
    }
    assert_ne!(bits(&end_a.z[rssm.slot(Block::An).unwrap()]), bits(&end_b.z[rssm.slot(Block::An).unwrap()]));
}

#[test]
fn partners_swap_the_requested_fraction_with_other_rows() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let p = partners(100, 0.5, &mut rng);
    let moved: Vec<usize> = (0..100).filter(|&i| p[i] as usize != i).collect();
    assert_eq!(moved.len(), 50);
    assert!(partners(100, 0.0, &mut rng).iter().enumerate().all(|(i, &j)| i == j as usize));
    assert_eq!(SWAPPED, &[Block::An, Block::Nn]);
}

#[test]
fn empowerment_matches_a_hand_computation() {
    let t = |v: &[f32]| Tensor::new(v, &Device::Cpu).unwrap();
    // q(a|s,s') = 0.7, 0.2 and pi(a|s) = 0.5, 0.4 for two transitions.
    let e = empowerment(&t(&[0.7f32.ln(), 0.2f32.ln()]), &t(&[0.5f32.ln(), 0.4f32.ln()])).unwrap();
    let r = empowered_reward(&t(&[1.0, 0.0]), &e, 0.2).unwrap().to_vec1::<f32>().unwrap();
    assert!((r[0] - (1.0 + 0.2 * (0.7f32 / 0.5).ln())).abs() < 1e-6);
    assert!((r[1] - 0.2 * (0.2f32 / 0.4).ln()).abs() < 1e-6);
    // Weighted per dimension: w = (1.5, 0.5).
    let lq = Tensor::new(&[[0.9f32.ln(), 0.1f32.ln()]], &Device::Cpu).unwrap();
    let lp = Tensor::new(&[[0.3f32.ln(), 0.6f32.ln()]], &Device::Cpu).unwrap();
    let w = weighted_empowerment(&lq, &lp, &t(&[1.5, 0.5])).unwrap().to_vec1::<f32>().unwrap()[0];
    assert!((w - (1.5 * 3f32.ln() + 0.5 * (0.1f32 / 0.6).ln())).abs() < 1e-5, "{w}");
}

#[test]
fn the_inverse_model_learns_actions_from_transitions() {
    // s' = s + A a with a random 4x2 map A: the action is recoverable from (s, s').
    let mut noise = Noise::new(3);
    let map = noise.normal(&(2, 4).into(), &Device::Cpu).unwrap();
    let batch = |noise: &mut Noise| {
        let s = noise.normal(&(256, 4).into(), &Device::Cpu).unwrap();
        let a = noise.normal(&(256, 2).into(), &Device::Cpu).unwrap().tanh().unwrap();
        let s_next = (&s + a.matmul(&map).unwrap()).unwrap();
        (s, a, s_next)
    };
    let params = Params::new(4);
    let inv = InverseDynamics::new(params.builder(&Device::Cpu), 4, Target::Gaussian(2), &[64, 64], 1e-3).unwrap();
    let mut opt = Adam::new(params.vars(), AdamConfig { lr: 3e-3, ..Default::default() }).unwrap();
    let (s, a, s1) = batch(&mut noise);
    let first = inv.loss(&s, &s1, &a).unwrap().to_scalar::<f32>().unwrap();
    for _ in 0..600 {
        let (s, a, s1) = batch(&mut noise);
        opt.step(&inv.loss(&s, &s1, &a).unwrap().backward().unwrap()).unwrap();
    }
    let last = inv.loss(&s, &s1, &a).unwrap().to_scalar::<f32>().unwrap();
    assert!(last < first - 1.0, "loss {first} -> {last}");
    // Better than chance: the true action is far likelier under q than another row's action.
    let shuffled = a
        .index_select(&Tensor::from_vec((0..256u32).rev().collect::<Vec<_>>(), 256, &Device::Cpu).unwrap(), 0)
        .unwrap();
    let mean_log_q = |a: &Tensor| inv.log_prob(&s, &s1, a).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
    let margin = mean_log_q(&a) - mean_log_q(&shuffled);
    assert!(margin > 2.0, "log q of the true actions exceeds that of shuffled ones by only {margin} nats");
}

use candle_core::{Device, Module, Tensor};
use ifactor_cip::train::noise::Noise;
use ifactor_cip::train::pixel_run::PixelLearner;
use ifactor_cip::train::replay::SequenceReplay;
use ifactor_cip::world_model::rssm::{State, REWARD_RELEVANT};
use ifactor_cip::env::VecEnv;
use rand::SeedableRng;

fn main() {
    let run = std::path::PathBuf::from(std::env::args().nth(1).unwrap());
    let cfg = ifactor_cip::train::probe_run::run_config(&run).unwrap();
    let env = ifactor_cip::env::python::PyVecEnv::new(&cfg.env.task, 2, &cfg.env_options().unwrap()).unwrap();
    let spec = env.spec().clone();
    let learner = PixelLearner::new(&cfg, &spec, 0, &Device::Cpu).unwrap();
    let dir = ifactor_cip::train::checkpoint::latest(&run).unwrap();
    learner.restore_weights(&dir).unwrap();
    let step = ifactor_cip::train::checkpoint::read_state(&dir).unwrap()["env_steps"].as_u64().unwrap();
    let replay = SequenceReplay::load(&run.join(format!("checkpoints/replay_{step:010}.safetensors")), &spec.obs_shape, 2).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let batch = replay.sample(32, 12, &mut rng, &Device::Cpu).unwrap();
    let mut noise = Noise::new(0);
    let wm = &learner.wm.model;
    let (_, _, rollout) = wm.observe(&batch.obs, &batch.prev_actions, &mut noise).unwrap();
    let start = State::cat(&rollout.states).unwrap().detach();
    let n = start.h[0].dim(0).unwrap();
    let l = Tensor::new(&[1f32, 0.0], &Device::Cpu).unwrap().unsqueeze(0).unwrap().repeat((n, 1)).unwrap();
    let r_ = Tensor::new(&[0f32, 1.0], &Device::Cpu).unwrap().unsqueeze(0).unwrap().repeat((n, 1)).unwrap();
    for name in ["left", "right", "alternate", "random"] {
        let mut s = start.clone();
        let mut alive = Tensor::ones(n, candle_core::DType::F32, &Device::Cpu).unwrap();
        let mut tot = 0f32;
        for t in 0..15 {
            let act = match name { "left" => l.clone(), "right" => r_.clone(), "alternate" => if t % 2 == 0 { l.clone() } else { r_.clone() }, _ => { let u = noise.uniform(&(n, 1).into(), &Device::Cpu).unwrap().ge(0.5).unwrap().to_dtype(candle_core::DType::F32).unwrap(); Tensor::cat(&[&u, &(u.neg().unwrap() + 1.0).unwrap()], 1).unwrap() } };
            s = wm.rssm.imagine(&s, &act, &mut noise).unwrap();
            let sr = wm.rssm.feature(&s, REWARD_RELEVANT).unwrap().unwrap();
            let c = ifactor_cip::nn::sigmoid(&wm.cont.as_ref().unwrap().forward(&sr).unwrap().squeeze(1).unwrap()).unwrap();
            let r = wm.reward.forward(&sr).unwrap().squeeze(1).unwrap();
            tot += (&r * &alive).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
            alive = (&alive * &c).unwrap();
            if t % 3 == 2 { print!("{name} t={t} alive={:.3} ", alive.mean_all().unwrap().to_scalar::<f32>().unwrap()); }
        }
        println!("| {name}: expected reward over 15 steps {tot:.2}");
    }
    // Real data: how often does a window end terminal? and correlation of cont pred.
    let cont = batch.cont.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    println!("terminal frames in batch: {}", cont.iter().filter(|&&c| c == 0.0).count());
}

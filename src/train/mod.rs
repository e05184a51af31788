//! Training utilities shared by the world model, the actor-critic and SAC.

pub mod causal_log;
pub mod checkpoint;
pub mod collect;
pub mod curve_page;
pub mod eval_run;
pub mod evaluate;
pub mod faults;
pub mod files;
pub mod pixel_run;
pub mod plots;
pub mod replay;
pub mod row;
pub mod run_dir;
pub mod run_state;
pub mod seeds;
pub mod signals;
pub mod state_run;
pub mod tensorboard;
pub mod timing;
pub mod transition_replay;

//! Training utilities shared by the world model, the actor-critic and SAC.

pub mod noise;
pub mod optim;
pub mod params;
pub mod replay;

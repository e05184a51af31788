//! The agents: actor-critic in imagination (pixel mode) and SAC (state mode). So far, the
//! action distributions and the lambda-returns they learn from.

pub mod policy;
pub mod returns;

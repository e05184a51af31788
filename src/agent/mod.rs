//! The agents: actor-critic in imagination (pixel mode) and SAC (state mode). So far, the
//! action distributions both use.

pub mod policy;

//! Causal Information Prioritization (CIP paper, Section 4): causal discovery for the
//! state-vector mode, counterfactual augmentation and causal action empowerment.

pub mod lingam;

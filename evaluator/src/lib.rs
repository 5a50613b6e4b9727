//! The evaluator's analyses, usable as a library: statistics for paired seed comparisons
//! ([`stats`]), the KSG mutual-information estimator ([`mi`]), linear probes with episode-grouped
//! cross-validation ([`probe`]), disentanglement metrics — MIG, DCI, SAP — against ground-truth
//! factors ([`disentangle`]), and the spectral geometry of a latent matrix — effective rank,
//! participation ratio, condition number ([`geometry`]). Everything is a pure function of arrays;
//! the simulation and the policies are the callers' business.

pub mod disentangle;
pub mod geometry;
pub mod mi;
pub mod mlp_probe;
pub mod probe;
pub mod stats;

//! The evaluator's analyses, usable as a library: statistics for paired seed comparisons
//! ([`stats`]), the KSG mutual-information estimator ([`mi`]), linear probes with episode-grouped
//! cross-validation ([`probe`]). Everything is a pure function of arrays; the simulation and the
//! policies are the callers' business.

pub mod mi;
pub mod probe;
pub mod stats;

//! Evaluation. The protocols: the walking criterion and "walks under randomization"
//! ([`walking`], on the settings of [`protocol`]), the suite of OOD sweeps, push recovery and
//! representation analyses ([`suite`], with its figures), and the evaluator service that runs
//! them on every announced checkpoint ([`service`]); the aggregation of suites over models and
//! seeds into tables, seed-paired tests and the 2×2 factorial ([`report`]).
//!
//! The analyses they use, usable on their own: statistics for paired seed comparisons
//! ([`stats`]), the KSG mutual-information estimator ([`mi`]), linear probes with episode-grouped
//! cross-validation ([`probe`]), disentanglement metrics — MIG, DCI, SAP — against ground-truth
//! factors ([`disentangle`]), and the spectral geometry of a latent matrix — effective rank,
//! participation ratio, condition number ([`geometry`]). Each analysis is a pure function of
//! arrays.

pub mod disentangle;
pub mod geometry;
pub mod mi;
pub mod mlp_probe;
pub mod probe;
pub mod protocol;
pub mod report;
pub mod service;
pub mod stats;
pub mod suite;
pub mod walking;

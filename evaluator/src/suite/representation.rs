//! Representation analyses: what a policy's code (DynaMITE's z, pooled features, LSTM states)
//! holds about the dynamics: probes, mutual information, disentanglement and geometry, each
//! figure against its permutation null. Interventions on the code are in `interventions`.

use std::collections::BTreeMap;
use std::path::Path;

use actor::CheckpointDriver;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use sim::{SimConfig, VecEnv};

/// The representation suite's result (`suite.json`'s `representation`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RepresentationResult {
    /// The analyses.
    Analysed(Box<Representation>),
    /// Why there was nothing to analyse.
    Skipped(Skipped),
}

impl RepresentationResult {
    /// The analyses, unless skipped.
    pub fn analysed(&self) -> Option<&Representation> {
        match self {
            Self::Analysed(r) => Some(r),
            Self::Skipped(_) => None,
        }
    }
}

/// A part of the suite that did not apply to the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    /// Why.
    pub skipped: String,
}

/// The analyses of a collected representation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Representation {
    /// Samples collected (envs x steps).
    pub samples: usize,
    /// Episodes among them (independent factor draws).
    pub episodes: usize,
    /// Width of the representation.
    pub dim: usize,
    /// Forced-reset period, control steps.
    pub window_steps: usize,
    /// Permutations behind each null.
    pub permutations: usize,
    /// Per varying factor target.
    pub targets: Vec<TargetResult>,
    /// Disentanglement over the varying targets (`None` without a varying target or a split).
    pub disentanglement: Option<Disentanglement>,
    /// Pearson correlation of each latent dimension with each varying target.
    pub latent_target_correlation: Correlation,
    /// Geometry of the representation.
    pub geometry: GeometryReport,
    /// The collected samples' file, beside the result.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub collection: Option<String>,
}

/// The probes and mutual information of one factor target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetResult {
    /// Factor target name.
    pub target: String,
    /// Ridge probe R² (5 folds grouped by episode).
    #[serde(with = "spec::json::nan_as_null")]
    pub ridge_r2: f64,
    /// The ridge penalty chosen in each fold.
    pub ridge_alphas: Vec<f64>,
    /// MLP probe R².
    #[serde(with = "spec::json::nan_as_null")]
    pub mlp_r2: f64,
    /// KSG mutual information of the best single dimension, nats (episode level).
    #[serde(with = "spec::json::nan_as_null")]
    pub ksg_mi_best_dim_nats: f64,
    /// KSG mutual information of the whole code, nats (episode level).
    pub ksg_mi_joint_nats: Option<f64>,
    /// Each figure against its permutation null.
    pub null: TargetNulls,
}

/// The permutation nulls of a [`TargetResult`]'s figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetNulls {
    /// Of the ridge R².
    pub ridge_r2: NullTest,
    /// Of the best dimension's MI.
    pub ksg_mi_best_dim_nats: NullTest,
    /// Of the joint MI.
    pub ksg_mi_joint_nats: Option<NullTest>,
}

/// A figure against its permutation null.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NullTest {
    /// The figure.
    #[serde(with = "spec::json::nan_as_null")]
    pub observed: f64,
    /// Mean of the finite null figures.
    pub null_mean: Option<f64>,
    /// Their 95th percentile.
    pub null_q95: Option<f64>,
    /// (1 + #null >= observed) / (1 + #null).
    pub p: f64,
}

/// MIG (episode level), DCI and SAP.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Disentanglement {
    /// Mutual information gap.
    #[serde(with = "spec::json::nan_as_null")]
    pub mig: f64,
    /// Episodes behind it.
    pub mig_episodes: usize,
    /// Its permutation null.
    pub mig_null: NullTest,
    /// DCI disentanglement.
    #[serde(with = "spec::json::nan_as_null")]
    pub dci_disentanglement: f64,
    /// DCI completeness.
    #[serde(with = "spec::json::nan_as_null")]
    pub dci_completeness: f64,
    /// DCI informativeness.
    #[serde(with = "spec::json::nan_as_null")]
    pub dci_informativeness: f64,
    /// Separated attribute predictability.
    #[serde(with = "spec::json::nan_as_null")]
    pub sap: f64,
}

/// Correlations of latent dimensions with factor targets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Correlation {
    /// Row names (the varying targets).
    pub targets: Vec<String>,
    /// Targets x dimensions.
    pub matrix: Vec<Vec<f64>>,
}

/// The geometry figures reported.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GeometryReport {
    /// exp(entropy of the normalized singular values).
    #[serde(with = "spec::json::nan_as_null")]
    pub effective_rank: f64,
    /// The study's (Σσ)²/Σσ².
    #[serde(with = "spec::json::nan_as_null")]
    pub study_rank_ratio: f64,
    /// Participation ratio of the eigenvalues.
    #[serde(with = "spec::json::nan_as_null")]
    pub participation_ratio: f64,
    /// Largest over smallest singular value.
    #[serde(with = "spec::json::nan_as_null")]
    pub condition_number: f64,
}

/// A sample's episode id is `env * EPISODE_ID_STRIDE + that env's episode counter`: one u64
/// that names the episode for the grouped folds, and splits back into its two parts.
const EPISODE_ID_STRIDE: u64 = 1_000_000;

/// Pearson correlation of latent dimension `j` of `z` (`n × dim`) with `y`.
fn pearson(z: &[f64], dim: usize, j: usize, y: &[f64]) -> f64 {
    let n = y.len() as f64;
    let x: Vec<f64> = (0..y.len()).map(|i| z[i * dim + j]).collect();
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let cov: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let (vx, vy): (f64, f64) = (
        x.iter().map(|a| (a - mx).powi(2)).sum(),
        y.iter().map(|b| (b - my).powi(2)).sum(),
    );
    if vx > 0.0 && vy > 0.0 {
        cov / (vx * vy).sqrt()
    } else {
        0.0
    }
}

/// Writes the collected samples as safetensors, for analyses beyond this suite: `latent`
/// (f32, samples x dim), `factors` (f32, samples x targets: the sim's normalized factor
/// targets, names in the metadata), `env` and `episode` (u32 per sample: the env column and
/// that column's episode counter, so (env, episode) names an episode).
fn write_collection(path: &Path, z: &[f64], dim: usize, v: &[f64], groups: &[u64]) -> anyhow::Result<()> {
    use safetensors::tensor::{Dtype, TensorView};
    let n = groups.len();
    let f32_bytes = |x: &[f64]| -> Vec<u8> { x.iter().flat_map(|&a| (a as f32).to_le_bytes()).collect() };
    let u32_bytes =
        |x: &mut dyn Iterator<Item = u64>| -> Vec<u8> { x.flat_map(|a| (a as u32).to_le_bytes()).collect() };
    let latent = f32_bytes(z);
    let factors = f32_bytes(v);
    let env = u32_bytes(&mut groups.iter().map(|g| g / EPISODE_ID_STRIDE));
    let episode = u32_bytes(&mut groups.iter().map(|g| g % EPISODE_ID_STRIDE));
    let nt = sim::dynamics::N_TARGETS;
    let views = [
        ("latent", TensorView::new(Dtype::F32, vec![n, dim], &latent)?),
        ("factors", TensorView::new(Dtype::F32, vec![n, nt], &factors)?),
        ("env", TensorView::new(Dtype::U32, vec![n], &env)?),
        ("episode", TensorView::new(Dtype::U32, vec![n], &episode)?),
    ];
    let meta = std::collections::HashMap::from([(
        "factor_names".to_string(),
        serde_json::to_string(&sim::dynamics::TARGET_NAMES)?,
    )]);
    let bytes = safetensors::serialize(views, Some(meta))?;
    Ok(policy::checkpoint::write_atomic(path, &bytes)?)
}

/// How the representation suite collects: `envs` envs for `steps` control steps, each env reset
/// every `window` steps (a short episode of fresh factor draws, so that `envs * steps / window`
/// independent episodes reach the episode-level analyses), and `permutations` permutation-null
/// repetitions per figure.
#[derive(Debug, Clone, Copy)]
pub struct Collection {
    /// Parallel envs.
    pub envs: usize,
    /// Control steps per env.
    pub steps: usize,
    /// Forced-reset period in control steps.
    pub window: usize,
    /// Permutations of the factor values across episodes behind each null.
    pub permutations: usize,
    /// Seed of the envs, the folds and the permutations.
    pub seed: u64,
    /// Simulation threads.
    pub threads: usize,
}

/// A figure against its permutation null: the factor values shuffled across episodes (every
/// sample of an episode keeps its episode's shuffled value) and the figure recomputed.
fn against_null(observed: f64, null: &[f64]) -> NullTest {
    let mut sorted: Vec<f64> = null.iter().copied().filter(|x| x.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    let q95 = sorted
        .get(((sorted.len() as f64 * 0.95).ceil() as usize).saturating_sub(1))
        .copied();
    let above = sorted.iter().filter(|x| **x >= observed).count();
    NullTest {
        observed,
        null_mean: (!sorted.is_empty()).then(|| sorted.iter().sum::<f64>() / sorted.len() as f64),
        null_q95: q95,
        // (1 + #null >= observed) / (1 + #null): never 0 with a finite null.
        p: (1 + above) as f64 / (1 + sorted.len()) as f64,
    }
}

/// `f` over `items` on up to `threads` scoped threads, each taking a contiguous share; the
/// results in `items`' order.
fn map_on_threads<T: Sync, R: Send>(items: &[T], threads: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let chunk = items.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|scope| {
        let handles: Vec<_> = items
            .chunks(chunk)
            .map(|share| scope.spawn(|| share.iter().map(&f).collect::<Vec<R>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("a representation worker panicked"))
            .collect()
    })
}

/// A permutation of `0..n` from `rng` (Fisher-Yates).
fn permutation(n: usize, rng: &mut impl rand::Rng) -> Vec<usize> {
    let mut p: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        p.swap(i, rng.random_range(0..=i));
    }
    p
}

/// The samples a collection gathered: each sample's code (`z`, `n × dim`), its true factor
/// targets (`v`, `n × N_TARGETS`) and its episode id (`groups`, see [`EPISODE_ID_STRIDE`]).
struct Samples {
    z: Vec<f64>,
    v: Vec<f64>,
    groups: Vec<u64>,
    dim: usize,
}

impl Samples {
    fn len(&self) -> usize {
        self.groups.len()
    }

    /// Factor target `k` of every sample.
    fn column(&self, k: usize) -> Vec<f64> {
        let nt = sim::dynamics::N_TARGETS;
        (0..self.len()).map(|i| self.v[i * nt + k]).collect()
    }

    /// The factor targets that vary across the samples (the others have nothing to find).
    fn varying(&self) -> Vec<usize> {
        (0..sim::dynamics::N_TARGETS)
            .filter(|&k| {
                let c = self.column(k);
                c.iter().any(|x| (x - c[0]).abs() > 1e-9)
            })
            .collect()
    }

    /// The factor targets `cols` of the samples `rows`, row-major.
    fn targets_of(&self, rows: &[usize], cols: &[usize]) -> Vec<f64> {
        let nt = sim::dynamics::N_TARGETS;
        rows.iter()
            .flat_map(|&i| cols.iter().map(move |&k| self.v[i * nt + k]))
            .collect()
    }

    /// The codes of the samples `rows`, row-major.
    fn codes_of(&self, rows: &[usize]) -> Vec<f64> {
        rows.iter()
            .flat_map(|&i| self.z[i * self.dim..(i + 1) * self.dim].iter().copied())
            .collect()
    }
}

/// Runs the policy on `cfg` for the collection's steps, resetting each env when its window is
/// over, and gathers every step's code and factor targets; `None` for a model without a code.
fn collect(driver: &mut CheckpointDriver, cfg: &SimConfig, c: &Collection) -> anyhow::Result<Option<Samples>> {
    let envs = c.envs;
    let mut venv = VecEnv::new(cfg.clone(), envs, c.seed, 0, c.threads)?;
    driver.reset(envs);
    let (mut z, mut v, mut groups) = (Vec::new(), Vec::new(), Vec::new());
    let mut dim = 0;
    let mut episode_of = vec![0u64; envs];
    let mut obs = venv.observations();
    for _ in 0..c.steps {
        let targets = venv.factor_targets();
        let acted = driver.act_full(&obs)?;
        let Some((features, d)) = acted.features.clone() else {
            return Ok(None);
        };
        dim = d;
        z.extend(features.iter().map(|&x| f64::from(x)));
        v.extend(targets.iter().map(|&x| f64::from(x)));
        groups.extend((0..envs).map(|e| e as u64 * EPISODE_ID_STRIDE + episode_of[e]));
        let step = venv.step(&acted.actions);
        let mut ended: Vec<bool> = (0..envs).map(|i| step.terminated[i] || step.truncated[i]).collect();
        obs = step.obs;
        for (e, env) in venv.envs_mut().iter_mut().enumerate() {
            // The window is over: a new episode with fresh factor draws.
            if !ended[e] && env.step_in_episode() as usize >= c.window {
                env.reset();
                obs[e * sim::OBS_DIM..(e + 1) * sim::OBS_DIM].copy_from_slice(env.obs());
                ended[e] = true;
            }
        }
        for (e, done) in ended.iter().enumerate() {
            episode_of[e] += u64::from(*done);
        }
        driver.after_step(&acted.actions, &ended);
    }
    Ok(Some(Samples { z, v, groups, dim }))
}

/// The episode-level view of the samples. KSG needs independent samples with distinct values:
/// consecutive samples of an episode are near-copies with the same factor value (ties make the
/// estimate meaningless), so MI and MIG are estimated at the episode level, each episode's mean
/// code against its factor value.
struct Episodes {
    /// Each episode's mean code (`episodes × dim`), in episode-id order.
    z: Vec<f64>,
    /// Each episode's first sample (its factor values hold for the whole episode).
    first_row: Vec<usize>,
    /// Each sample's episode, as an index into the episodes (for the permutations).
    row_episode: Vec<usize>,
}

impl Episodes {
    fn of(s: &Samples) -> Self {
        let dim = s.dim;
        let mut episodes: BTreeMap<u64, (Vec<f64>, usize, usize)> = BTreeMap::new();
        for (i, g) in s.groups.iter().enumerate() {
            let e = episodes.entry(*g).or_insert_with(|| (vec![0.0; dim], 0, i));
            for (acc, x) in e.0.iter_mut().zip(&s.z[i * dim..(i + 1) * dim]) {
                *acc += x;
            }
            e.1 += 1;
        }
        let z = episodes
            .values()
            .flat_map(|(sum, count, _)| sum.iter().map(move |x| x / *count as f64))
            .collect();
        let first_row = episodes.values().map(|(_, _, first)| *first).collect();
        let index: BTreeMap<u64, usize> = episodes.keys().enumerate().map(|(i, g)| (*g, i)).collect();
        let row_episode = s.groups.iter().map(|g| index[g]).collect();
        Self {
            z,
            first_row,
            row_episode,
        }
    }

    fn len(&self) -> usize {
        self.first_row.len()
    }
}

/// Per varying factor target: the ridge probe, the MLP probe, the KSG figures and their
/// permutation nulls (`perms` permute the episodes). The per-target work runs on `threads`
/// threads with the same result for any count.
fn analyse_targets(
    s: &Samples,
    ep: &Episodes,
    varying: &[usize],
    perms: &[Vec<usize>],
    (seed, threads): (u64, usize),
) -> Vec<TargetResult> {
    use crate::{mi, probe};
    let dim = s.dim;
    // The nonlinear probe: one MLP for all varying targets, same grouped folds.
    let all_rows: Vec<usize> = (0..s.len()).collect();
    let v_varying = s.targets_of(&all_rows, varying);
    let samples = crate::mlp_probe::Samples {
        x: &s.z,
        d: dim,
        y: &v_varying,
        t: varying.len(),
        groups: &s.groups,
    };
    let mlp_r2 = crate::mlp_probe::mlp_probe(&samples, 5, &crate::mlp_probe::MlpProbeConfig::default(), seed);
    let best_dim = |y_ep: &[f64]| -> f64 {
        mi::per_dimension(&ep.z, dim, y_ep, 5)
            .iter()
            .flatten()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
    };
    let ridge = probe::RidgeProbe::new(&s.z, dim, &s.groups, 5, seed);
    // Each factor's episode-level values, with a 1e-9-relative jitter that breaks ties of
    // discrete factors (the delay), drawn in the factors' order from one RNG stream, so that the
    // per-factor work below can run on any number of threads with the same result.
    let mut jitter = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x006b_7367);
    let inputs: Vec<(usize, usize, Vec<f64>, Vec<f64>)> = varying
        .iter()
        .enumerate()
        .map(|(vi, &k)| {
            let y = s.column(k);
            let scale = y.iter().fold(0.0f64, |a, b| a.max(b.abs())).max(1e-12);
            let y_ep: Vec<f64> = ep
                .first_row
                .iter()
                .map(|&i| y[i] + scale * 1e-9 * jitter.random_range(-1.0..1.0))
                .collect();
            (vi, k, y, y_ep)
        })
        .collect();
    let analyse = |(vi, k, y, y_ep): &(usize, usize, Vec<f64>, Vec<f64>)| {
        let (r2, alphas) = ridge.score(y);
        let best = best_dim(y_ep);
        let joint = mi::ksg(&ep.z, dim, y_ep, 1, 5);
        let (mut null_r2, mut null_best, mut null_joint) = (Vec::new(), Vec::new(), Vec::new());
        for perm in perms {
            let y_perm_ep: Vec<f64> = perm.iter().map(|&j| y_ep[j]).collect();
            let y_perm: Vec<f64> = ep.row_episode.iter().map(|&e| y[ep.first_row[perm[e]]]).collect();
            null_r2.push(ridge.score(&y_perm).0);
            null_best.push(best_dim(&y_perm_ep));
            null_joint.extend(mi::ksg(&ep.z, dim, &y_perm_ep, 1, 5));
        }
        TargetResult {
            target: sim::dynamics::TARGET_NAMES[*k].into(),
            ridge_r2: r2,
            ridge_alphas: alphas,
            mlp_r2: mlp_r2[*vi],
            ksg_mi_best_dim_nats: best,
            ksg_mi_joint_nats: joint,
            null: TargetNulls {
                ridge_r2: against_null(r2, &null_r2),
                ksg_mi_best_dim_nats: against_null(best, &null_best),
                ksg_mi_joint_nats: joint.map(|j| against_null(j, &null_joint)),
            },
        }
    };
    map_on_threads(&inputs, threads, analyse)
}

/// MIG at the episode level (one code, the episode's mean, and one factor value per episode)
/// with its permutation null, and DCI and SAP fitted on the even episodes and scored on the odd
/// ones; `None` without a varying target or without both halves.
fn disentanglement(s: &Samples, ep: &Episodes, varying: &[usize], perms: &[Vec<usize>]) -> Option<Disentanglement> {
    use crate::disentangle;
    let (dim, m) = (s.dim, varying.len());
    let train: Vec<usize> = (0..s.len()).filter(|&i| s.groups[i].is_multiple_of(2)).collect();
    let test: Vec<usize> = (0..s.len()).filter(|&i| !s.groups[i].is_multiple_of(2)).collect();
    if m == 0 || train.is_empty() || test.is_empty() {
        return None;
    }
    let (z_tr, z_te) = (s.codes_of(&train), s.codes_of(&test));
    let (v_tr, v_te) = (s.targets_of(&train, varying), s.targets_of(&test, varying));
    let v_ep = s.targets_of(&ep.first_row, varying);
    let dci = disentangle::dci(&z_tr, &z_te, dim, &v_tr, &v_te, m, 1.0);
    let mig = disentangle::mig(&ep.z, dim, &v_ep, m, 20);
    let null_mig: Vec<f64> = perms
        .iter()
        .map(|perm| {
            let shuffled: Vec<f64> = perm.iter().flat_map(|&j| v_ep[j * m..(j + 1) * m].to_vec()).collect();
            disentangle::mig(&ep.z, dim, &shuffled, m, 20)
        })
        .collect();
    Some(Disentanglement {
        mig,
        mig_episodes: ep.len(),
        mig_null: against_null(mig, &null_mig),
        dci_disentanglement: dci.disentanglement,
        dci_completeness: dci.completeness,
        dci_informativeness: dci.informativeness,
        sap: disentangle::sap(&z_tr, &z_te, dim, &v_tr, &v_te, m),
    })
}

/// The Pearson correlation of each code dimension with each varying target.
fn correlation(s: &Samples, varying: &[usize]) -> Correlation {
    Correlation {
        targets: varying
            .iter()
            .map(|&k| sim::dynamics::TARGET_NAMES[k].to_string())
            .collect(),
        matrix: varying
            .iter()
            .map(|&k| {
                let y = s.column(k);
                (0..s.dim).map(|j| pearson(&s.z, s.dim, j, &y)).collect()
            })
            .collect(),
    }
}

/// Collects the policy's representation on `cfg` (domain randomization on) — z (DynaMITE),
/// pooled features (Transformer) or h (LSTM) — with the true factor values and episode ids (see
/// `Collection`), and analyses it: per factor target a ridge probe and an MLP probe (R², 5 folds
/// grouped by episode), its correlation with each dimension and the KSG mutual information at
/// the episode level (per dimension: its best dimension; and joint), MIG at the episode level and
/// DCI / SAP over the varying targets (DCI and SAP fitted on even episodes, scored on odd ones),
/// and the geometry of the representation. The ridge R², the KSG figures and MIG each come with
/// a permutation null computed on the same code: codes of different widths (24 for DynaMITE's z,
/// 128 for pooled features and LSTM states) are compared by how far each stands above its own
/// null, not by raw values, which grow with the width for the MI and probe figures alike.
pub fn run_representation(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    c: Collection,
    dump: Option<&Path>,
) -> anyhow::Result<RepresentationResult> {
    let Some(s) = collect(driver, cfg, &c)? else {
        return Ok(RepresentationResult::Skipped(Skipped {
            skipped: "this model has no representation to analyse (MLP)".into(),
        }));
    };
    if let Some(path) = dump {
        write_collection(path, &s.z, s.dim, &s.v, &s.groups)?;
    }
    let varying = s.varying();
    let ep = Episodes::of(&s);
    // One set of episode permutations behind every null, so that the nulls are comparable.
    let mut shuffler = rand_chacha::ChaCha8Rng::seed_from_u64(c.seed ^ 0x7065_726d);
    let perms: Vec<Vec<usize>> = (0..c.permutations)
        .map(|_| permutation(ep.len(), &mut shuffler))
        .collect();
    let g = crate::geometry::geometry(&s.z, s.dim);
    Ok(RepresentationResult::Analysed(Box::new(Representation {
        samples: s.len(),
        episodes: ep.len(),
        dim: s.dim,
        window_steps: c.window,
        permutations: c.permutations,
        targets: analyse_targets(&s, &ep, &varying, &perms, (c.seed, c.threads)),
        disentanglement: disentanglement(&s, &ep, &varying, &perms),
        latent_target_correlation: correlation(&s, &varying),
        geometry: GeometryReport {
            effective_rank: g.effective_rank,
            study_rank_ratio: g.study_rank_ratio,
            participation_ratio: g.participation_ratio,
            condition_number: g.condition_number,
        },
        collection: dump
            .and_then(|p| p.file_name())
            .map(|n| n.to_string_lossy().into_owned()),
    })))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn work_mapped_on_threads_comes_back_in_order_for_any_thread_count() {
        let items: Vec<u64> = (0..11).collect();
        let serial: Vec<u64> = items.iter().map(|x| x * x + 1).collect();
        for threads in [0, 1, 2, 3, 11, 16] {
            assert_eq!(
                map_on_threads(&items, threads, |x| x * x + 1),
                serial,
                "{threads} threads"
            );
        }
        assert!(map_on_threads(&[] as &[u64], 2, |x| *x).is_empty());
    }

    #[test]
    fn a_figure_is_read_against_its_permutation_null() {
        let null: Vec<f64> = (0..19).map(|i| i as f64 * 0.01).collect();
        let high = against_null(0.5, &null);
        assert_eq!(high.p, 0.05, "above every one of 19 nulls: p = 1/20");
        assert!((high.null_q95.expect("q95") - 0.18).abs() < 1e-12);
        assert_eq!(against_null(-1.0, &null).p, 1.0);
        let mid = against_null(0.095, &null);
        assert_eq!(mid.p, 10.0 / 20.0, "9 of 19 nulls reach it: (1 + 9) / 20");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut p = permutation(50, &mut rng);
        assert_ne!(p, (0..50).collect::<Vec<_>>());
        p.sort_unstable();
        assert_eq!(p, (0..50).collect::<Vec<_>>(), "a permutation of 0..50");
    }

    /// A fresh DynaMITE policy's driver (the weights of `seed`, an identity normalizer).
    fn dynamite_driver(seed: u64) -> anyhow::Result<CheckpointDriver> {
        let cfg = policy::PolicyConfig {
            kind: policy::ModelKind::Dynamite,
            ..Default::default()
        };
        let model = policy::ActorCritic::new(&cfg, seed, &candle_core::Device::Cpu)?;
        Ok(CheckpointDriver::new(
            model,
            policy::ObsNormalizer::new(sim::OBS_DIM),
            0,
            1,
        ))
    }

    /// The collection resets every env at the end of each window, so that every window is an
    /// episode of its own; every varying factor gets its figures with nulls; and the figures do
    /// not depend on how many threads computed them.
    #[test]
    fn a_collection_has_an_episode_per_window_and_figures_independent_of_threads() -> anyhow::Result<()> {
        let mut cfg = SimConfig::default();
        cfg.task.randomization = spec::task_randomization("randomized")?;
        cfg.task.pushes.enabled = false;
        cfg.task.observation.noise = false;
        let collection = |threads| Collection {
            envs: 4,
            steps: 40,
            window: 10,
            permutations: 3,
            seed: 7,
            threads,
        };
        let one = run_representation(&mut dynamite_driver(3)?, &cfg, collection(1), None)?;
        let r = one.analysed().expect("DynaMITE has a latent to analyse");
        assert_eq!((r.samples, r.dim), (4 * 40, 24));
        // At least one episode per window of every env (a fall starts one more).
        assert!(r.episodes >= 4 * 4, "{} episodes", r.episodes);
        let names: Vec<&str> = r.targets.iter().map(|t| t.target.as_str()).collect();
        assert_eq!(names, r.latent_target_correlation.targets);
        assert!(
            names.contains(&"friction") && names.contains(&"delay_steps"),
            "{names:?}"
        );
        assert_eq!(r.latent_target_correlation.matrix.len(), names.len());
        assert!(r.latent_target_correlation.matrix.iter().all(|row| row.len() == 24));
        for t in &r.targets {
            // Three permutations: p is one of 1/4 .. 4/4.
            assert!(
                [0.25, 0.5, 0.75, 1.0].contains(&t.null.ridge_r2.p),
                "{}: {:?}",
                t.target,
                t.null
            );
        }
        assert_eq!(
            r.disentanglement.expect("both halves of the episodes").mig_episodes,
            r.episodes
        );
        let two = run_representation(&mut dynamite_driver(3)?, &cfg, collection(2), None)?;
        assert_eq!(spec::json::pretty(&one), spec::json::pretty(&two));
        Ok(())
    }

    #[test]
    fn the_collection_round_trips_with_episode_ids() {
        let dir = std::env::temp_dir().join(format!("dynamite-collection-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("latents.safetensors");
        let nt = sim::dynamics::N_TARGETS;
        // Three samples of a 2-d latent: env 0 episode 0, env 1 episode 0, env 0 episode 1.
        let z = [0.5, -0.25, 1.0, 2.0, -1.0, 0.0];
        let v: Vec<f64> = (0..3 * nt).map(|i| i as f64 / 10.0).collect();
        let groups = [0, EPISODE_ID_STRIDE, 1];
        write_collection(&path, &z, 2, &v, &groups).expect("written");
        let bytes = std::fs::read(&path).expect("read");
        let file = safetensors::SafeTensors::deserialize(&bytes).expect("valid safetensors");
        let latent = file.tensor("latent").expect("latent");
        assert_eq!(latent.shape(), [3, 2]);
        let first: Vec<f32> = latent.data()[..8]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        assert_eq!(first, [0.5, -0.25]);
        assert_eq!(file.tensor("factors").expect("factors").shape(), [3, nt]);
        let ids = |name: &str| -> Vec<u32> {
            file.tensor(name)
                .expect(name)
                .data()
                .chunks_exact(4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        };
        assert_eq!(ids("env"), [0, 1, 0]);
        assert_eq!(ids("episode"), [0, 0, 1]);
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("metadata");
        let names = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("factor_names"))
            .expect("factor names");
        assert!(names.contains("friction"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}

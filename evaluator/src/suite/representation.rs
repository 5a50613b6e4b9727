//! Representation analyses (probes, MI, disentanglement, geometry) and interventions on
//! DynaMITE's factor subspaces.

use std::collections::BTreeMap;
use std::path::Path;

use actor::CheckpointDriver;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use sim::dynamics::DynamicsPins;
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

/// The interventions' result (`suite.json`'s `interventions`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum InterventionsResult {
    /// The clamped runs.
    Run(Box<Interventions>),
    /// Why there were none.
    Skipped(Skipped),
}

/// Clamps of DynaMITE's factor subspaces against the unclamped run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Interventions {
    /// Envs per run.
    pub envs: usize,
    /// Control steps per run.
    pub steps: usize,
    /// The unclamped run's reward per env step.
    pub baseline_reward_per_step: f64,
    /// The unclamped run's falls per 1000 env steps.
    pub baseline_falls_per_1000_steps: f64,
    /// What each clamp holds the subspace at.
    pub clamped_to: String,
    /// Per factor subspace.
    pub factors: Vec<FactorIntervention>,
}

/// One run with a clamp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClampedRun {
    /// Reward per env step.
    pub reward_per_step: f64,
    /// Its change against the unclamped run.
    pub delta_reward_per_step: f64,
    /// Falls per 1000 env steps.
    pub falls_per_1000_steps: f64,
    /// Its change against the unclamped run.
    pub delta_falls_per_1000_steps: f64,
    /// RMS change of the mean action on the same inputs.
    pub action_change_rms: f64,
}

/// A factor subspace clamped to its mean, and to its mean at each end of its parameter's range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FactorIntervention {
    /// Subspace name.
    pub factor: String,
    /// Its latent dimensions, [start, end).
    pub dims: [usize; 2],
    /// Clamped to its mean over the unclamped run.
    #[serde(flatten)]
    pub to_mean: ClampedRun,
    /// Clamped to its mean over runs with the parameter pinned at each end of its range.
    pub clamped_to_level_means: Vec<LevelClamp>,
}

/// A clamp to the subspace's mean at one end of its parameter's range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LevelClamp {
    /// The parameter pinned.
    pub parameter: String,
    /// Its value.
    pub pinned_at: f64,
    /// RMS distance of the level's mean from the unclamped mean.
    pub latent_shift_rms: f64,
    /// The clamped run.
    #[serde(flatten)]
    pub run: ClampedRun,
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
    let Collection {
        envs,
        steps,
        window,
        permutations,
        seed,
        threads,
    } = c;
    use crate::{disentangle, geometry, mi, probe};
    let mut venv = VecEnv::new(cfg.clone(), envs, seed, 0, threads)?;
    driver.reset(envs);
    let (mut z, mut v, mut groups) = (Vec::new(), Vec::new(), Vec::new());
    let mut dim = 0;
    let mut episode_of = vec![0u64; envs];
    let mut obs = venv.observations();
    for _ in 0..steps {
        let targets = venv.factor_targets();
        let acted = driver.act_full(&obs)?;
        let Some((features, d)) = acted.features.clone() else {
            return Ok(RepresentationResult::Skipped(Skipped {
                skipped: "this model has no representation to analyse (MLP)".into(),
            }));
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
            if !ended[e] && env.step_in_episode() as usize >= window {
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
    let n = groups.len();
    let nt = sim::dynamics::N_TARGETS;
    if let Some(path) = dump {
        write_collection(path, &z, dim, &v, &groups)?;
    }
    let column = |k: usize| -> Vec<f64> { (0..n).map(|i| v[i * nt + k]).collect() };
    let varying: Vec<usize> = (0..nt)
        .filter(|&k| {
            let c = column(k);
            c.iter().any(|x| (x - c[0]).abs() > 1e-9)
        })
        .collect();
    // KSG needs independent samples with distinct values: consecutive samples of an episode are
    // near-copies with the same factor value (ties make the estimate meaningless), so MI is
    // estimated at the episode level — each episode's mean representation against its factor
    // value, with a 1e-9-relative jitter that breaks ties of discrete factors (the delay).
    let mut episodes: BTreeMap<u64, (Vec<f64>, usize, usize)> = BTreeMap::new();
    for i in 0..n {
        let e = episodes.entry(groups[i]).or_insert_with(|| (vec![0.0; dim], 0, i));
        for (acc, x) in e.0.iter_mut().zip(&z[i * dim..(i + 1) * dim]) {
            *acc += x;
        }
        e.1 += 1;
    }
    let z_ep: Vec<f64> = episodes
        .values()
        .flat_map(|(sum, count, _)| sum.iter().map(move |x| x / *count as f64))
        .collect();
    let first_row: Vec<usize> = episodes.values().map(|(_, _, first)| *first).collect();
    let mut jitter = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x006b_7367);
    // The nonlinear probe: one MLP for all varying targets, same grouped folds.
    let v_varying: Vec<f64> = (0..n)
        .flat_map(|i| varying.iter().map(|&k| v[i * nt + k]).collect::<Vec<_>>())
        .collect();
    let mlp_cfg = crate::mlp_probe::MlpProbeConfig::default();
    let samples = crate::mlp_probe::Samples {
        x: &z,
        d: dim,
        y: &v_varying,
        t: varying.len(),
        groups: &groups,
    };
    let mlp_r2 = crate::mlp_probe::mlp_probe(&samples, 5, &mlp_cfg, seed);
    let correlation: Vec<Vec<f64>> = varying
        .iter()
        .map(|&k| (0..dim).map(|j| pearson(&z, dim, j, &column(k))).collect())
        .collect();
    // The episode of each sample, as an index into the episode list (for the permutations).
    let episode_index: BTreeMap<u64, usize> = episodes.keys().enumerate().map(|(i, g)| (*g, i)).collect();
    let row_episode: Vec<usize> = groups.iter().map(|g| episode_index[g]).collect();
    let mut shuffler = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x7065_726d);
    let perms: Vec<Vec<usize>> = (0..permutations)
        .map(|_| permutation(first_row.len(), &mut shuffler))
        .collect();
    let best_dim = |y_ep: &[f64]| -> f64 {
        mi::per_dimension(&z_ep, dim, y_ep, 5)
            .iter()
            .flatten()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max)
    };
    let ridge = probe::RidgeProbe::new(&z, dim, &groups, 5, seed);
    // Each factor's episode-level values, jittered in the factors' order (one RNG stream), so
    // that the per-factor work below can run on any number of threads with the same result.
    let inputs: Vec<(usize, usize, Vec<f64>, Vec<f64>)> = varying
        .iter()
        .enumerate()
        .map(|(vi, &k)| {
            let y = column(k);
            let scale = y.iter().fold(0.0f64, |a, b| a.max(b.abs())).max(1e-12);
            let y_ep: Vec<f64> = first_row
                .iter()
                .map(|&i| y[i] + scale * 1e-9 * jitter.random_range(-1.0..1.0))
                .collect();
            (vi, k, y, y_ep)
        })
        .collect();
    let analyse = |(vi, k, y, y_ep): &(usize, usize, Vec<f64>, Vec<f64>)| {
        let (r2, alphas) = ridge.score(y);
        let best = best_dim(y_ep);
        let joint = mi::ksg(&z_ep, dim, y_ep, 1, 5);
        let (mut null_r2, mut null_best, mut null_joint) = (Vec::new(), Vec::new(), Vec::new());
        for perm in &perms {
            let y_perm_ep: Vec<f64> = perm.iter().map(|&j| y_ep[j]).collect();
            let y_perm: Vec<f64> = row_episode.iter().map(|&e| y[first_row[perm[e]]]).collect();
            null_r2.push(ridge.score(&y_perm).0);
            null_best.push(best_dim(&y_perm_ep));
            null_joint.extend(mi::ksg(&z_ep, dim, &y_perm_ep, 1, 5));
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
    let per_target = map_on_threads(&inputs, threads, analyse);
    let train: Vec<usize> = (0..n).filter(|&i| groups[i] % 2 == 0).collect();
    let test: Vec<usize> = (0..n).filter(|&i| groups[i] % 2 == 1).collect();
    let m = varying.len();
    let take = |rows: &[usize], src: &[f64], w: usize, cols: Option<&[usize]>| -> Vec<f64> {
        rows.iter()
            .flat_map(|&i| match cols {
                Some(c) => c.iter().map(|&k| src[i * w + k]).collect::<Vec<_>>(),
                None => src[i * w..(i + 1) * w].to_vec(),
            })
            .collect()
    };
    let (z_tr, z_te) = (take(&train, &z, dim, None), take(&test, &z, dim, None));
    let (v_tr, v_te) = (
        take(&train, &v, nt, Some(&varying)),
        take(&test, &v, nt, Some(&varying)),
    );
    // MIG at the episode level: one code (the episode's mean) and one factor value per episode.
    let v_ep = take(&first_row, &v, nt, Some(&varying));
    let disentanglement = if m > 0 && !train.is_empty() && !test.is_empty() {
        let dci = disentangle::dci(&z_tr, &z_te, dim, &v_tr, &v_te, m, 1.0);
        let mig = disentangle::mig(&z_ep, dim, &v_ep, m, 20);
        let null_mig: Vec<f64> = perms
            .iter()
            .map(|perm| {
                let shuffled: Vec<f64> = perm.iter().flat_map(|&j| v_ep[j * m..(j + 1) * m].to_vec()).collect();
                disentangle::mig(&z_ep, dim, &shuffled, m, 20)
            })
            .collect();
        Some(Disentanglement {
            mig,
            mig_episodes: first_row.len(),
            mig_null: against_null(mig, &null_mig),
            dci_disentanglement: dci.disentanglement,
            dci_completeness: dci.completeness,
            dci_informativeness: dci.informativeness,
            sap: disentangle::sap(&z_tr, &z_te, dim, &v_tr, &v_te, m),
        })
    } else {
        None
    };
    let g = geometry::geometry(&z, dim);
    Ok(RepresentationResult::Analysed(Box::new(Representation {
        samples: n,
        episodes: groups.iter().collect::<std::collections::BTreeSet<_>>().len(),
        dim,
        window_steps: window,
        permutations,
        targets: per_target,
        disentanglement,
        latent_target_correlation: Correlation {
            targets: varying
                .iter()
                .map(|&k| sim::dynamics::TARGET_NAMES[k].to_string())
                .collect(),
            matrix: correlation,
        },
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

/// Runs the policy `steps` control steps on `envs` envs under `pins` with an optional latent
/// clamp; returns (mean reward per step, falls per 1000 env steps, RMS change of the mean action
/// against the unclamped model on the same inputs, mean latent).
fn intervention_run(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    pins: DynamicsPins,
    clamp: Option<&policy::LatentClamp>,
    (envs, steps, seed, threads): (usize, usize, u64, usize),
) -> anyhow::Result<(f64, f64, f64, Vec<f64>)> {
    let mut venv = VecEnv::new(cfg.clone(), envs, seed, 0, threads)?;
    venv.set_pins(pins);
    // Pins take effect at a reset.
    venv.reset_all();
    driver.reset(envs);
    let (mut reward, mut falls, mut sq, mut count) = (0.0f64, 0usize, 0.0f64, 0usize);
    let mut z_sum: Vec<f64> = Vec::new();
    let mut obs = venv.observations();
    for _ in 0..steps {
        let (acted, free) = driver.act_intervened(&obs, clamp)?;
        if let Some((z, d)) = &acted.features {
            if z_sum.is_empty() {
                z_sum = vec![0.0; *d];
            }
            for row in z.chunks_exact(*d) {
                for (acc, x) in z_sum.iter_mut().zip(row) {
                    *acc += f64::from(*x);
                }
            }
        }
        if let Some(free) = free {
            sq += acted
                .means
                .iter()
                .zip(&free)
                .map(|(a, b)| f64::from(a - b).powi(2))
                .sum::<f64>();
            count += free.len();
        }
        let step = venv.step(&acted.actions);
        reward += step.rewards.iter().map(|&r| f64::from(r)).sum::<f64>();
        falls += step.terminated.iter().filter(|&&t| t).count();
        let ended: Vec<bool> = (0..envs).map(|i| step.terminated[i] || step.truncated[i]).collect();
        driver.after_step(&acted.actions, &ended);
        obs = step.obs;
    }
    let samples = (envs * steps) as f64;
    let z_mean = z_sum.iter().map(|s| s / samples).collect();
    Ok((
        reward / samples,
        falls as f64 / samples * 1000.0,
        (sq / count.max(1) as f64).sqrt(),
        z_mean,
    ))
}

/// The physics pins at the low and high ends of the task's range of the parameter that each
/// DynaMITE factor subspace (friction, mass, motor, contact, delay) is trained to predict.
pub(super) fn factor_level_pins(cfg: &SimConfig) -> [(&'static str, [(f64, DynamicsPins); 2]); 5] {
    let r = &cfg.task.randomization;
    let ends = |range: [f32; 2], pin: fn(&mut DynamicsPins, f32)| {
        range.map(|v| {
            let mut p = DynamicsPins::default();
            pin(&mut p, v);
            (f64::from(v), p)
        })
    };
    [
        ("friction", ends(r.friction, |p, v| p.friction = Some(v))),
        ("added_mass", ends(r.added_mass, |p, v| p.added_mass = Some(v))),
        (
            "motor_strength",
            ends(r.motor_strength, |p, v| p.motor_strength = Some(v)),
        ),
        (
            "contact_stiffness_hz",
            ends(r.contact_stiffness_hz, |p, v| p.contact_stiffness_hz = Some(v)),
        ),
        (
            "delay_steps",
            ends(r.delay_steps.map(|d| d as f32), |p, v| p.delay_steps = Some(v as u32)),
        ),
    ]
}

/// One clamped run on the task's own dynamics: the latent dimensions from `start` held at
/// `values`; its reward, falls and action change, and their change against `base` (the
/// unclamped run's reward per step and falls per 1000 steps).
fn clamped_run(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    start: usize,
    values: &[f64],
    (base_reward, base_falls): (f64, f64),
    run: (usize, usize, u64, usize),
) -> anyhow::Result<ClampedRun> {
    let clamp = policy::LatentClamp {
        start,
        values: values.iter().map(|&x| x as f32).collect(),
    };
    let (reward, falls, action_rms, _) = intervention_run(driver, cfg, DynamicsPins::default(), Some(&clamp), run)?;
    Ok(ClampedRun {
        reward_per_step: reward,
        delta_reward_per_step: reward - base_reward,
        falls_per_1000_steps: falls,
        delta_falls_per_1000_steps: falls - base_falls,
        action_change_rms: action_rms,
    })
}

/// Interventions on DynaMITE's factor subspaces, each run on the task's own dynamics: every
/// subspace clamped (a) to its mean over the unclamped run, and (b) to its mean over a run with
/// that subspace's physics parameter pinned at the low or the high end of its range ("values
/// from other factor levels": the policy is told the dynamics are at that end while they are
/// not). Reported per clamp: reward per step, falls per 1000 steps, their change against the
/// unclamped run, and the RMS change of the mean action on the same inputs.
pub fn run_interventions(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    envs: usize,
    steps: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<InterventionsResult> {
    let pc = driver.config().clone();
    if pc.kind != policy::ModelKind::Dynamite
        || pc.latent != policy::LatentKind::Factorized
        || !pc.head_input().reads_latent()
    {
        return Ok(InterventionsResult::Skipped(Skipped {
            skipped: "interventions need DynaMITE heads conditioned on a factorized latent".into(),
        }));
    }
    let run = (envs, steps, seed, threads);
    let free = DynamicsPins::default();
    let (base_reward, base_falls, _, z_mean) = intervention_run(driver, cfg, free, None, run)?;
    let names = ["friction", "mass", "motor", "contact", "delay"];
    let levels = factor_level_pins(cfg);
    let mut start = 0;
    let mut rows = Vec::new();
    for ((name, &width), (parameter, ends)) in names.iter().zip(&pc.factor_latent_dims).zip(&levels) {
        let base = (base_reward, base_falls);
        let to_mean = clamped_run(driver, cfg, start, &z_mean[start..start + width], base, run)?;
        let mut swaps = Vec::new();
        for (value, pins) in ends {
            let (_, _, _, z_level) = intervention_run(driver, cfg, *pins, None, run)?;
            let level = &z_level[start..start + width];
            let swap = clamped_run(driver, cfg, start, level, base, run)?;
            // How far the level's mean lies from the unclamped mean (0: the subspace does not
            // respond to this parameter, so the clamp cannot tell the policy anything new).
            let shift = level
                .iter()
                .zip(&z_mean[start..start + width])
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                / width as f64;
            swaps.push(LevelClamp {
                parameter: (*parameter).into(),
                pinned_at: *value,
                latent_shift_rms: shift.sqrt(),
                run: swap,
            });
        }
        rows.push(FactorIntervention {
            factor: (*name).into(),
            dims: [start, start + width],
            to_mean,
            clamped_to_level_means: swaps,
        });
        start += width;
    }
    Ok(InterventionsResult::Run(Box::new(Interventions {
        envs,
        steps,
        baseline_reward_per_step: base_reward,
        baseline_falls_per_1000_steps: base_falls,
        clamped_to: "the subspace's mean over the unclamped run; clamped_to_level_means: its mean over a run with the parameter pinned at each end of its range".into(),
        factors: rows,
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

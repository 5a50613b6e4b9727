//! `dynamite bench-policy`: policy inference at batch 512 and one PPO minibatch update on 3072
//! samples per model, the shapes of the PyTorch reference benchmark (obs 48, act 12), timed the
//! way it times them (warm-up, then the median of blocks of about a second of calls).

use std::time::Instant;

use candle_core::{Device, Tensor};
use learner::{Adam, AdamParams, PpoBatch, PpoConfig, sharded_gradients};
use policy::{ActorCritic, ModelKind, PolicyConfig, PolicyInput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use actor::act;

/// Arguments of `dynamite bench-policy`.
#[derive(Debug, clap::Args)]
pub struct BenchPolicyArgs {
    /// Timed blocks of about a second each (the median per call is reported).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Models to time.
    #[arg(long, value_delimiter = ',', default_value = "mlp,lstm,transformer,dynamite")]
    models: Vec<String>,
    /// Hidden sizes of the MLP (the study's by default; the PyTorch script's is `256,128`).
    #[arg(long, value_delimiter = ',')]
    mlp_hidden: Option<Vec<usize>>,
}

fn random(rng: &mut ChaCha8Rng, shape: &[usize]) -> anyhow::Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

/// `rows` samples; a recurrent model gets them as sequences of `seq_len` steps (1 for acting;
/// 24 for an update, i.e. 128 env sequences x 24 steps as in recurrent PPO).
fn input(cfg: &PolicyConfig, rows: usize, seq_len: usize, rng: &mut ChaCha8Rng) -> anyhow::Result<PolicyInput> {
    Ok(if cfg.is_recurrent() {
        let b = rows / seq_len;
        PolicyInput::Sequence {
            obs: random(rng, &[b, seq_len, 48])?,
            prev_act: random(rng, &[b, seq_len, 12])?,
            first: Tensor::zeros((b, seq_len), candle_core::DType::F32, &Device::Cpu)?,
            h0: random(rng, &[b, cfg.d_model])?,
            c0: random(rng, &[b, cfg.d_model])?,
        }
    } else if cfg.uses_history() {
        let l = cfg.history_len;
        PolicyInput::History {
            obs: random(rng, &[rows, l, 48])?,
            prev_act: random(rng, &[rows, l, 12])?,
            mask: Tensor::ones((rows, l), candle_core::DType::F32, &Device::Cpu)?,
        }
    } else {
        PolicyInput::Obs(random(rng, &[rows, 48])?)
    })
}

/// Median per-call milliseconds over `reps` blocks, timed as the PyTorch reference script does:
/// `warmup` calls first, then each block runs about a second of calls (at most `calls`, at
/// least one), so that short calls are timed warm and over many repetitions.
fn median_ms(
    mut f: impl FnMut() -> anyhow::Result<()>,
    reps: usize,
    calls: usize,
    warmup: usize,
) -> anyhow::Result<f64> {
    for _ in 0..warmup {
        f()?;
    }
    let t0 = Instant::now();
    f()?;
    let one = t0.elapsed().as_secs_f64();
    let per_block = ((1.0 / one.max(1e-6)) as usize).clamp(1, calls.max(1));
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = Instant::now();
        for _ in 0..per_block {
            f()?;
        }
        times.push(t0.elapsed().as_secs_f64() * 1e3 / per_block as f64);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// Runs the benchmark and prints one line per model.
pub fn run(args: &BenchPolicyArgs) -> anyhow::Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    println!(
        "bench-policy: obs 48, act 12; inference batch 512, PPO minibatch 3072; median per call over {} blocks",
        args.reps
    );
    for name in &args.models {
        let kind: ModelKind = serde_json::from_value(serde_json::json!(name))?;
        let mut cfg = PolicyConfig {
            kind,
            ..Default::default()
        };
        if let Some(hidden) = &args.mlp_hidden {
            cfg.hidden = hidden.clone();
        }
        let model = ActorCritic::new(&cfg, 0, &Device::Cpu)?;
        let n_params: usize = model.named_vars().iter().map(|(_, v)| v.elem_count()).sum();
        let infer_in = input(&cfg, 512, 1, &mut rng)?;
        let infer = median_ms(
            || act(&model, &infer_in, actor::agent::Sampling::Shared(&mut rng.clone())).map(|_| ()),
            args.reps,
            200,
            20,
        )?;
        let s = 3072;
        let batch = PpoBatch {
            input: input(&cfg, s, 24, &mut rng)?,
            actions: random(&mut rng, &[s, 12])?,
            old_log_prob: (random(&mut rng, &[s])? - 15.0)?,
            old_values: random(&mut rng, &[s])?,
            old_mean: random(&mut rng, &[s, 12])?,
            old_log_std: Tensor::zeros(12, candle_core::DType::F32, &Device::Cpu)?,
            advantages: random(&mut rng, &[s])?,
            returns: random(&mut rng, &[s])?,
            targets: (kind == ModelKind::Dynamite)
                .then(|| -> anyhow::Result<_> {
                    Ok((
                        random(&mut rng, &[s, 11])?,
                        Tensor::ones(11, candle_core::DType::F32, &Device::Cpu)?,
                    ))
                })
                .transpose()?,
        };
        let ppo = PpoConfig::default();
        let mut adam = Adam::new(model.named_vars(), AdamParams::default())?;
        let units = if cfg.is_recurrent() { s / 24 } else { s } as u32;
        let (shards, weights) = learner::shard_minibatch(&batch, &(0..units).collect::<Vec<_>>(), ppo.grad_shards)?;
        let update = median_ms(
            || {
                let (_, grads) = sharded_gradients(&model, adam.vars(), &shards, &weights, &ppo)?;
                let norm = adam.grad_norm(&grads)?;
                adam.step(&grads, 1e-4, if norm > 1.0 { 1.0 / norm } else { 1.0 })?;
                Ok(())
            },
            args.reps,
            20,
            3,
        )?;
        println!(
            "{name:>12}: {n_params:>7} params | infer(512) {infer:>8.2} ms | update(3072) {update:>8.1} ms = {:>7.0} samples/s",
            s as f64 / (update / 1e3)
        );
    }
    Ok(())
}

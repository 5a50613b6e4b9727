//! Inference on a batch split into consecutive shards, each forward pass on its own thread.
//!
//! Why: the learner's kernels run single-threaded (candle's thread pools cost more in wake-ups
//! than they gain at these sizes), so acting on 512 envs used one core while the other waited
//! between simulation steps. A forward pass is row-wise (no row's outputs depend on another
//! row), so the shards' outputs, concatenated, are the unsharded forward's up to float rounding:
//! the matrix products' summation order may depend on the number of rows (the value head's
//! single output column differs in the last bit). The split is therefore a constant,
//! [`INFERENCE_SHARDS`], not the machine's core count, so that a run's actions do not depend on
//! how many cores it runs on (the matrix kernels themselves still differ between CPUs with and
//! without AVX-512).

use candle_core::{D, Result, Tensor};

use crate::model::{ActorCritic, LatentClamp, PolicyInput, PolicyOutput};

/// Below this many rows (envs) per shard a thread costs more than it saves.
const MIN_ROWS_PER_SHARD: usize = 64;

/// Shards of an inference batch: the cores of the machines this runs on (2). A constant, so that
/// results do not depend on the core count (see the module doc); on more cores the simulation
/// uses them between forward passes.
pub const INFERENCE_SHARDS: usize = 2;

impl PolicyInput {
    /// The batch size B: rows, histories or sequences.
    pub fn batch_size(&self) -> Result<usize> {
        match self {
            PolicyInput::Obs(obs) | PolicyInput::History { obs, .. } | PolicyInput::Sequence { obs, .. } => obs.dim(0),
        }
    }

    /// The input with `f` applied to each of its batch-major tensors (every tensor of every
    /// kind: their first dimension is the batch), e.g. to select or narrow rows.
    pub fn map_batch(&self, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<PolicyInput> {
        Ok(match self {
            PolicyInput::Obs(obs) => PolicyInput::Obs(f(obs)?),
            PolicyInput::History { obs, prev_act, mask } => PolicyInput::History {
                obs: f(obs)?,
                prev_act: f(prev_act)?,
                mask: f(mask)?,
            },
            PolicyInput::Sequence {
                obs,
                prev_act,
                first,
                h0,
                c0,
            } => PolicyInput::Sequence {
                obs: f(obs)?,
                prev_act: f(prev_act)?,
                first: f(first)?,
                h0: f(h0)?,
                c0: f(c0)?,
            },
        })
    }

    /// Steps per sequence of a recurrent input (its outputs are time-major), else 1.
    fn time_steps(&self) -> Result<usize> {
        match self {
            PolicyInput::Sequence { obs, .. } => obs.dim(1),
            _ => Ok(1),
        }
    }
}

/// Per-shard tensors `[T * B_i, ..]` joined along the batch into `[T * B, ..]`. A recurrent
/// output is time-major (row `t * B + b`), so the rows are joined step by step.
fn join_rows(tensors: Vec<Tensor>, steps: usize) -> Result<Tensor> {
    let per_step = tensors
        .iter()
        .map(|t| {
            let mut dims = t.dims().to_vec();
            dims[0] /= steps;
            dims.insert(0, steps);
            t.reshape(dims)
        })
        .collect::<Result<Vec<_>>>()?;
    let joined = Tensor::cat(&per_step, 1)?;
    let mut dims = joined.dims()[1..].to_vec();
    dims[0] *= steps;
    joined.reshape(dims)
}

/// The shards' outputs concatenated along the batch (an optional output is present when every
/// shard has it).
fn concat(parts: &[PolicyOutput], steps: usize) -> Result<PolicyOutput> {
    let optional = |pick: fn(&PolicyOutput) -> Option<Tensor>| -> Result<Option<Tensor>> {
        parts
            .iter()
            .map(pick)
            .collect::<Option<Vec<_>>>()
            .map(|t| join_rows(t, steps))
            .transpose()
    };
    let values = parts
        .iter()
        .map(|p| p.value.unsqueeze(D::Minus1))
        .collect::<Result<Vec<_>>>()?;
    let state = parts
        .iter()
        .map(|p| p.state.clone())
        .collect::<Option<Vec<_>>>()
        .map(|states| -> Result<(Tensor, Tensor)> {
            let (h, c): (Vec<Tensor>, Vec<Tensor>) = states.into_iter().unzip();
            Ok((Tensor::cat(&h, 0)?, Tensor::cat(&c, 0)?))
        })
        .transpose()?;
    Ok(PolicyOutput {
        mean: join_rows(parts.iter().map(|p| p.mean.clone()).collect(), steps)?,
        value: join_rows(values, steps)?.squeeze(D::Minus1)?,
        features: optional(|p| p.features.clone())?,
        aux: optional(|p| p.aux.clone())?,
        state,
    })
}

impl ActorCritic {
    /// [`ActorCritic::forward_clamped`] with the batch split into up to `shards` consecutive
    /// shards of `ceil(batch / shards)` rows (the last one the rest; no split where a shard
    /// would get fewer than 64 rows), each computed on its own thread; the result equals the
    /// unsharded forward up to float rounding and depends only on the batch and `shards`. For
    /// inference: the graph of a sharded forward is not one to differentiate through.
    pub fn forward_sharded(
        &self,
        input: &PolicyInput,
        clamp: Option<&LatentClamp>,
        shards: usize,
    ) -> Result<PolicyOutput> {
        let batch = input.batch_size()?;
        let shards = shards.min(batch / MIN_ROWS_PER_SHARD).max(1);
        if shards == 1 {
            return self.forward_clamped(input, clamp);
        }
        let per_shard = batch.div_ceil(shards);
        let parts: Vec<PolicyInput> = (0..batch)
            .step_by(per_shard)
            .map(|start| input.map_batch(|t| t.narrow(0, start, per_shard.min(batch - start))))
            .collect::<Result<_>>()?;
        let outputs = std::thread::scope(|scope| {
            let handles: Vec<_> = parts
                .iter()
                .map(|part| scope.spawn(move || self.forward_clamped(part, clamp)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
                .collect::<Result<Vec<_>>>()
        })?;
        concat(&outputs, input.time_steps()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{ModelKind, PolicyConfig};
    use candle_core::Device;

    fn filled(dims: &[usize], seed: f32) -> Result<Tensor> {
        let n: usize = dims.iter().product();
        let data: Vec<f32> = (0..n).map(|i| ((i as f32 + seed) * 0.731).sin()).collect();
        Tensor::from_vec(data, dims, &Device::Cpu)
    }

    fn input(kind: ModelKind, b: usize, steps: usize) -> Result<PolicyInput> {
        let (obs, act, hidden, l) = (48, 12, 128, 8);
        Ok(match kind {
            ModelKind::Mlp => PolicyInput::Obs(filled(&[b, obs], 0.0)?),
            ModelKind::Lstm => {
                // Every third sequence starts an episode at step 1.
                let first: Vec<f32> = (0..b * steps)
                    .map(|i| f32::from(i % steps == 1 && (i / steps).is_multiple_of(3)))
                    .collect();
                PolicyInput::Sequence {
                    obs: filled(&[b, steps, obs], 1.0)?,
                    prev_act: filled(&[b, steps, act], 2.0)?,
                    first: Tensor::from_vec(first, (b, steps), &Device::Cpu)?,
                    h0: filled(&[b, hidden], 3.0)?,
                    c0: filled(&[b, hidden], 4.0)?,
                }
            }
            ModelKind::Transformer | ModelKind::Dynamite => {
                // Sequence r has its r % 8 oldest tokens padded.
                let mask: Vec<f32> = (0..b * l).map(|i| f32::from(i % l >= (i / l) % l)).collect();
                PolicyInput::History {
                    obs: filled(&[b, l, obs], 5.0)?,
                    prev_act: filled(&[b, l, act], 6.0)?,
                    mask: Tensor::from_vec(mask, (b, l), &Device::Cpu)?,
                }
            }
        })
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
    }

    /// Every output of `a` within `tol` of `b`'s (`tol` 0: bit for bit).
    fn close(a: &PolicyOutput, b: &PolicyOutput, tol: f32) -> Result<()> {
        let mut pairs = vec![
            ("mean", a.mean.clone(), b.mean.clone()),
            ("value", a.value.clone(), b.value.clone()),
        ];
        for (name, x, y) in [("features", &a.features, &b.features), ("aux", &a.aux, &b.aux)] {
            match (x, y) {
                (Some(x), Some(y)) => pairs.push((name, x.clone(), y.clone())),
                (None, None) => {}
                _ => panic!("{name} is missing on one side"),
            }
        }
        match (&a.state, &b.state) {
            (Some((h1, c1)), Some((h2, c2))) => {
                pairs.push(("h", h1.clone(), h2.clone()));
                pairs.push(("c", c1.clone(), c2.clone()));
            }
            (None, None) => {}
            _ => panic!("a state is missing on one side"),
        }
        for (name, x, y) in pairs {
            assert_eq!(x.dims(), y.dims(), "{name}");
            let diff = max_diff(&x, &y)?;
            assert!(diff <= tol, "{name} differs by {diff}");
        }
        Ok(())
    }

    /// For every model kind, with uneven shards and (LSTM) several time-major steps, the
    /// sharded forward equals the unsharded one up to rounding, rows in the same order, and is
    /// the same bit for bit each time.
    #[test]
    fn sharded_forward_equals_the_unsharded_forward() -> Result<()> {
        for kind in [
            ModelKind::Mlp,
            ModelKind::Lstm,
            ModelKind::Transformer,
            ModelKind::Dynamite,
        ] {
            let cfg = PolicyConfig {
                kind,
                ..PolicyConfig::default()
            };
            let model = ActorCritic::new(&cfg, 3, &Device::Cpu)?;
            for (b, steps, shards) in [(200, 1, 3), (512, 1, 2), (130, 4, 2)] {
                if kind != ModelKind::Lstm && steps > 1 {
                    continue;
                }
                let x = input(kind, b, steps)?;
                let whole = model.forward_clamped(&x, None)?;
                let sharded = model.forward_sharded(&x, None, shards)?;
                close(&whole, &sharded, 1e-5)?;
                close(&sharded, &model.forward_sharded(&x, None, shards)?, 0.0)?;
            }
        }
        Ok(())
    }

    #[test]
    fn small_batches_are_not_split() -> Result<()> {
        let model = ActorCritic::new(&PolicyConfig::default(), 1, &Device::Cpu)?;
        let x = input(ModelKind::Mlp, 100, 1)?;
        close(
            &model.forward_clamped(&x, None)?,
            &model.forward_sharded(&x, None, 8)?,
            0.0,
        )
    }
}

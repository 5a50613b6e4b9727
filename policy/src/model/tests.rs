//! Model tests: gradients reach every variable, finite differences, masking, seeding.
use super::*;
use crate::gaussian::log_prob;

fn batch(b: usize, dim: usize, seed: u64) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..b * dim).map(|_| rng.random_range(-2.0..2.0)).collect();
    Tensor::from_vec(v, (b, dim), &Device::Cpu).expect("shape matches")
}

fn scalar_loss(model: &ActorCritic, obs: &Tensor, act: &Tensor) -> Result<Tensor> {
    let out = model.forward(obs)?;
    let lp = log_prob(&out.mean, model.log_std(), act)?.mean_all()?;
    lp + out.value.sqr()?.mean_all()?
}

fn history_input(b: usize, l: usize, seed: u64) -> Result<PolicyInput> {
    let obs = batch(b * l, 48, seed).reshape((b, l, 48))?;
    let prev_act = batch(b * l, 12, seed + 1).reshape((b, l, 12))?;
    // Each row's episode starts at a different token: earlier tokens are masked.
    let mask: Vec<f32> = (0..b * l)
        .map(|i| if i % l >= (i / l) % l { 1.0 } else { 0.0 })
        .collect();
    let mask = Tensor::from_vec(mask, (b, l), &Device::Cpu)?;
    Ok(PolicyInput::History { obs, prev_act, mask })
}

fn history_loss(model: &ActorCritic, input: &PolicyInput, act: &Tensor) -> Result<Tensor> {
    let out = model.forward_input(input)?;
    let mut loss = (log_prob(&out.mean, model.log_std(), act)?.mean_all()? + out.value.sqr()?.mean_all()?)?;
    if let Some(aux) = out.aux {
        loss = (loss + aux.sqr()?.mean_all()?)?;
    }
    Ok(loss)
}

#[test]
fn every_variable_of_every_model_receives_a_nonzero_gradient() -> Result<()> {
    let configs = [
        PolicyConfig::default(),
        PolicyConfig {
            kind: ModelKind::Transformer,
            ..Default::default()
        },
        PolicyConfig {
            kind: ModelKind::Dynamite,
            ..Default::default()
        },
        PolicyConfig {
            kind: ModelKind::Dynamite,
            latent: LatentKind::Single,
            ..Default::default()
        },
        PolicyConfig {
            kind: ModelKind::Lstm,
            ..Default::default()
        },
    ]
    .into_iter()
    .chain(
        // Every head layout of every history model (the trunk and latent heads must be trained
        // whatever the heads read).
        [
            HeadInput::ObsLatent,
            HeadInput::PooledLatent,
            HeadInput::Pooled,
            HeadInput::ObsPooled,
        ]
        .into_iter()
        .map(|heads| PolicyConfig {
            kind: ModelKind::Dynamite,
            heads: Some(heads),
            ..Default::default()
        })
        .chain([HeadInput::Pooled, HeadInput::ObsPooled].map(|heads| PolicyConfig {
            kind: ModelKind::Transformer,
            heads: Some(heads),
            ..Default::default()
        }))
        .chain([
            PolicyConfig {
                kind: ModelKind::Lstm,
                heads: Some(HeadInput::ObsPooled),
                ..Default::default()
            },
            PolicyConfig {
                kind: ModelKind::Lstm,
                heads: Some(HeadInput::ObsPooled),
                head_layers: Some(vec![64, 32]),
                ..Default::default()
            },
            PolicyConfig {
                kind: ModelKind::Dynamite,
                head_layers: Some(vec![64, 32]),
                ..Default::default()
            },
        ]),
    );
    let mut kinds_seen = std::collections::BTreeSet::new();
    for cfg in configs {
        kinds_seen.insert(format!("{:?}", cfg.kind));
        let model = ActorCritic::new(&cfg, 3, &Device::Cpu)?;
        let act = batch(8, 12, 2);
        let loss = if cfg.is_recurrent() {
            let (b, t) = (4, 2);
            let first = Tensor::from_vec(vec![1.0f32, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0], (b, t), &Device::Cpu)?;
            let input = PolicyInput::Sequence {
                obs: batch(b * t, 48, 5).reshape((b, t, 48))?,
                prev_act: batch(b * t, 12, 6).reshape((b, t, 12))?,
                first,
                h0: batch(b, 128, 7),
                c0: batch(b, 128, 8),
            };
            history_loss(&model, &input, &act)?
        } else if cfg.uses_history() {
            history_loss(&model, &history_input(8, cfg.history_len, 5)?, &act)?
        } else {
            scalar_loss(&model, &batch(8, 48, 1), &act)?
        };
        let grads = loss.backward()?;
        for (name, var) in model.named_vars() {
            let g = grads
                .get(&var)
                .unwrap_or_else(|| panic!("{:?}: `{name}` got no gradient", cfg.kind));
            let norm = g.sqr()?.sum_all()?.to_scalar::<f32>()?;
            assert!(
                norm > 0.0,
                "{:?} {:?}: `{name}` has a zero gradient",
                cfg.kind,
                cfg.heads
            );
        }
    }
    assert_eq!(kinds_seen.len(), 4, "every model kind is covered: {kinds_seen:?}");
    Ok(())
}

#[test]
fn the_heads_input_width_follows_the_head_layout() -> Result<()> {
    let width = |kind, heads| -> Result<usize> {
        let cfg = PolicyConfig {
            kind,
            heads,
            ..Default::default()
        };
        let model = ActorCritic::new(&cfg, 0, &Device::Cpu)?;
        let w = model
            .named_vars()
            .into_iter()
            .find(|(n, _)| n == "actor.0.weight")
            .map(|(_, v)| v.dims()[1])
            .expect("the actor has a first layer");
        Ok(w)
    };
    // The paper's DynaMITE: [o_t ; z] = 48 + 24.
    assert_eq!(width(ModelKind::Dynamite, None)?, 72);
    assert_eq!(width(ModelKind::Dynamite, Some(HeadInput::PooledLatent))?, 128 + 24);
    assert_eq!(width(ModelKind::Dynamite, Some(HeadInput::Pooled))?, 128);
    assert_eq!(width(ModelKind::Dynamite, Some(HeadInput::ObsPooled))?, 48 + 128);
    assert_eq!(width(ModelKind::Transformer, None)?, 128);
    // The LSTM: h_t, or [o_t ; h_t].
    assert_eq!(width(ModelKind::Lstm, None)?, 128);
    assert_eq!(width(ModelKind::Lstm, Some(HeadInput::ObsPooled))?, 48 + 128);
    Ok(())
}

/// `model.head_layers` gives the heads the hidden sizes it names, for the LSTM as for the history
/// models, and the action-mean layer is the last one (the one scaled by `output_gain`).
#[test]
fn the_head_layers_set_the_heads_depth_and_widths() -> Result<()> {
    for kind in [ModelKind::Lstm, ModelKind::Dynamite] {
        let cfg = PolicyConfig {
            kind,
            heads: Some(HeadInput::ObsPooled),
            head_layers: Some(vec![256, 256, 128]),
            ..Default::default()
        };
        let model = ActorCritic::new(&cfg, 0, &Device::Cpu)?;
        let shapes: std::collections::BTreeMap<String, Vec<usize>> = model
            .named_vars()
            .into_iter()
            .filter(|(n, _)| n.starts_with("actor.") && n.ends_with(".weight"))
            .map(|(n, v)| (n, v.dims().to_vec()))
            .collect();
        let expected: std::collections::BTreeMap<String, Vec<usize>> = [
            ("actor.0.weight", vec![256, 48 + 128]),
            ("actor.1.weight", vec![256, 256]),
            ("actor.2.weight", vec![128, 256]),
            ("actor.3.weight", vec![12, 128]),
        ]
        .into_iter()
        .map(|(n, d)| (n.to_string(), d))
        .collect();
        assert_eq!(shapes, expected, "{kind:?}");
        // The output layer starts small (output_gain 0.01): |w| <= 0.01 / sqrt(128).
        let out = var_named(model.varmap(), "actor.3.weight")?;
        let max = out.as_tensor().abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(max <= 0.01 / (128f32).sqrt() + 1e-7, "{kind:?}: {max}");
    }
    let empty = PolicyConfig {
        kind: ModelKind::Lstm,
        head_layers: Some(vec![]),
        ..Default::default()
    };
    let err = empty.validate().expect_err("no layers");
    assert!(err.contains("`model.head_layers`"), "{err}");
    Ok(())
}

#[test]
fn a_model_without_a_latent_refuses_heads_that_read_one() -> Result<()> {
    for kind in [ModelKind::Transformer, ModelKind::Lstm] {
        let cfg = PolicyConfig {
            kind,
            heads: Some(HeadInput::ObsLatent),
            ..Default::default()
        };
        let err = cfg.validate().expect_err("no latent to read");
        assert!(
            err.contains("`model.heads` = \"obs_latent\"") && err.contains("\"obs_pooled\""),
            "{err}"
        );
    }
    assert!(
        ActorCritic::new(
            &PolicyConfig {
                kind: ModelKind::Transformer,
                heads: Some(HeadInput::ObsLatent),
                ..Default::default()
            },
            0,
            &Device::Cpu
        )
        .is_err(),
        "a Transformer has no latent for its heads to read"
    );
    Ok(())
}

/// With the paper's bottleneck the heads see the history only through z: a different history
/// with the same current observation and the same z gives the same action and value. The
/// study code's `[h ; z]` heads do not have that property (the control).
#[test]
fn with_the_bottleneck_the_history_reaches_the_heads_only_through_the_latent() -> Result<()> {
    let run = |heads: HeadInput| -> Result<(f32, f32, f32)> {
        let cfg = PolicyConfig {
            kind: ModelKind::Dynamite,
            heads: Some(heads),
            output_gain: 1.0,
            ..Default::default()
        };
        let model = ActorCritic::new(&cfg, 3, &Device::Cpu)?;
        let (b, l) = (4, cfg.history_len);
        let obs = batch(b * l, 48, 5).reshape((b, l, 48))?;
        let prev_act = batch(b * l, 12, 6).reshape((b, l, 12))?;
        let mask = Tensor::ones((b, l), DType::F32, &Device::Cpu)?;
        // Another history: the first L-1 tokens differ, the current one (o_t, a_{t-1}) is kept.
        let other_past = batch(b * (l - 1), 48, 50).reshape((b, l - 1, 48))?;
        let obs2 = Tensor::cat(&[&other_past, &obs.narrow(1, l - 1, 1)?], 1)?;
        let a = PolicyInput::History {
            obs,
            prev_act: prev_act.clone(),
            mask: mask.clone(),
        };
        let b2 = PolicyInput::History {
            obs: obs2,
            prev_act,
            mask,
        };
        // Hold z at the same values in both passes.
        let z = LatentClamp {
            start: 0,
            values: (0..cfg.latent_dim()).map(|i| (i as f32 * 0.37).sin() * 0.8).collect(),
        };
        let (out_a, out_b) = (
            model.forward_clamped(&a, Some(&z))?,
            model.forward_clamped(&b2, Some(&z))?,
        );
        let free_a = model.forward_input(&a)?;
        let free_b = model.forward_input(&b2)?;
        let max = |x: Tensor| -> Result<f32> { x.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>() };
        Ok((
            max((out_a.mean - out_b.mean)?)?,
            max((out_a.value - out_b.value)?)?,
            max((free_a.features.expect("z") - free_b.features.expect("z"))?)?,
        ))
    };
    let (d_act, d_value, d_z) = run(HeadInput::ObsLatent)?;
    assert!(d_z > 1e-3, "the other history must change z when it is free: {d_z}");
    assert!(
        d_act == 0.0 && d_value == 0.0,
        "h leaked past the bottleneck: {d_act}, {d_value}"
    );
    let (d_act, _, _) = run(HeadInput::PooledLatent)?;
    assert!(d_act > 1e-3, "the [h ; z] heads see the history directly: {d_act}");
    Ok(())
}

#[test]
fn masked_tokens_do_not_change_the_output() -> Result<()> {
    let cfg = PolicyConfig {
        kind: ModelKind::Dynamite,
        ..Default::default()
    };
    let model = ActorCritic::new(&cfg, 3, &Device::Cpu)?;
    let PolicyInput::History { obs, prev_act, mask } = history_input(4, 8, 9)? else {
        unreachable!()
    };
    let out1 = model.forward_input(&PolicyInput::History {
        obs: obs.clone(),
        prev_act: prev_act.clone(),
        mask: mask.clone(),
    })?;
    // Overwrite every masked token with garbage.
    let keep = mask.unsqueeze(2)?;
    let garbage = (obs.ones_like()? * 77.0)?;
    let obs2 = (obs.broadcast_mul(&keep)? + garbage.broadcast_mul(&(1.0 - &keep)?)?)?;
    let out2 = model.forward_input(&PolicyInput::History {
        obs: obs2,
        prev_act,
        mask,
    })?;
    let d = (out1.mean - out2.mean)?.abs()?.max_all()?.to_scalar::<f32>()?;
    assert!(d < 1e-5, "masked tokens leaked into the output: {d}");
    Ok(())
}

#[test]
fn every_trainable_variable_receives_a_nonzero_gradient() -> Result<()> {
    let model = ActorCritic::new(&PolicyConfig::default(), 3, &Device::Cpu)?;
    let (obs, act) = (batch(16, 48, 1), batch(16, 12, 2));
    let grads = scalar_loss(&model, &obs, &act)?.backward()?;
    for (name, var) in model.named_vars() {
        let g = grads.get(&var).unwrap_or_else(|| panic!("`{name}` got no gradient"));
        assert!(g.dims() == var.dims());
        let norm = g.sqr()?.sum_all()?.to_scalar::<f32>()?;
        assert!(norm > 0.0, "`{name}` has a zero gradient");
    }
    Ok(())
}

#[test]
fn gradients_match_finite_differences() -> Result<()> {
    let cfg = PolicyConfig {
        hidden: vec![16, 8],
        ..Default::default()
    };
    let model = ActorCritic::new(&cfg, 5, &Device::Cpu)?;
    let (obs, act) = (batch(8, 48, 3), batch(8, 12, 4));
    let grads = scalar_loss(&model, &obs, &act)?.backward()?;
    for (name, var) in model.named_vars() {
        let g: Vec<f32> = grads.get(&var).expect("gradient exists").flatten_all()?.to_vec1()?;
        let base: Vec<f32> = var.flatten_all()?.to_vec1()?;
        let i = g
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .map(|(i, _)| i)
            .unwrap_or(0);
        let eps = 1e-2f32;
        let eval = |delta: f32| -> Result<f32> {
            let mut p = base.clone();
            p[i] += delta;
            var.set(&Tensor::from_vec(p, var.dims(), &Device::Cpu)?)?;
            scalar_loss(&model, &obs, &act)?.to_scalar::<f32>()
        };
        let fd = (eval(eps)? - eval(-eps)?) / (2.0 * eps);
        var.set(&Tensor::from_vec(base, var.dims(), &Device::Cpu)?)?;
        assert!(
            (fd - g[i]).abs() <= 0.02 * g[i].abs().max(1e-2),
            "`{name}`[{i}]: autograd {} vs fd {fd}",
            g[i]
        );
    }
    Ok(())
}

#[test]
fn same_seed_gives_the_same_initial_weights_and_small_action_means() -> Result<()> {
    let a = ActorCritic::new(&PolicyConfig::default(), 9, &Device::Cpu)?;
    let b = ActorCritic::new(&PolicyConfig::default(), 9, &Device::Cpu)?;
    for ((na, va), (_, vb)) in a.named_vars().iter().zip(b.named_vars()) {
        let (x, y): (Vec<f32>, Vec<f32>) = (va.flatten_all()?.to_vec1()?, vb.flatten_all()?.to_vec1()?);
        assert_eq!(x, y, "{na}");
    }
    let mean = a
        .forward(&batch(32, 48, 7))?
        .mean
        .abs()?
        .max_all()?
        .to_scalar::<f32>()?;
    assert!(mean < 0.1, "output gain keeps initial means small: {mean}");
    Ok(())
}

/// An intervention replaces exactly the clamped latent dimensions, and the heads see it.
#[test]
fn a_latent_clamp_replaces_its_dimensions_and_changes_the_action() -> Result<()> {
    let z = Tensor::from_vec((0..12).map(|x| x as f32).collect::<Vec<_>>(), (2, 6), &Device::Cpu)?;
    let clamp = LatentClamp {
        start: 2,
        values: vec![-1.0, -2.0],
    };
    let out: Vec<Vec<f32>> = clamp.apply(&z)?.to_vec2()?;
    assert_eq!(
        out,
        vec![
            vec![0.0, 1.0, -1.0, -2.0, 4.0, 5.0],
            vec![6.0, 7.0, -1.0, -2.0, 10.0, 11.0]
        ]
    );
    let cfg = PolicyConfig {
        kind: ModelKind::Dynamite,
        output_gain: 1.0,
        ..PolicyConfig::default()
    };
    let model = ActorCritic::new(&cfg, 3, &Device::Cpu)?;
    let input = history_input(4, cfg.history_len, 5)?;
    let free = model.forward_input(&input)?;
    let friction = LatentClamp {
        start: 0,
        values: vec![0.9; 4],
    };
    let held = model.forward_clamped(&input, Some(&friction))?;
    let z_held: Vec<Vec<f32>> = held.features.as_ref().expect("latent").to_vec2()?;
    let z_free: Vec<Vec<f32>> = free.features.as_ref().expect("latent").to_vec2()?;
    assert!(z_held.iter().all(|r| r[..4] == [0.9; 4]) && z_held[0][4..] == z_free[0][4..]);
    let diff = (held.mean - free.mean)?.abs()?.sum_all()?.to_scalar::<f32>()?;
    assert!(
        diff > 1e-3,
        "clamping the friction subspace changed the action by {diff}"
    );
    Ok(())
}

/// An LSTM with `[o_t ; h_t]` heads gives, over a multi-step sequence, the action means and
/// values of stepping it one step at a time with the state carried: each step's o_t meets its
/// own h_t in the time-major rows (a batch-major o_t would pair another sequence's h_t).
#[test]
fn an_lstm_with_obs_heads_pairs_each_step_with_its_own_observation() -> Result<()> {
    let cfg = PolicyConfig {
        kind: ModelKind::Lstm,
        heads: Some(HeadInput::ObsPooled),
        output_gain: 1.0,
        ..Default::default()
    };
    let model = ActorCritic::new(&cfg, 4, &Device::Cpu)?;
    let (b, t, h) = (3, 4, cfg.d_model);
    let obs = batch(b * t, 48, 11).reshape((b, t, 48))?;
    let prev_act = batch(b * t, 12, 12).reshape((b, t, 12))?;
    let zeros = Tensor::zeros((b, h), DType::F32, &Device::Cpu)?;
    let whole = model.forward_input(&PolicyInput::Sequence {
        obs: obs.clone(),
        prev_act: prev_act.clone(),
        first: Tensor::zeros((b, t), DType::F32, &Device::Cpu)?,
        h0: zeros.clone(),
        c0: zeros.clone(),
    })?;
    let (mut hs, mut cs) = (zeros.clone(), zeros);
    for step in 0..t {
        let out = model.forward_input(&PolicyInput::Sequence {
            obs: obs.narrow(1, step, 1)?,
            prev_act: prev_act.narrow(1, step, 1)?,
            first: Tensor::zeros((b, 1), DType::F32, &Device::Cpu)?,
            h0: hs,
            c0: cs,
        })?;
        // Rows t * B + b of the whole sequence's time-major outputs.
        let mean = whole.mean.narrow(0, step * b, b)?;
        let value = whole.value.narrow(0, step * b, b)?;
        let d_mean = (&mean - &out.mean)?.abs()?.max_all()?.to_scalar::<f32>()?;
        let d_value = (&value - &out.value)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d_mean < 1e-5 && d_value < 1e-5, "step {step}: {d_mean} {d_value}");
        (hs, cs) = out.state.expect("an LSTM returns its state");
    }
    Ok(())
}

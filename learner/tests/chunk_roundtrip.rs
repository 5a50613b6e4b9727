//! The bus must not change what the learner trains on: a rollout sent as a `TrajectoryChunk`
//! (split over two actors, encoded, decoded, validated, reassembled) gives bitwise the PPO
//! batch the single-process trainer builds from the same rollout — for the MLP, DynaMITE (with
//! history prefixes and episode boundaries) and the LSTM (chunk-start state, time-outs).

use actor::Collector;
use actor::chunk::{ChunkOrigin, to_chunk};
use candle_core::{Device, Tensor};
use learner::PpoConfig;
use policy::{ActorCritic, ModelKind, ObsNormalizer, PolicyConfig, PolicyInput};
use prost::Message;
use proto::Header;
use proto::validate::{ChunkShape, Expect, Limits, decode_chunk};
use sim::SimConfig;

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("f32 tensor")
        .iter()
        .map(|x| x.to_bits())
        .collect()
}

fn input_bits(i: &PolicyInput) -> Vec<Vec<u32>> {
    match i {
        PolicyInput::Obs(o) => vec![bits(o)],
        PolicyInput::History { obs, prev_act, mask } => vec![bits(obs), bits(prev_act), bits(mask)],
        PolicyInput::Sequence {
            obs,
            prev_act,
            first,
            h0,
            c0,
        } => vec![bits(obs), bits(prev_act), bits(first), bits(h0), bits(c0)],
    }
}

fn sim_config() -> SimConfig {
    let mut cfg = SimConfig::default();
    // Short episodes so time-outs and resets fall inside the chunks.
    cfg.task.episode_length_s = 0.3;
    cfg
}

fn roundtrip(model_cfg: PolicyConfig) -> anyhow::Result<()> {
    let (n, t) = (4, 12);
    let model = ActorCritic::new(&model_cfg, 3, &Device::Cpu)?;
    let mut norm = ObsNormalizer::new(sim::OBS_DIM);
    let history_len = if model_cfg.uses_history() {
        model_cfg.history_len
    } else {
        0
    };
    let shape = ChunkShape {
        obs_dim: sim::OBS_DIM,
        act_dim: sim::ACT_DIM,
        n_targets: if model_cfg.kind == ModelKind::Dynamite { 11 } else { 0 },
        history_len,
        hidden: if model_cfg.is_recurrent() { model_cfg.d_model } else { 0 },
        steps: t,
        max_envs: n,
        bounds: learner::service::chunk_bounds(&sim_config(), PpoConfig::default().gamma),
    };
    let header = Header::new("r", 9);
    let expect = Expect {
        run_id: "r".into(),
        config_hash: 9,
        limits: Limits::default(),
    };
    let encode = |part: &actor::Rollout, seq: u64, env_offset: usize| -> anyhow::Result<proto::TrajectoryChunk> {
        let origin = ChunkOrigin {
            header: &header,
            actor_id: "a0",
            seq,
            policy_version: 0,
            env_offset,
            diverged_total: 0,
        };
        let bytes = to_chunk(part, &origin, history_len).encode_to_vec();
        Ok(decode_chunk(&bytes, &expect, &shape)?)
    };
    // One actor over all columns, and two actors over halves of them (batched inference rounds
    // differently at another batch size, so the halves are compared column by column with
    // their own rollouts, not with the whole).
    let mut whole = Collector::new(sim_config(), &model_cfg, n, t, 5, 0, 1)?;
    let mut halves = [
        Collector::new(sim_config(), &model_cfg, n / 2, t, 5, 0, 1)?,
        Collector::new(sim_config(), &model_cfg, n / 2, t, 5, n / 2, 1)?,
    ];
    // Two rollouts: the second starts with a history prefix / recurrent state from the first.
    for round in 0..2 {
        let r = whole.collect(&model, &norm)?;
        assert!(
            r.storage.episode_end.iter().any(|&e| e),
            "episodes end inside the chunk"
        );
        let single = encode(&r, round, 0)?;
        let assembled = learner::ingest::assemble(&[&single], history_len, sim::OBS_DIM, sim::ACT_DIM);
        let log_std: Vec<f32> = model.log_std().to_vec1()?;
        let cfg = PpoConfig::default();
        let direct = learner::to_batch(&r.storage, &norm, &r.last_values, &log_std, &cfg)?;
        let via_bus = learner::to_batch(&assembled.storage, &norm, &assembled.last_values, &log_std, &cfg)?;
        assert!(input_bits(&direct.input) == input_bits(&via_bus.input), "inputs differ");
        for (name, a, b) in [
            ("actions", &direct.actions, &via_bus.actions),
            ("log-probs", &direct.old_log_prob, &via_bus.old_log_prob),
            ("values", &direct.old_values, &via_bus.old_values),
            ("means", &direct.old_mean, &via_bus.old_mean),
            ("advantages", &direct.advantages, &via_bus.advantages),
            ("returns", &direct.returns, &via_bus.returns),
        ] {
            assert!(bits(a) == bits(b), "{name} differ");
        }
        match (&direct.targets, &via_bus.targets) {
            (Some((a, m)), Some((b, k))) => {
                assert!(bits(a) == bits(b) && bits(m) == bits(k), "targets differ");
            }
            (None, None) => assert_ne!(model_cfg.kind, ModelKind::Dynamite),
            _ => panic!("targets present on one side only"),
        }
        // Two actors: each assembled column is that actor's column.
        let parts: Vec<actor::Rollout> = halves
            .iter_mut()
            .map(|c| c.collect(&model, &norm))
            .collect::<Result<_, _>>()?;
        let chunks = [encode(&parts[1], round, n / 2)?, encode(&parts[0], round, 0)?];
        let merged = learner::ingest::assemble(&[&chunks[0], &chunks[1]], history_len, sim::OBS_DIM, sim::ACT_DIM);
        let m = &merged.storage;
        for col in 0..n {
            let (part, c) = (&parts[col / (n / 2)].storage, col % (n / 2));
            for step in 0..t {
                let (i, k) = (step * n + col, step * (n / 2) + c);
                let od = sim::OBS_DIM;
                assert_eq!(&m.obs[i * od..(i + 1) * od], &part.obs[k * od..(k + 1) * od]);
                assert_eq!(m.rewards[i].to_bits(), part.rewards[k].to_bits());
                assert_eq!(m.log_probs[i].to_bits(), part.log_probs[k].to_bits());
                assert_eq!(
                    (m.terminated[i], m.episode_end[i]),
                    (part.terminated[k], part.episode_end[k])
                );
                assert_eq!(m.timeout_values[i].to_bits(), part.timeout_values[k].to_bits());
            }
            assert_eq!(
                merged.last_values[col].to_bits(),
                parts[col / (n / 2)].last_values[c].to_bits()
            );
        }
        norm.update(&r.storage.obs);
    }
    Ok(())
}

#[test]
fn mlp_batches_survive_the_bus() -> anyhow::Result<()> {
    roundtrip(PolicyConfig::default())
}

#[test]
fn dynamite_batches_survive_the_bus() -> anyhow::Result<()> {
    roundtrip(PolicyConfig {
        kind: ModelKind::Dynamite,
        ..PolicyConfig::default()
    })
}

#[test]
fn lstm_batches_survive_the_bus() -> anyhow::Result<()> {
    roundtrip(PolicyConfig {
        kind: ModelKind::Lstm,
        ..PolicyConfig::default()
    })
}

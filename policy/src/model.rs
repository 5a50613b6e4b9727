//! The actor-critic models and their configuration. Parameter names (the `VarBuilder` paths)
//! are the safetensors keys.

use candle_core::{D, DType, Device, Result, Tensor, Var};
use candle_nn::{Module, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::mlp::MlpStack;
use crate::transformer::{EncoderDims, HistoryEncoder};

/// Which encoder a policy uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// Feed-forward over the current observation.
    Mlp,
    /// Transformer over the (o_t, a_{t-1}) history.
    Transformer,
    /// The Transformer trunk with a tanh latent split into factor subspaces.
    Dynamite,
    /// An LSTM over (o_t, a_{t-1}) inputs, carrying its state across steps of an episode.
    Lstm,
}

/// How the DynaMITE latent is organized.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatentKind {
    /// One head per factor (friction 4, mass 6, motor 6, contact 4, delay 4).
    Factorized,
    /// One 24-d latent with one auxiliary head over all targets (`single_latent`).
    Single,
}

/// What the policy and value heads of a history model (or the LSTM) read.
///
/// The study's paper feeds DynaMITE's heads "the latent z concatenated with the current
/// observation o_t" (`obs_latent`); its code feeds them the pooled history features and z
/// (`pooled_latent`), which makes z no bottleneck. The factorial's "no bottleneck" cells read the
/// pooled features (`pooled`); `obs_pooled` adds o_t to them, so that the bottleneck factor can
/// be read apart from "the heads see o_t directly". The LSTM's "pooled" features are its hidden
/// state h_t: without `heads` it reads `pooled` (the study's LSTM), and `[o_t ; h_t]` with
/// `obs_pooled`, which gives its heads the current observation as directly as the MLP's; the
/// `lstm` preset sets `obs_pooled` (ARCHITECTURE.md, "The LSTM: where it leaves the study").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeadInput {
    /// `[o_t ; z]`: the normalized current observation and the latent (the paper's DynaMITE).
    ObsLatent,
    /// `[h ; z]`: the pooled history features and the latent (as in the study's code).
    PooledLatent,
    /// `h`: the pooled history features (Transformer, `aux_only`).
    Pooled,
    /// `[o_t ; h]`: the current observation and the pooled features.
    ObsPooled,
}

impl HeadInput {
    /// Every value, for error messages.
    pub const ALL: [&'static str; 4] = ["obs_latent", "pooled_latent", "pooled", "obs_pooled"];

    /// The name a configuration uses (`ALL`'s order is the variants' order).
    pub fn name(self) -> &'static str {
        Self::ALL[self as usize]
    }

    /// Whether the heads read the latent (so that clamping it can change the action).
    pub fn reads_latent(self) -> bool {
        matches!(self, Self::ObsLatent | Self::PooledLatent)
    }

    /// Whether the heads read the current observation directly.
    pub fn reads_obs(self) -> bool {
        matches!(self, Self::ObsLatent | Self::ObsPooled)
    }

    /// Whether the heads read the pooled history features.
    pub fn reads_pooled(self) -> bool {
        !matches!(self, Self::ObsLatent)
    }

    /// Width of the heads' input.
    pub fn width(self, obs_dim: usize, d_model: usize, z_dim: usize) -> usize {
        let mut w = 0;
        if self.reads_obs() {
            w += obs_dim;
        }
        if self.reads_pooled() {
            w += d_model;
        }
        if self.reads_latent() {
            w += z_dim;
        }
        w
    }
}

/// The widest layer a configuration may ask for (a larger one is a typo, and would not fit).
pub const MAX_WIDTH: usize = 16_384;

/// Model hyperparameters (stored with every checkpoint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Encoder.
    pub kind: ModelKind,
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Hidden sizes of the MLP policy and value networks.
    pub hidden: Vec<usize>,
    /// Initial log standard deviation of the action distribution.
    pub init_log_std: f32,
    /// Gain applied to the action-mean output layer at initialization.
    pub output_gain: f32,
    /// History length L of the history models.
    pub history_len: usize,
    /// Transformer width.
    pub d_model: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// Feed-forward width.
    pub ff_dim: usize,
    /// Encoder layers.
    pub n_layers: usize,
    /// Hidden width of the policy/value heads of the history models and the LSTM (one layer,
    /// as in the study), unless `head_layers` is set (the `lstm` and the history models' presets
    /// set it, to the MLP's networks).
    pub head_hidden: usize,
    /// The heads' hidden sizes where they are not the study's one layer of `head_hidden`: e.g.
    /// the MLP's `[256, 256, 128]`, so that the LSTM's heads over `[o_t ; h_t]` are the MLP's
    /// networks with a memory beside them. `None`: `[head_hidden]`.
    pub head_layers: Option<Vec<usize>>,
    /// DynaMITE latent organization.
    pub latent: LatentKind,
    /// Latent size per factor (DynaMITE; their sum for `single`).
    pub factor_latent_dims: Vec<usize>,
    /// Auxiliary targets per factor (the simulator's factor contract).
    pub factor_target_dims: Vec<usize>,
    /// What the policy and value heads read; `None` is the kind's default: `obs_latent` for
    /// DynaMITE (the paper), `pooled` for the Transformer and the LSTM (whose "pooled" features
    /// are its hidden state h_t; `obs_pooled` gives its heads `[o_t ; h_t]`). Ignored by the MLP.
    pub heads: Option<HeadInput>,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            kind: ModelKind::Mlp,
            obs_dim: 48,
            act_dim: 12,
            hidden: vec![256, 256, 128],
            init_log_std: 0.0,
            output_gain: 0.01,
            history_len: 8,
            d_model: 128,
            n_heads: 4,
            ff_dim: 256,
            n_layers: 2,
            head_hidden: 128,
            head_layers: None,
            latent: LatentKind::Factorized,
            factor_latent_dims: vec![4, 6, 6, 4, 4],
            factor_target_dims: vec![1, 4, 3, 2, 1],
            heads: None,
        }
    }
}

impl PolicyConfig {
    /// Whether the model reads a history window (Transformer, DynaMITE).
    pub fn uses_history(&self) -> bool {
        matches!(self.kind, ModelKind::Transformer | ModelKind::Dynamite)
    }

    /// Whether the model is recurrent (LSTM).
    pub fn is_recurrent(&self) -> bool {
        self.kind == ModelKind::Lstm
    }

    /// Total number of auxiliary targets.
    pub fn n_targets(&self) -> usize {
        self.factor_target_dims.iter().sum()
    }

    /// Size of the DynaMITE latent.
    pub fn latent_dim(&self) -> usize {
        self.factor_latent_dims.iter().sum()
    }

    /// The hidden sizes of the policy and value heads (history models and the LSTM).
    pub fn head_hidden_sizes(&self) -> Vec<usize> {
        self.head_layers.clone().unwrap_or_else(|| vec![self.head_hidden])
    }

    /// Drops `heads` where it says `pooled` (h_t) and `head_layers` where it is the one layer of
    /// `head_hidden`, each on its own: the study's LSTM heads spelled out are then written, and
    /// compared, as the runs started before those keys wrote them (their absence), so that a
    /// configuration or checkpoint asking for them explicitly resumes those runs.
    pub fn forget_study_lstm_heads(&mut self) {
        if self.heads == Some(HeadInput::Pooled) {
            self.heads = None;
        }
        self.forget_study_head_layers();
    }

    /// Drops `head_layers` where it is the study's one layer of `head_hidden` (any kind but the
    /// MLP, which has no such heads): runs started before the presets set the MLP's networks as
    /// heads wrote no `head_layers`, and `--set 'model.head_layers=[128]'` resumes them.
    pub fn forget_study_head_layers(&mut self) {
        if self.kind != ModelKind::Mlp && self.head_layers.as_deref() == Some(&[self.head_hidden][..]) {
            self.head_layers = None;
        }
    }

    /// What the heads read, the kind's default resolved.
    pub fn head_input(&self) -> HeadInput {
        self.heads.unwrap_or(match self.kind {
            ModelKind::Dynamite => HeadInput::ObsLatent,
            _ => HeadInput::Pooled,
        })
    }

    /// Checks the sizes (each a positive width; the attention heads divide the width; at most
    /// [`MAX_WIDTH`] wide) and that the head input fits the model kind (only DynaMITE has a
    /// latent to read). The error names the key and what is allowed.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let size = |key: &str, v: usize| -> std::result::Result<(), String> {
            if v == 0 || v > MAX_WIDTH {
                return Err(format!("invalid config `model.{key}` = {v}: allowed 1..={MAX_WIDTH}"));
            }
            Ok(())
        };
        if self.kind == ModelKind::Mlp {
            if self.hidden.is_empty() {
                return Err("invalid config `model.hidden` = []: allowed one or more layer widths".into());
            }
            for (i, &h) in self.hidden.iter().enumerate() {
                size(&format!("hidden[{i}]"), h)?;
            }
        }
        if self.uses_history() {
            size("history_len", self.history_len)?;
            size("d_model", self.d_model)?;
            size("ff_dim", self.ff_dim)?;
            size("head_hidden", self.head_hidden)?;
            if self.n_layers == 0 || self.n_layers > 64 {
                return Err(format!(
                    "invalid config `model.n_layers` = {}: allowed 1..=64",
                    self.n_layers
                ));
            }
            if self.n_heads == 0 || !self.d_model.is_multiple_of(self.n_heads) {
                return Err(format!(
                    "invalid config `model.n_heads` = {}: allowed a divisor of model.d_model = {} (>= 1)",
                    self.n_heads, self.d_model
                ));
            }
        }
        if self.kind == ModelKind::Lstm {
            size("d_model", self.d_model)?;
            size("head_hidden", self.head_hidden)?;
        }
        if let Some(layers) = self.head_layers.as_ref().filter(|_| self.kind != ModelKind::Mlp) {
            if layers.is_empty() {
                return Err("invalid config `model.head_layers` = []: allowed one or more layer widths".into());
            }
            for (i, &h) in layers.iter().enumerate() {
                size(&format!("head_layers[{i}]"), h)?;
            }
        }
        if self.kind == ModelKind::Dynamite {
            if self.factor_latent_dims.len() != self.factor_target_dims.len() {
                return Err(format!(
                    "invalid config `model.factor_latent_dims` = {:?}: allowed one size per factor ({} factors)",
                    self.factor_latent_dims,
                    self.factor_target_dims.len()
                ));
            }
            for (i, &d) in self.factor_latent_dims.iter().enumerate() {
                size(&format!("factor_latent_dims[{i}]"), d)?;
            }
        }
        for (key, v) in [("init_log_std", self.init_log_std), ("output_gain", self.output_gain)] {
            if !v.is_finite() {
                return Err(format!("invalid config `model.{key}` = {v}: allowed a finite number"));
            }
        }
        let heads = self.head_input();
        if heads.reads_latent() && self.kind != ModelKind::Dynamite {
            return Err(format!(
                "invalid config `model.heads` = \"{}\": it reads a latent, which only `kind = \"dynamite\"` has; allowed for \
                 {:?}: \"pooled\", \"obs_pooled\"",
                heads.name(),
                self.kind
            ));
        }
        Ok(())
    }
}

/// A model input: the current observation, or a history window.
#[derive(Debug, Clone)]
pub enum PolicyInput {
    /// Normalized observations `[B, obs]`.
    Obs(Tensor),
    /// Normalized observations `[B, L, obs]`, previous actions `[B, L, act]` and the validity
    /// mask `[B, L]` (token t = (o_t, a_{t-1}); the last token is the current step).
    History {
        /// Observations.
        obs: Tensor,
        /// Previous actions.
        prev_act: Tensor,
        /// Validity mask (1 valid, 0 padding or another episode).
        mask: Tensor,
    },
    /// Recurrent input: `T` steps of `B` sequences, normalized observations `[B, T, obs]`,
    /// previous actions `[B, T, act]`, episode-start flags `[B, T]` (the state is zeroed before a
    /// flagged step) and the state at the first step, `h0`, `c0` `[B, hidden]`. Outputs are
    /// time-major: row `t * B + b`.
    Sequence {
        /// Observations.
        obs: Tensor,
        /// Previous actions.
        prev_act: Tensor,
        /// Episode-start flags.
        first: Tensor,
        /// Initial hidden state.
        h0: Tensor,
        /// Initial cell state.
        c0: Tensor,
    },
}

/// Latent dimensions held at fixed values (an intervention).
#[derive(Debug, Clone, PartialEq)]
pub struct LatentClamp {
    /// First clamped dimension.
    pub start: usize,
    /// The values of dimensions `start..start + values.len()`.
    pub values: Vec<f32>,
}

impl LatentClamp {
    /// `z` `[B, D]` with the clamped dimensions replaced.
    pub fn apply(&self, z: &Tensor) -> Result<Tensor> {
        let (b, d) = z.dims2()?;
        let len = self.values.len();
        let fixed = Tensor::from_vec(self.values.clone(), (1, len), z.device())?.broadcast_as((b, len))?;
        let mut parts = Vec::with_capacity(3);
        if self.start > 0 {
            parts.push(z.narrow(1, 0, self.start)?);
        }
        parts.push(fixed.contiguous()?);
        if self.start + len < d {
            parts.push(z.narrow(1, self.start + len, d - self.start - len)?);
        }
        Tensor::cat(&parts, 1)
    }
}

/// What a forward pass produces for a batch.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// Action means `[B, A]`.
    pub mean: Tensor,
    /// Values `[B]`.
    pub value: Tensor,
    /// The latent `[B, 24]` (DynaMITE) or pooled features (Transformer).
    pub features: Option<Tensor>,
    /// Predicted normalized factor targets `[B, n_targets]` (DynaMITE).
    pub aux: Option<Tensor>,
    /// The recurrent state after the last step, `(h, c)` `[B, hidden]` (LSTM).
    pub state: Option<(Tensor, Tensor)>,
}

/// The latent heads and their auxiliary decoders.
struct Latent {
    heads: Vec<MlpStack>,
    aux_heads: Vec<MlpStack>,
}

impl Latent {
    /// The latent `[B, 24]` (each subspace `tanh` of its head over the pooled features) and the
    /// auxiliary predictions `[B, n_targets]` decoded from each subspace.
    fn forward(&self, pooled: &Tensor) -> Result<(Tensor, Tensor)> {
        let zs = self
            .heads
            .iter()
            .map(|h| h.forward(pooled)?.tanh())
            .collect::<Result<Vec<_>>>()?;
        let preds = zs
            .iter()
            .zip(&self.aux_heads)
            .map(|(z, a)| a.forward(z))
            .collect::<Result<Vec<_>>>()?;
        Ok((Tensor::cat(&zs, D::Minus1)?, Tensor::cat(&preds, D::Minus1)?))
    }
}

enum Body {
    Mlp {
        actor: MlpStack,
        critic: MlpStack,
    },
    Lstm {
        embed: candle_nn::Linear,
        lstm: crate::lstm::Lstm,
        actor: MlpStack,
        critic: MlpStack,
    },
    History {
        encoder: HistoryEncoder,
        latent: Option<Latent>,
        actor: MlpStack,
        critic: MlpStack,
    },
}

/// An actor-critic with a Gaussian head and a learned state-independent log-std.
pub struct ActorCritic {
    cfg: PolicyConfig,
    varmap: VarMap,
    body: Body,
    log_std: Var,
}

impl std::fmt::Debug for ActorCritic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ActorCritic")
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}

fn build_latent(cfg: &PolicyConfig, vb: VarBuilder) -> Result<Latent> {
    let (latent_dims, target_dims) = match cfg.latent {
        LatentKind::Factorized => (cfg.factor_latent_dims.clone(), cfg.factor_target_dims.clone()),
        LatentKind::Single => (vec![cfg.factor_latent_dims.iter().sum()], vec![cfg.n_targets()]),
    };
    let heads = latent_dims
        .iter()
        .enumerate()
        .map(|(i, &d)| MlpStack::new(cfg.d_model, &[64], d, vb.pp(format!("latent{i}"))))
        .collect::<Result<_>>()?;
    let aux_heads = latent_dims
        .iter()
        .zip(&target_dims)
        .enumerate()
        .map(|(i, (&d, &t))| MlpStack::new(d, &[32], t, vb.pp(format!("aux{i}"))))
        .collect::<Result<_>>()?;
    Ok(Latent { heads, aux_heads })
}

impl ActorCritic {
    /// A freshly initialized model; every weight is drawn from a ChaCha stream seeded by `seed`.
    pub fn new(cfg: &PolicyConfig, seed: u64, device: &Device) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let (body, actor_out) = match cfg.kind {
            ModelKind::Mlp => {
                let actor = MlpStack::new(cfg.obs_dim, &cfg.hidden, cfg.act_dim, vb.pp("actor"))?;
                let critic = MlpStack::new(cfg.obs_dim, &cfg.hidden, 1, vb.pp("critic"))?;
                (
                    Body::Mlp { actor, critic },
                    format!("actor.{}.weight", cfg.hidden.len()),
                )
            }
            ModelKind::Lstm => {
                cfg.validate().map_err(candle_core::Error::Msg)?;
                let h = cfg.d_model;
                let embed = candle_nn::linear(cfg.obs_dim + cfg.act_dim, h, vb.pp("embed"))?;
                let lstm = crate::lstm::Lstm::new(h, h, vb.pp("lstm"))?;
                let head_in = cfg.head_input().width(cfg.obs_dim, h, 0);
                let sizes = cfg.head_hidden_sizes();
                let actor = MlpStack::new(head_in, &sizes, cfg.act_dim, vb.pp("actor"))?;
                let critic = MlpStack::new(head_in, &sizes, 1, vb.pp("critic"))?;
                (
                    Body::Lstm {
                        embed,
                        lstm,
                        actor,
                        critic,
                    },
                    format!("actor.{}.weight", sizes.len()),
                )
            }
            ModelKind::Transformer | ModelKind::Dynamite => {
                let dims = EncoderDims {
                    obs_dim: cfg.obs_dim,
                    act_dim: cfg.act_dim,
                    history_len: cfg.history_len,
                    d_model: cfg.d_model,
                    n_heads: cfg.n_heads,
                    ff_dim: cfg.ff_dim,
                    n_layers: cfg.n_layers,
                };
                let encoder = HistoryEncoder::new(dims, vb.pp("encoder"))?;
                let latent = (cfg.kind == ModelKind::Dynamite)
                    .then(|| build_latent(cfg, vb.pp("latent")))
                    .transpose()?;
                cfg.validate().map_err(candle_core::Error::Msg)?;
                let head_in = cfg.head_input().width(cfg.obs_dim, cfg.d_model, cfg.latent_dim());
                let sizes = cfg.head_hidden_sizes();
                let actor = MlpStack::new(head_in, &sizes, cfg.act_dim, vb.pp("actor"))?;
                let critic = MlpStack::new(head_in, &sizes, 1, vb.pp("critic"))?;
                (
                    Body::History {
                        encoder,
                        latent,
                        actor,
                        critic,
                    },
                    format!("actor.{}.weight", sizes.len()),
                )
            }
        };
        let log_std_init = candle_nn::Init::Const(cfg.init_log_std as f64);
        vb.get_with_hints(cfg.act_dim, "log_std", log_std_init)?;
        seeded_init(&varmap, seed, cfg.d_model, device)?;
        // Small initial action means: the policy starts close to the default pose.
        let out = var_named(&varmap, &actor_out)?;
        out.set(&(out.as_tensor() * cfg.output_gain as f64)?)?;
        let log_std = var_named(&varmap, "log_std")?;
        Ok(Self {
            cfg: cfg.clone(),
            varmap,
            body,
            log_std,
        })
    }

    /// The model's configuration.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// All trainable variables, sorted by name.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        find_var(&self.varmap, "")
    }

    /// The variable map (for saving and loading).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Log-std `[A]`.
    pub fn log_std(&self) -> &Tensor {
        self.log_std.as_tensor()
    }

    /// Forward pass.
    pub fn forward_input(&self, input: &PolicyInput) -> Result<PolicyOutput> {
        self.forward_clamped(input, None)
    }

    /// A forward pass with latent dimensions `clamp.dims` replaced by `clamp.values` before the
    /// policy and value heads (an intervention on a factor subspace; DynaMITE only — other
    /// models ignore it).
    pub fn forward_clamped(&self, input: &PolicyInput, clamp: Option<&LatentClamp>) -> Result<PolicyOutput> {
        match (&self.body, input) {
            (Body::Mlp { actor, critic }, PolicyInput::Obs(obs)) => Ok(PolicyOutput {
                mean: actor.forward(obs)?,
                value: critic.forward(obs)?.squeeze(1)?,
                features: None,
                aux: None,
                state: None,
            }),
            (
                Body::Lstm {
                    embed,
                    lstm,
                    actor,
                    critic,
                },
                PolicyInput::Sequence {
                    obs,
                    prev_act,
                    first,
                    h0,
                    c0,
                },
            ) => {
                // Time-major, so that each step's rows are contiguous and the hidden states
                // come out in the t * B + b order of the flattened chunk.
                let inputs = Tensor::cat(&[obs, prev_act], D::Minus1)?
                    .transpose(0, 1)?
                    .contiguous()?;
                let x = crate::ops::elu(&crate::ops::linear(embed, &inputs)?)?;
                // Zero the state where an episode starts at step t.
                let keep: Vec<f32> = first
                    .t()?
                    .contiguous()?
                    .flatten_all()?
                    .to_vec1::<f32>()?
                    .iter()
                    .map(|f| 1.0 - f)
                    .collect();
                let out = lstm.sequence(&x, h0, c0, keep)?;
                let (features, h, c) = (out.hidden, out.h, out.c);
                let head_in = self.recurrent_head_input(obs, &features)?;
                Ok(PolicyOutput {
                    mean: actor.forward(&head_in)?,
                    value: critic.forward(&head_in)?.squeeze(1)?,
                    features: Some(features),
                    aux: None,
                    state: Some((h, c)),
                })
            }
            (
                Body::History {
                    encoder,
                    latent,
                    actor,
                    critic,
                },
                PolicyInput::History { obs, prev_act, mask },
            ) => {
                let pooled = encoder.forward(obs, prev_act, mask)?;
                let (z, aux) = match latent {
                    None => (None, None),
                    Some(lat) => {
                        let (z, aux) = lat.forward(&pooled)?;
                        let z = match clamp {
                            Some(c) => c.apply(&z)?,
                            None => z,
                        };
                        (Some(z), Some(aux))
                    }
                };
                let head_in = self.head_input(obs, &pooled, z.as_ref())?;
                let features = z.unwrap_or(pooled);
                Ok(PolicyOutput {
                    mean: actor.forward(&head_in)?,
                    value: critic.forward(&head_in)?.squeeze(1)?,
                    features: Some(features),
                    aux,
                    state: None,
                })
            }
            _ => Err(candle_core::Error::Msg(format!(
                "{:?} model given the wrong kind of input",
                self.cfg.kind
            ))),
        }
    }

    /// The heads' input `[B, width]` of a history model: the pieces `PolicyConfig::head_input`
    /// names, concatenated in the order o_t, h, z. o_t is the window's last token.
    fn head_input(&self, obs: &Tensor, pooled: &Tensor, z: Option<&Tensor>) -> Result<Tensor> {
        let heads = self.cfg.head_input();
        let mut parts: Vec<Tensor> = Vec::with_capacity(3);
        if heads.reads_obs() {
            let (_, l, _) = obs.dims3()?;
            parts.push(obs.narrow(1, l - 1, 1)?.squeeze(1)?);
        }
        if heads.reads_pooled() {
            parts.push(pooled.clone());
        }
        if heads.reads_latent() {
            let z = z.ok_or_else(|| candle_core::Error::Msg("the heads read a latent this model lacks".into()))?;
            parts.push(z.clone());
        }
        if parts.len() == 1 {
            return Ok(parts.remove(0));
        }
        Tensor::cat(&parts, D::Minus1)
    }

    /// The heads' input `[T * B, width]` of the LSTM, time-major like its hidden states
    /// `features`: `h_t`, or `[o_t ; h_t]` with `obs_pooled` (`obs` is `[B, T, obs]`).
    fn recurrent_head_input(&self, obs: &Tensor, features: &Tensor) -> Result<Tensor> {
        if !self.cfg.head_input().reads_obs() {
            return Ok(features.clone());
        }
        let (b, t, o) = obs.dims3()?;
        let obs = obs.transpose(0, 1)?.contiguous()?.reshape((t * b, o))?;
        Tensor::cat(&[&obs, features], D::Minus1)
    }

    /// Forward pass of a feed-forward model over normalized observations `[B, obs_dim]`.
    pub fn forward(&self, obs: &Tensor) -> Result<PolicyOutput> {
        self.forward_input(&PolicyInput::Obs(obs.clone()))
    }
}

/// Variables whose name starts with `prefix`, sorted by name.
fn find_var(varmap: &VarMap, prefix: &str) -> Vec<(String, Var)> {
    let data = varmap.data().lock().expect("the var map lock is never poisoned");
    let mut vars: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// The variable called `name`.
fn var_named(varmap: &VarMap, name: &str) -> Result<Var> {
    let data = varmap.data().lock().expect("the var map lock is never poisoned");
    data.get(name)
        .cloned()
        .ok_or_else(|| candle_core::Error::Msg(format!("no variable `{name}`")))
}

/// PyTorch's default `Linear` initialization, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and
/// biases, drawn in name order from a seeded stream (candle's CPU generator cannot be seeded).
/// LSTM weights follow PyTorch's U(-1/sqrt(hidden), 1/sqrt(hidden)).
fn seeded_init(varmap: &VarMap, seed: u64, lstm_hidden: usize, device: &Device) -> Result<()> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let vars = find_var(varmap, "");
    let fan_in_of = |name: &str| {
        let weight = name.replace(".bias", ".weight");
        vars.iter()
            .find(|(n, _)| *n == weight)
            .map(|(_, v)| v.dims()[v.dims().len() - 1])
    };
    for (name, var) in &vars {
        if name == "log_std" {
            continue;
        }
        let fan_in = if name.starts_with("lstm.") {
            lstm_hidden
        } else if name.ends_with(".weight") {
            var.dims()[var.dims().len() - 1]
        } else {
            fan_in_of(name).unwrap_or(1)
        };
        let bound = 1.0 / (fan_in as f32).sqrt();
        let values: Vec<f32> = (0..var.elem_count()).map(|_| rng.random_range(-bound..bound)).collect();
        var.set(&Tensor::from_vec(values, var.dims(), device)?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests;

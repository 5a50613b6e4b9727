//! PPO's hyperparameters, the `[ppo]` section (the algorithm is the learner's).

use serde::{Deserialize, Serialize};

/// PPO hyperparameters (rsl_rl's defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Initial learning rate.
    pub learning_rate: f64,
    /// Adapt the learning rate to the KL (`false`: constant).
    pub adaptive_lr: bool,
    /// KL target of the adaptive schedule.
    pub desired_kl: f64,
    /// Learning-rate bounds of the adaptive schedule.
    pub lr_bounds: [f64; 2],
    /// Ratio clip.
    pub clip: f32,
    /// Clip the value loss around the behaviour values.
    pub clip_value: bool,
    /// Value loss coefficient.
    pub value_coef: f32,
    /// Entropy coefficient.
    pub entropy_coef: f32,
    /// A second entropy coefficient for the late part of a randomization curriculum (none: the
    /// one coefficient throughout). Written only when set, so configurations without it keep
    /// their text (and their runs their resumes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub late_entropy: Option<LateEntropy>,
    /// Epochs per update.
    pub epochs: usize,
    /// Minibatches per epoch.
    pub minibatches: usize,
    /// Discount.
    pub gamma: f32,
    /// GAE lambda.
    pub lambda: f32,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Control steps per env per iteration.
    pub rollout_len: usize,
    /// Envs.
    pub n_envs: usize,
    /// Weight of the auxiliary factor loss (models with a factor latent).
    pub aux_weight: f32,
    /// Gradient-flow diagnostics every this many iterations (0: never).
    pub grad_flow_every: u64,
    /// Each minibatch is split into this many shards whose gradients are computed on their own
    /// threads and averaged (weighted by shard size): the same loss as one pass, up to float
    /// rounding, on several cores. Part of the configuration because the rounding differs.
    pub grad_shards: usize,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            learning_rate: 1e-3,
            adaptive_lr: true,
            desired_kl: 0.01,
            lr_bounds: [1e-5, 1e-2],
            clip: 0.2,
            clip_value: true,
            value_coef: 1.0,
            entropy_coef: 0.01,
            late_entropy: None,
            epochs: 5,
            minibatches: 4,
            gamma: 0.99,
            lambda: 0.95,
            max_grad_norm: 1.0,
            rollout_len: 24,
            n_envs: 512,
            aux_weight: 0.1,
            grad_flow_every: 10,
            grad_shards: 2,
        }
    }
}

/// The entropy coefficient once the randomization curriculum has reached a scale: the rule
/// every arm of the study is trained by (`ppo.late_entropy.coef` from `from_scale` on). Why: the
/// entropy bonus that lets a policy find a gait on nominal dynamics (0.01) outweighs the policy
/// gradient that wide randomization makes noisy, and the action noise grows until the curriculum
/// stalls (docs/runs/LEDGER.md, `gate-mlp-entfork`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LateEntropy {
    /// The entropy coefficient from `from_scale` on.
    pub coef: f32,
    /// The curriculum scale (0: nominal dynamics, 1: the task's full ranges) from which `coef`
    /// applies. A run without a curriculum trains at scale 1.
    pub from_scale: f32,
}

impl Default for LateEntropy {
    fn default() -> Self {
        Self {
            coef: 0.002,
            from_scale: 0.9,
        }
    }
}

/// The most envs one run may ask for (the paper preset uses 4,096).
pub const MAX_ENVS: usize = 65_536;
/// The longest rollout (control steps per env per iteration) one run may ask for.
pub const MAX_ROLLOUT_LEN: usize = 4_096;

impl PpoConfig {
    /// The entropy coefficient of an update on a rollout collected at curriculum scale `scale`.
    pub fn entropy_coef_at(&self, scale: f32) -> f32 {
        match self.late_entropy {
            // The curriculum's scale is a sum of f32 steps: 0.9 may arrive as 0.8999999.
            Some(late) if scale >= late.from_scale - 1e-5 => late.coef,
            _ => self.entropy_coef,
        }
    }

    /// Checks the values, naming the field that is wrong.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let bad = |f: &str, allowed: &str| Err(format!("invalid config `ppo.{f}`: allowed {allowed}"));
        if !self.learning_rate.is_finite() || self.learning_rate <= 0.0 {
            return bad("learning_rate", "a finite number > 0");
        }
        if self.adaptive_lr && (!self.desired_kl.is_finite() || self.desired_kl <= 0.0) {
            return bad("desired_kl", "a finite number > 0");
        }
        for (key, v) in [
            ("value_coef", self.value_coef),
            ("entropy_coef", self.entropy_coef),
            ("aux_weight", self.aux_weight),
        ] {
            if !v.is_finite() || v < 0.0 {
                return bad(key, "a finite number >= 0");
            }
        }
        if let Some(late) = self.late_entropy {
            if !late.coef.is_finite() || late.coef < 0.0 {
                return bad("late_entropy.coef", "a finite number >= 0");
            }
            if !(0.0..=1.0).contains(&late.from_scale) {
                return bad("late_entropy.from_scale", "[0, 1]");
            }
        }
        if !self.max_grad_norm.is_finite() || self.max_grad_norm <= 0.0 {
            return bad("max_grad_norm", "a finite number > 0");
        }
        let [lo, hi] = self.lr_bounds;
        if self.adaptive_lr {
            if !lo.is_finite() || !hi.is_finite() || lo <= 0.0 || lo > hi {
                return bad("lr_bounds", "[lo, hi] with 0 < lo <= hi");
            }
            // The schedule applies a bound only when it moves the rate, so a start outside the
            // bounds would stay there for as long as the KL stays in its band.
            if !(lo..=hi).contains(&self.learning_rate) {
                return bad("learning_rate", &format!("within ppo.lr_bounds [{lo:e}, {hi:e}]"));
            }
        }
        if self.clip.is_nan() || self.clip <= 0.0 || self.clip >= 1.0 {
            return bad("clip", "(0, 1)");
        }
        if self.n_envs == 0 || self.n_envs > MAX_ENVS {
            return bad("n_envs", &format!("1..={MAX_ENVS}"));
        }
        if self.rollout_len == 0 || self.rollout_len > MAX_ROLLOUT_LEN {
            return bad("rollout_len", &format!("1..={MAX_ROLLOUT_LEN}"));
        }
        if self.epochs == 0 || self.epochs > 100 {
            return bad("epochs", "1..=100");
        }
        if self.minibatches == 0 || self.minibatches > self.rollout_len * self.n_envs {
            return bad("minibatches", "1..=rollout_len * n_envs");
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma", "[0, 1]");
        }
        if !(0.0..=1.0).contains(&self.lambda) {
            return bad("lambda", "[0, 1]");
        }
        if self.grad_shards == 0 || self.grad_shards > 64 {
            return bad("grad_shards", "1..=64");
        }
        Ok(())
    }
}

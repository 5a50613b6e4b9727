//! The dynamics factors: per-episode parameters that reach the physics, how they are sampled,
//! pinned for evaluation, and exposed as auxiliary-loss targets (the factor contract).
//!
//! | factor   | targets                                   |
//! | -------- | ----------------------------------------- |
//! | friction | mu                                        |
//! | mass     | added mass, CoM offset x, y, z            |
//! | motor    | strength, kp scale, kd scale              |
//! | contact  | restitution, contact stiffness (Hz)       |
//! | delay    | action delay (control steps)              |
//!
//! Normalized targets map the task's training range onto [-1, 1] (not clipped, since sweeps go
//! beyond it); a target whose range is a single value has no normalized value and is masked.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::config::{RandomizationConfig, Range};

/// The five factors, in latent order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Factor {
    /// Ground friction.
    Friction,
    /// Torso mass and centre of mass.
    Mass,
    /// Motor strength and PD gain scales.
    Motor,
    /// Restitution and contact stiffness.
    Contact,
    /// Action delay.
    Delay,
}

impl Factor {
    /// All factors in latent order.
    pub const ALL: [Factor; 5] = [
        Factor::Friction,
        Factor::Mass,
        Factor::Motor,
        Factor::Contact,
        Factor::Delay,
    ];

    /// Factor name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Friction => "friction",
            Self::Mass => "mass",
            Self::Motor => "motor",
            Self::Contact => "contact",
            Self::Delay => "delay",
        }
    }

    /// Index range of this factor's targets in `TARGET_NAMES`.
    pub fn targets(self) -> std::ops::Range<usize> {
        match self {
            Self::Friction => 0..1,
            Self::Mass => 1..5,
            Self::Motor => 5..8,
            Self::Contact => 8..10,
            Self::Delay => 10..11,
        }
    }
}

/// Number of auxiliary targets.
pub const N_TARGETS: usize = 11;

/// Target names in order.
pub const TARGET_NAMES: [&str; N_TARGETS] = [
    "friction",
    "added_mass",
    "com_x",
    "com_y",
    "com_z",
    "motor_strength",
    "kp_scale",
    "kd_scale",
    "restitution",
    "contact_stiffness_hz",
    "delay_steps",
];

/// The dynamics of one episode, as applied to the simulator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DynamicsParams {
    /// Effective robot-ground friction coefficient.
    pub friction: f32,
    /// Mass added to the base body, kg.
    pub added_mass: f32,
    /// Base centre-of-mass offset, m.
    pub com_offset: [f32; 3],
    /// Motor strength.
    pub motor_strength: f32,
    /// Proportional-gain scale.
    pub kp_scale: f32,
    /// Derivative-gain scale.
    pub kd_scale: f32,
    /// Effective robot-ground restitution.
    pub restitution: f32,
    /// Natural frequency of the ground contact constraint, Hz.
    pub contact_stiffness_hz: f32,
    /// Action delay in control steps.
    pub delay_steps: u32,
}

impl Default for DynamicsParams {
    fn default() -> Self {
        Self::nominal()
    }
}

fn uniform(rng: &mut impl Rng, r: Range) -> f32 {
    if r[0] < r[1] {
        rng.random_range(r[0]..=r[1])
    } else {
        r[0]
    }
}

impl DynamicsParams {
    /// Nominal dynamics (the `flat` task's).
    pub fn nominal() -> Self {
        Self {
            friction: 1.0,
            added_mass: 0.0,
            com_offset: [0.0; 3],
            motor_strength: 1.0,
            kp_scale: 1.0,
            kd_scale: 1.0,
            restitution: 0.0,
            contact_stiffness_hz: 60.0,
            delay_steps: 0,
        }
    }

    /// Samples every factor uniformly from its range (draws happen in a fixed order, so the
    /// same RNG state gives the same parameters).
    pub fn sample(cfg: &RandomizationConfig, rng: &mut impl Rng) -> Self {
        Self {
            friction: uniform(rng, cfg.friction),
            added_mass: uniform(rng, cfg.added_mass),
            com_offset: [
                uniform(rng, cfg.com_offset),
                uniform(rng, cfg.com_offset),
                uniform(rng, cfg.com_offset),
            ],
            motor_strength: uniform(rng, cfg.motor_strength),
            kp_scale: uniform(rng, cfg.kp_scale),
            kd_scale: uniform(rng, cfg.kd_scale),
            restitution: uniform(rng, cfg.restitution),
            contact_stiffness_hz: uniform(rng, cfg.contact_stiffness_hz),
            delay_steps: {
                let [lo, hi] = cfg.delay_steps;
                if lo < hi { rng.random_range(lo..=hi) } else { lo }
            },
        }
    }

    /// Raw target values in `TARGET_NAMES` order.
    pub fn targets(&self) -> [f32; N_TARGETS] {
        [
            self.friction,
            self.added_mass,
            self.com_offset[0],
            self.com_offset[1],
            self.com_offset[2],
            self.motor_strength,
            self.kp_scale,
            self.kd_scale,
            self.restitution,
            self.contact_stiffness_hz,
            self.delay_steps as f32,
        ]
    }
}

/// Training range of each target.
pub fn target_ranges(cfg: &RandomizationConfig) -> [Range; N_TARGETS] {
    let d = [cfg.delay_steps[0] as f32, cfg.delay_steps[1] as f32];
    [
        cfg.friction,
        cfg.added_mass,
        cfg.com_offset,
        cfg.com_offset,
        cfg.com_offset,
        cfg.motor_strength,
        cfg.kp_scale,
        cfg.kd_scale,
        cfg.restitution,
        cfg.contact_stiffness_hz,
        d,
    ]
}

/// Normalized targets and their mask (false where the range is a single value).
pub fn normalize_targets(raw: &[f32; N_TARGETS], cfg: &RandomizationConfig) -> ([f32; N_TARGETS], [bool; N_TARGETS]) {
    let ranges = target_ranges(cfg);
    let mut norm = [0.0; N_TARGETS];
    let mut mask = [false; N_TARGETS];
    for i in 0..N_TARGETS {
        let [lo, hi] = ranges[i];
        if hi > lo {
            norm[i] = 2.0 * (raw[i] - lo) / (hi - lo) - 1.0;
            mask[i] = true;
        }
    }
    (norm, mask)
}

/// Values that override sampled factors (evaluation sweeps pin factors this way).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynamicsPins {
    /// Pinned friction.
    pub friction: Option<f32>,
    /// Pinned added mass.
    pub added_mass: Option<f32>,
    /// Pinned CoM offset.
    pub com_offset: Option<[f32; 3]>,
    /// Pinned motor strength.
    pub motor_strength: Option<f32>,
    /// Pinned kp scale.
    pub kp_scale: Option<f32>,
    /// Pinned kd scale.
    pub kd_scale: Option<f32>,
    /// Pinned restitution.
    pub restitution: Option<f32>,
    /// Pinned contact stiffness.
    pub contact_stiffness_hz: Option<f32>,
    /// Pinned delay.
    pub delay_steps: Option<u32>,
}

impl DynamicsPins {
    /// `params` with every pinned value replaced.
    pub fn apply(&self, mut params: DynamicsParams) -> DynamicsParams {
        if let Some(v) = self.friction {
            params.friction = v;
        }
        if let Some(v) = self.added_mass {
            params.added_mass = v;
        }
        if let Some(v) = self.com_offset {
            params.com_offset = v;
        }
        if let Some(v) = self.motor_strength {
            params.motor_strength = v;
        }
        if let Some(v) = self.kp_scale {
            params.kp_scale = v;
        }
        if let Some(v) = self.kd_scale {
            params.kd_scale = v;
        }
        if let Some(v) = self.restitution {
            params.restitution = v;
        }
        if let Some(v) = self.contact_stiffness_hz {
            params.contact_stiffness_hz = v;
        }
        if let Some(v) = self.delay_steps {
            params.delay_steps = v;
        }
        params
    }
}

/// The curriculum's view of the ranges (here, beside the nominal point they grow from).
impl RandomizationConfig {
    /// The ranges widened from the nominal point by `scale` in [0, 1]: each bound moves to
    /// `nominal + scale (bound - nominal)`, so 0 pins every factor at its nominal value and 1 is
    /// the configured range (delay bounds are rounded to whole steps).
    pub fn scaled(&self, scale: f32) -> Self {
        if scale >= 1.0 {
            return self.clone();
        }
        let s = scale.max(0.0);
        let n = DynamicsParams::nominal();
        let widen = |r: Range, nominal: f32| r.map(|b| nominal + s * (b - nominal));
        let delay = self
            .delay_steps
            .map(|b| (n.delay_steps as f32 + s * (b as f32 - n.delay_steps as f32)).round() as u32);
        Self {
            friction: widen(self.friction, n.friction),
            added_mass: widen(self.added_mass, n.added_mass),
            com_offset: widen(self.com_offset, n.com_offset[0]),
            motor_strength: widen(self.motor_strength, n.motor_strength),
            kp_scale: widen(self.kp_scale, n.kp_scale),
            kd_scale: widen(self.kd_scale, n.kd_scale),
            restitution: widen(self.restitution, n.restitution),
            contact_stiffness_hz: widen(self.contact_stiffness_hz, n.contact_stiffness_hz),
            delay_steps: delay,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn factor_target_ranges_tile_the_target_vector() {
        let mut next = 0;
        for f in Factor::ALL {
            assert_eq!(f.targets().start, next);
            next = f.targets().end;
        }
        assert_eq!(next, N_TARGETS);
    }

    #[test]
    fn normalization_maps_the_range_to_unit_interval_and_masks_pinned_factors() {
        let cfg = RandomizationConfig {
            friction: [0.3, 2.0],
            ..Default::default()
        };
        let mut p = DynamicsParams::nominal();
        p.friction = 0.3;
        let (n, m) = normalize_targets(&p.targets(), &cfg);
        assert!((n[0] + 1.0).abs() < 1e-6);
        assert!(m[0]);
        assert!(!m[1..].iter().any(|&x| x), "pinned factors are masked");
        p.friction = 3.7; // beyond the range: not clipped
        assert!(normalize_targets(&p.targets(), &cfg).0[0] > 1.0);
    }
}

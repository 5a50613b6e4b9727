//! The 48-d policy observation: layout, construction and noise.
//!
//! | slice   | content                                   | noise (Isaac Lab) |
//! | ------- | ----------------------------------------- | ----------------- |
//! | 0..3    | base linear velocity, base frame (m/s)    | +-0.1             |
//! | 3..6    | base angular velocity, base frame (rad/s) | +-0.2             |
//! | 6..9    | projected gravity (unit vector)           | +-0.05            |
//! | 9..12   | command vx, vy (m/s), yaw rate (rad/s)    | none              |
//! | 12..24  | joint positions minus default (rad)       | +-0.01            |
//! | 24..36  | joint velocities (rad/s)                  | +-1.5             |
//! | 36..48  | last action (policy output, before delay) | none              |

use rand::Rng;

use crate::config::ObservationConfig;
use crate::robot::N_JOINTS;

/// Observation size.
pub const OBS_DIM: usize = 48;
/// Action size.
pub const ACT_DIM: usize = N_JOINTS;

/// Named slices of the observation, in order.
pub const OBS_LAYOUT: [(&str, std::ops::Range<usize>); 7] = [
    ("base_lin_vel", 0..3),
    ("base_ang_vel", 3..6),
    ("projected_gravity", 6..9),
    ("command", 9..12),
    ("joint_pos_rel", 12..24),
    ("joint_vel", 24..36),
    ("last_action", 36..48),
];

/// The noise-free quantities an observation is made of.
#[derive(Debug, Clone, Default)]
pub struct ObsParts {
    /// Base linear velocity in the base frame.
    pub lin_vel: [f32; 3],
    /// Base angular velocity in the base frame.
    pub ang_vel: [f32; 3],
    /// Gravity direction in the base frame.
    pub gravity: [f32; 3],
    /// Command.
    pub command: [f32; 3],
    /// Joint positions relative to default.
    pub joint_pos_rel: [f32; N_JOINTS],
    /// Joint velocities.
    pub joint_vel: [f32; N_JOINTS],
    /// Last policy action.
    pub last_action: [f32; N_JOINTS],
}

/// Writes the observation into `out`, adding uniform noise when `cfg.noise` is on.
pub fn write_obs(parts: &ObsParts, cfg: &ObservationConfig, rng: &mut impl Rng, out: &mut [f32]) {
    assert_eq!(out.len(), OBS_DIM, "observation buffer must be {OBS_DIM} long");
    let mut put = |range: std::ops::Range<usize>, src: &[f32], noise: f32, rng: &mut dyn rand::RngCore| {
        for (o, &s) in out[range].iter_mut().zip(src) {
            *o = if cfg.noise && noise > 0.0 {
                s + rng.random_range(-noise..=noise)
            } else {
                s
            };
        }
    };
    put(0..3, &parts.lin_vel, cfg.lin_vel, rng);
    put(3..6, &parts.ang_vel, cfg.ang_vel, rng);
    put(6..9, &parts.gravity, cfg.gravity, rng);
    put(9..12, &parts.command, 0.0, rng);
    put(12..24, &parts.joint_pos_rel, cfg.joint_pos, rng);
    put(24..36, &parts.joint_vel, cfg.joint_vel, rng);
    put(36..48, &parts.last_action, 0.0, rng);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn layout_snapshot() {
        let text: Vec<String> = OBS_LAYOUT
            .iter()
            .map(|(n, r)| format!("{n}:{}..{}", r.start, r.end))
            .collect();
        assert_eq!(
            text.join(" "),
            "base_lin_vel:0..3 base_ang_vel:3..6 projected_gravity:6..9 command:9..12 \
             joint_pos_rel:12..24 joint_vel:24..36 last_action:36..48"
        );
        assert_eq!(OBS_LAYOUT.last().map(|(_, r)| r.end), Some(OBS_DIM));
    }

    #[test]
    fn noise_off_writes_exact_values_and_noise_on_stays_within_bounds() {
        let parts = ObsParts {
            lin_vel: [1.0, 2.0, 3.0],
            command: [0.5, 0.0, 0.1],
            ..Default::default()
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut out = [0.0; OBS_DIM];
        let off = ObservationConfig {
            noise: false,
            ..Default::default()
        };
        write_obs(&parts, &off, &mut rng, &mut out);
        assert_eq!(&out[0..3], &[1.0, 2.0, 3.0]);
        write_obs(&parts, &ObservationConfig::default(), &mut rng, &mut out);
        assert!((out[0] - 1.0).abs() <= 0.1 && out[0] != 1.0);
        assert_eq!(&out[9..12], &[0.5, 0.0, 0.1], "commands are never noised");
    }
}

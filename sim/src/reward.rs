//! Reward terms. Each term is a pure function of the step's `RewardInputs`; the env multiplies
//! it by its weight and the control dt (as Isaac Lab, unitree_rl_gym and mjlab do) and reports
//! each term's episode sum separately.

use crate::config::RewardConfig;
pub use crate::reward_term::RewardTerm;
use crate::robot::N_JOINTS;

/// Everything a term may read, computed once per control step from true (noise-free) state.
#[derive(Debug, Clone, Default)]
pub struct RewardInputs {
    /// Command (vx, vy, wz).
    pub command: [f32; 3],
    /// Base linear velocity in the base frame.
    pub lin_vel_base: [f32; 3],
    /// Base linear velocity in the yaw-aligned frame.
    pub lin_vel_yaw: [f32; 3],
    /// Base angular velocity in the base frame.
    pub ang_vel_base: [f32; 3],
    /// Base angular velocity in the world frame.
    pub ang_vel_world: [f32; 3],
    /// Gravity direction in the base frame.
    pub projected_gravity: [f32; 3],
    /// Pelvis height above the terrain under it.
    pub base_height: f32,
    /// Joint positions.
    pub q: [f32; N_JOINTS],
    /// Default joint positions.
    pub q_default: [f32; N_JOINTS],
    /// Joint velocities.
    pub qd: [f32; N_JOINTS],
    /// Joint accelerations over the control step.
    pub qdd: [f32; N_JOINTS],
    /// Torques of the last substep.
    pub torques: [f32; N_JOINTS],
    /// Joint soft limits.
    pub soft_limits: [[f32; 2]; N_JOINTS],
    /// Action and previous action.
    pub action: [f32; N_JOINTS],
    /// Previous action.
    pub prev_action: [f32; N_JOINTS],
    /// Per foot (left, right): in contact now.
    pub foot_contact: [bool; 2],
    /// Per foot: time in the current contact phase (s).
    pub foot_contact_time: [f32; 2],
    /// Per foot: time in the current air phase (s).
    pub foot_air_time: [f32; 2],
    /// Per foot: world velocity.
    pub foot_vel: [[f32; 3]; 2],
    /// Per foot: height above the terrain of the ankle-roll origin.
    pub foot_height: [f32; 2],
    /// Gait phase in [0, 1) of the episode clock.
    pub gait_phase: f32,
    /// Whether the step ended in a (non-timeout) termination.
    pub terminated: bool,
}

fn sq(v: &[f32]) -> f32 {
    v.iter().map(|x| x * x).sum()
}

fn hips_and_knees(j: usize) -> bool {
    j % 6 <= 3
}

fn limit_violation(inp: &RewardInputs, j: usize) -> f32 {
    let [lo, hi] = inp.soft_limits[j];
    (lo - inp.q[j]).max(0.0) + (inp.q[j] - hi).max(0.0)
}

impl RewardTerm {
    /// The unweighted value of this term.
    pub fn value(self, inp: &RewardInputs, cfg: &RewardConfig) -> f32 {
        use RewardTerm::*;
        let lin_kernel = |v: &[f32; 3]| {
            let e = (inp.command[0] - v[0]).powi(2) + (inp.command[1] - v[1]).powi(2);
            (-e / cfg.tracking_lin_std.powi(2)).exp()
        };
        let ang_kernel = |wz: f32| (-(inp.command[2] - wz).powi(2) / cfg.tracking_ang_std.powi(2)).exp();
        match self {
            TrackLinVelXyExp => lin_kernel(&inp.lin_vel_yaw),
            TrackAngVelZExp => ang_kernel(inp.ang_vel_world[2]),
            TrackingLinVel => lin_kernel(&inp.lin_vel_base),
            TrackingAngVel => ang_kernel(inp.ang_vel_base[2]),
            LinVelZL2 => inp.lin_vel_base[2].powi(2),
            AngVelXyL2 => sq(&inp.ang_vel_base[..2]),
            DofTorquesL2 => (0..N_JOINTS)
                .filter(|&j| hips_and_knees(j))
                .map(|j| inp.torques[j].powi(2))
                .sum(),
            DofAccL2 => (0..N_JOINTS)
                .filter(|&j| hips_and_knees(j))
                .map(|j| inp.qdd[j].powi(2))
                .sum(),
            DofAccAll => sq(&inp.qdd),
            DofVel => sq(&inp.qd),
            TorquesAll => sq(&inp.torques),
            ActionRateL2 => (0..N_JOINTS)
                .map(|j| (inp.action[j] - inp.prev_action[j]).powi(2))
                .sum(),
            FeetAirTime => feet_air_time(inp, cfg),
            FlatOrientationL2 => sq(&inp.projected_gravity[..2]),
            DofPosLimits => (0..N_JOINTS)
                .filter(|j| j % 6 >= 4)
                .map(|j| limit_violation(inp, j))
                .sum(),
            DofPosLimitsAll => (0..N_JOINTS).map(|j| limit_violation(inp, j)).sum(),
            TerminationPenalty => f32::from(u8::from(inp.terminated)),
            FeetSlide => (0..2)
                .filter(|&f| inp.foot_contact[f])
                .map(|f| (inp.foot_vel[f][0].powi(2) + inp.foot_vel[f][1].powi(2)).sqrt())
                .sum(),
            JointDeviationHip => [1, 2, 7, 8].iter().map(|&j| (inp.q[j] - inp.q_default[j]).abs()).sum(),
            BaseHeight => (inp.base_height - cfg.base_height_target).powi(2),
            Alive => 1.0,
            HipPos => [1, 2, 7, 8].iter().map(|&j| inp.q[j].powi(2)).sum(),
            ContactNoVel => (0..2)
                .filter(|&f| inp.foot_contact[f])
                .map(|f| sq(&inp.foot_vel[f]))
                .sum(),
            FeetSwingHeight => (0..2)
                .filter(|&f| !inp.foot_contact[f])
                .map(|f| (inp.foot_height[f] - cfg.swing_height_target).powi(2))
                .sum(),
            Contact => (0..2)
                .filter(|&f| {
                    let phase = (inp.gait_phase + 0.5 * f as f32).fract();
                    (phase < cfg.stance_fraction) == inp.foot_contact[f]
                })
                .count() as f32,
        }
    }
}

/// Isaac Lab's `feet_air_time_positive_biped`: in single stance, the shorter current-mode time,
/// capped at the threshold; zero when the command is (almost) standing.
fn feet_air_time(inp: &RewardInputs, cfg: &RewardConfig) -> f32 {
    let in_mode: [f32; 2] = std::array::from_fn(|f| {
        if inp.foot_contact[f] {
            inp.foot_contact_time[f]
        } else {
            inp.foot_air_time[f]
        }
    });
    let single_stance = inp.foot_contact[0] != inp.foot_contact[1];
    let cmd_norm = (inp.command[0].powi(2) + inp.command[1].powi(2)).sqrt();
    if !single_stance || cmd_norm <= 0.1 {
        return 0.0;
    }
    in_mode[0].min(in_mode[1]).min(cfg.air_time_threshold_s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_snake_case_config_keys() {
        assert_eq!(RewardTerm::TrackLinVelXyExp.name(), "track_lin_vel_xy_exp");
        assert_eq!(RewardTerm::DofAccL2.name(), "dof_acc_l2");
    }

    #[test]
    fn perfect_tracking_gives_kernel_one_and_known_error_gives_known_value() {
        let cfg = RewardConfig::default();
        let mut inp = RewardInputs {
            command: [0.5, 0.0, 0.0],
            lin_vel_yaw: [0.5, 0.0, 0.0],
            ..Default::default()
        };
        assert!((RewardTerm::TrackLinVelXyExp.value(&inp, &cfg) - 1.0).abs() < 1e-6);
        inp.lin_vel_yaw = [0.0, 0.0, 0.0];
        // exp(-0.25 / 0.25) = e^-1
        assert!((RewardTerm::TrackLinVelXyExp.value(&inp, &cfg) - (-1.0f32).exp()).abs() < 1e-6);
    }

    #[test]
    fn air_time_rewards_single_stance_only_when_moving() {
        let cfg = RewardConfig::default();
        let mut inp = RewardInputs {
            command: [0.8, 0.0, 0.0],
            foot_contact: [true, false],
            foot_contact_time: [0.3, 0.0],
            foot_air_time: [0.0, 0.2],
            ..Default::default()
        };
        assert!((RewardTerm::FeetAirTime.value(&inp, &cfg) - 0.2).abs() < 1e-6);
        inp.command = [0.05, 0.0, 0.0];
        assert_eq!(RewardTerm::FeetAirTime.value(&inp, &cfg), 0.0);
    }
}

//! The magnitudes an env of a configuration can produce, derived from the configuration, the
//! robot description and the state limits beyond which the env declares the physics diverged.
//!
//! The learner checks every chunk against these [`Bounds`] (`proto::validate`): a finite but
//! absurd number (a reward of 3e38, an observation of 1e30) cannot come from this run's envs, so
//! the chunk that carries it is not data of this run. The bounds hold by construction:
//!
//! * every observation slice is bounded by a state limit the env enforces (a state beyond one
//!   ends the episode as diverged, before it is observed) plus its noise half-width;
//! * actions reach the robot clipped to `actuation.action_clip`, and the previous action in the
//!   observation is the clipped one;
//! * every reward term is bounded by the limits its inputs obey ([`term_bound`]); the env clamps
//!   each term's value to its bound, which binds only for the terms whose inputs no limit covers
//!   (foot heights and speeds), and never for a state a walking robot reaches.
//!
//! The bounds are loose on purpose (they follow from limits, not from what walking produces):
//! they are a guard against forged or corrupted data, not a model of the task.

use crate::SimConfig;
use crate::dynamics::{DynamicsParams, N_TARGETS, normalize_targets};
use crate::obs::OBS_DIM;
use crate::reward::RewardTerm;
use crate::robot::{N_JOINTS, RobotDescription};

/// Joint speed beyond which the physics counts as diverged, rad/s.
pub const MAX_JOINT_SPEED: f32 = 1e3;
/// Base angular speed beyond which the physics counts as diverged, rad/s (a pelvis spinning at
/// 16 turns a second is a solver failure, not a fall).
pub const MAX_BASE_ANG_SPEED: f32 = 100.0;
/// Joint angle magnitude beyond which the physics counts as diverged, rad (every G1 leg joint's
/// range lies within +-3 rad).
pub const MAX_JOINT_ANGLE: f32 = std::f32::consts::TAU;
/// Distance from the pelvis to any point of a foot, m, an upper bound (the G1's leg is ~0.75 m).
const MAX_LEG_REACH_M: f32 = 1.5;
/// Pelvis height above the terrain at any reset, m, an upper bound (the G1 starts at ~0.8 m).
const MAX_START_HEIGHT_M: f32 = 2.0;
/// Relative room on every bound for float rounding (a rotation by a unit quaternion can lengthen
/// a unit vector by an ulp; a sum of terms rounds).
const ROUNDING: f32 = 1e-3;

/// The limits every state an env reports obeys.
#[derive(Debug, Clone, PartialEq)]
pub struct StateLimits {
    /// Base linear speed, m/s (`task.terminations.max_base_speed`).
    pub base_speed: f32,
    /// Base angular speed, rad/s.
    pub base_ang_speed: f32,
    /// Joint speed, rad/s.
    pub joint_speed: f32,
    /// Joint angle magnitude, rad.
    pub joint_angle: f32,
    /// Action magnitude after clipping.
    pub action: f32,
    /// Torque magnitude per joint: the effort limit times the strongest motor the task draws.
    pub torque: [f32; N_JOINTS],
    /// Pelvis and foot height above the terrain, m: the start height plus an episode at the
    /// speed limit.
    pub height: f32,
    /// Foot speed, m/s: the base's speed plus its rotation and every leg joint's at full reach.
    pub foot_speed: f32,
    /// Control period, s.
    pub control_dt: f32,
    /// The largest magnitude of a soft joint limit (`rewards.soft_limit_fraction` of the
    /// robot's ranges), rad.
    pub soft_limit: f32,
    /// The largest magnitude of a default joint angle, rad.
    pub default_angle: f32,
}

impl StateLimits {
    /// The limits of configuration `cfg` on robot `robot`.
    pub fn of(cfg: &SimConfig, robot: &RobotDescription) -> Self {
        let base_speed = cfg.task.terminations.max_base_speed;
        let strength = cfg.task.randomization.motor_strength[1].max(1.0);
        let joints_per_leg = (N_JOINTS / 2) as f32;
        Self {
            base_speed,
            base_ang_speed: MAX_BASE_ANG_SPEED,
            joint_speed: MAX_JOINT_SPEED,
            joint_angle: MAX_JOINT_ANGLE,
            action: cfg.actuation.action_clip,
            torque: std::array::from_fn(|j| robot.links[j].effort_limit * strength),
            height: MAX_START_HEIGHT_M + base_speed * cfg.task.episode_length_s,
            foot_speed: base_speed + MAX_LEG_REACH_M * (MAX_BASE_ANG_SPEED + joints_per_leg * MAX_JOINT_SPEED),
            control_dt: cfg.control_dt_s(),
            soft_limit: robot
                .links
                .iter()
                .map(|l| {
                    let [lo, hi] = l.limits;
                    ((lo + hi) / 2.0).abs() + (hi - lo) / 2.0 * cfg.rewards.soft_limit_fraction
                })
                .fold(0.0, f32::max),
            default_angle: cfg
                .actuation
                .default_pose
                .joint_angles()
                .iter()
                .fold(0.0, |m, q| m.max(q.abs())),
        }
    }
}

/// The largest unweighted value term `term` takes on a state within `lim` (all terms are >= 0).
pub fn term_bound(term: RewardTerm, lim: &StateLimits, cfg: &SimConfig) -> f32 {
    use RewardTerm::*;
    let r = &cfg.rewards;
    let hips_and_knees = |per: f32| 8.0 * per;
    let all = |per: f32| N_JOINTS as f32 * per;
    let acc = 2.0 * lim.joint_speed / lim.control_dt;
    let torque_sq = |j: usize| lim.torque[j].powi(2);
    // A joint beyond a soft limit by at most its angle limit plus the soft limit's magnitude.
    let violation = lim.joint_angle + lim.soft_limit;
    match term {
        TrackLinVelXyExp | TrackAngVelZExp | TrackingLinVel | TrackingAngVel => 1.0,
        LinVelZL2 => lim.base_speed.powi(2),
        AngVelXyL2 => lim.base_ang_speed.powi(2),
        DofTorquesL2 => (0..N_JOINTS).filter(|j| j % 6 <= 3).map(torque_sq).sum(),
        TorquesAll => (0..N_JOINTS).map(torque_sq).sum(),
        DofAccL2 => hips_and_knees(acc.powi(2)),
        DofAccAll => all(acc.powi(2)),
        DofVel => all(lim.joint_speed.powi(2)),
        ActionRateL2 => all((2.0 * lim.action).powi(2)),
        FeetAirTime => r.air_time_threshold_s,
        FlatOrientationL2 => 1.0,
        DofPosLimits => 4.0 * violation,
        DofPosLimitsAll => all(violation),
        TerminationPenalty | Alive => 1.0,
        FeetSlide => 2.0 * lim.foot_speed,
        ContactNoVel => 2.0 * lim.foot_speed.powi(2),
        JointDeviationHip => 4.0 * (lim.joint_angle + lim.default_angle),
        HipPos => 4.0 * lim.joint_angle.powi(2),
        BaseHeight => (lim.height + r.base_height_target.abs()).powi(2),
        FeetSwingHeight => 2.0 * (lim.height + MAX_LEG_REACH_M + r.swing_height_target.abs()).powi(2),
        Contact => 2.0,
    }
}

/// The magnitudes a chunk of this configuration's envs can carry.
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    /// Per observation dimension, the largest magnitude.
    pub observation: [f32; OBS_DIM],
    /// The largest action magnitude the robot acts on (the clip; the previous action in the
    /// observation is clipped). The policy's own actions and means are not clipped: a sample of
    /// a mean near the clip lies beyond it.
    pub action: f32,
    /// The largest magnitude of one step's reward.
    pub step_reward: f32,
    /// Per factor target, the largest magnitude of its normalized value.
    pub target: [f32; N_TARGETS],
}

impl Bounds {
    /// The bounds of configuration `cfg` on robot `robot`.
    pub fn of(cfg: &SimConfig, robot: &RobotDescription) -> Self {
        let lim = StateLimits::of(cfg, robot);
        let room = 1.0 + ROUNDING;
        Self {
            observation: observation_bounds(cfg, &lim).map(|b| b * room),
            action: lim.action,
            step_reward: step_reward_bound(cfg, &lim) * room,
            target: target_bounds(cfg).map(|b| b * room),
        }
    }
}

fn observation_bounds(cfg: &SimConfig, lim: &StateLimits) -> [f32; OBS_DIM] {
    let noise = &cfg.task.observation;
    let n = |half_width: f32| if noise.noise { half_width } else { 0.0 };
    let c = &cfg.task.commands;
    let largest = |r: [f32; 2]| r[0].abs().max(r[1].abs());
    let q0 = cfg.actuation.default_pose.joint_angles();
    let mut out = [0.0; OBS_DIM];
    out[0..3].fill(lim.base_speed + n(noise.lin_vel));
    out[3..6].fill(lim.base_ang_speed + n(noise.ang_vel));
    out[6..9].fill(1.0 + n(noise.gravity));
    out[9] = largest(c.lin_vel_x);
    out[10] = largest(c.lin_vel_y);
    out[11] = largest(c.ang_vel_z);
    for j in 0..N_JOINTS {
        out[12 + j] = lim.joint_angle + q0[j].abs() + n(noise.joint_pos);
    }
    out[24..36].fill(lim.joint_speed + n(noise.joint_vel));
    out[36..48].fill(lim.action);
    out
}

/// The sum over active terms of |weight| x dt x the term's bound; `only_positive` clips below
/// at zero, which cannot raise a magnitude.
fn step_reward_bound(cfg: &SimConfig, lim: &StateLimits) -> f32 {
    cfg.rewards
        .weights
        .iter()
        .map(|(term, w)| w.abs() * lim.control_dt * term_bound(*term, lim, cfg))
        .sum()
}

fn target_bounds(cfg: &SimConfig) -> [f32; N_TARGETS] {
    // The curriculum widens from the nominal point, which may lie outside the task's ranges:
    // its normalized value then lies beyond +-1.
    let (nominal, _) = normalize_targets(&DynamicsParams::nominal().targets(), &cfg.task.randomization);
    std::array::from_fn(|i| nominal[i].abs().max(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::bundled_g1;

    #[test]
    fn the_default_task_has_finite_bounds_that_a_walking_step_meets_with_room() {
        let cfg = SimConfig::default();
        let b = Bounds::of(&cfg, &bundled_g1());
        assert!(b.observation.iter().all(|x| x.is_finite() && *x > 0.0));
        assert_eq!(b.action, cfg.actuation.action_clip);
        assert!(b.step_reward.is_finite() && b.step_reward > 1.0, "{}", b.step_reward);
        // Far below what the poisoned chunks of the security tests carry.
        assert!(b.step_reward < 1e9, "{}", b.step_reward);
        let room = 1.0 + ROUNDING;
        assert_eq!(b.observation[6], (1.0 + cfg.task.observation.gravity) * room);
        assert_eq!(b.observation[9], room, "the forward command range is [0, 1]");
    }

    /// A point drawn within `limit` in magnitude, often on the limit itself (the corners are
    /// where a wrong bound shows).
    fn draw(rng: &mut impl rand::Rng, limit: f32) -> f32 {
        let x = if rng.random_bool(0.3) {
            limit
        } else {
            rng.random_range(0.0..=limit)
        };
        if rng.random_bool(0.5) { x } else { -x }
    }

    /// A vector of length at most `limit`.
    fn draw_vec(rng: &mut impl rand::Rng, limit: f32) -> [f32; 3] {
        let v: [f32; 3] = std::array::from_fn(|_| draw(rng, 1.0));
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
        let len = draw(rng, limit).abs();
        v.map(|x| x / norm * len * 0.999)
    }

    /// Every term's value on inputs anywhere within the state limits stays within its bound,
    /// and the bound is reached (a bound far above every value would be a wrong formula too).
    #[test]
    fn no_state_within_the_limits_exceeds_a_terms_bound() {
        use rand::{Rng, SeedableRng};
        let mut cfg = SimConfig::default();
        cfg.task.randomization.motor_strength = [0.8, 1.2];
        let robot = bundled_g1();
        let lim = StateLimits::of(&cfg, &robot);
        let soft = |j: usize| {
            let [lo, hi] = robot.links[j].limits;
            let (mid, half) = ((lo + hi) / 2.0, (hi - lo) / 2.0 * cfg.rewards.soft_limit_fraction);
            [mid - half, mid + half]
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut reached = std::collections::BTreeMap::new();
        for _ in 0..20_000 {
            let prev_qd: [f32; N_JOINTS] = std::array::from_fn(|_| draw(&mut rng, lim.joint_speed));
            let qd: [f32; N_JOINTS] = std::array::from_fn(|_| draw(&mut rng, lim.joint_speed));
            let inp = crate::reward::RewardInputs {
                command: [draw(&mut rng, 1.0), draw(&mut rng, 0.5), draw(&mut rng, 1.0)],
                lin_vel_base: draw_vec(&mut rng, lim.base_speed),
                lin_vel_yaw: draw_vec(&mut rng, lim.base_speed),
                ang_vel_base: draw_vec(&mut rng, lim.base_ang_speed),
                ang_vel_world: draw_vec(&mut rng, lim.base_ang_speed),
                projected_gravity: draw_vec(&mut rng, 1.0),
                base_height: draw(&mut rng, lim.height),
                q: std::array::from_fn(|_| draw(&mut rng, lim.joint_angle * 0.999)),
                q_default: cfg.actuation.default_pose.joint_angles(),
                qd,
                qdd: std::array::from_fn(|j| (qd[j] - prev_qd[j]) / lim.control_dt),
                torques: std::array::from_fn(|j| draw(&mut rng, lim.torque[j])),
                soft_limits: std::array::from_fn(soft),
                action: std::array::from_fn(|_| draw(&mut rng, lim.action)),
                prev_action: std::array::from_fn(|_| draw(&mut rng, lim.action)),
                foot_contact: [rng.random_bool(0.5), rng.random_bool(0.5)],
                foot_contact_time: [rng.random_range(0.0..20.0), rng.random_range(0.0..20.0)],
                foot_air_time: [rng.random_range(0.0..20.0), rng.random_range(0.0..20.0)],
                foot_vel: [draw_vec(&mut rng, lim.foot_speed), draw_vec(&mut rng, lim.foot_speed)],
                foot_height: [draw(&mut rng, lim.height), draw(&mut rng, lim.height)],
                gait_phase: rng.random_range(0.0..1.0),
                terminated: rng.random_bool(0.5),
            };
            for term in RewardTerm::ALL {
                let (value, bound) = (term.value(&inp, &cfg.rewards), term_bound(term, &lim, &cfg));
                assert!(value >= 0.0 && value <= bound, "{term:?}: {value} > {bound}");
                let r = reached.entry(term).or_insert(0.0f32);
                *r = r.max(value / bound);
            }
        }
        for (term, r) in reached {
            assert!(r > 0.05, "{term:?} reaches only {r} of its bound");
        }
    }
}

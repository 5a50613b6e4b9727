//! Typed simulation configuration: physics, actuation, task, randomization and rewards.
//!
//! Every struct here is what a TOML preset deserializes into (unknown keys are rejected by name)
//! and `SimConfig::validate` checks the values once, at start-up, with errors that name the
//! field and the allowed values. Presets themselves live in the workspace's `presets/` folder.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::reward_term::RewardTerm;

/// A configuration value that failed validation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid config `{field}` = {value}: allowed {allowed}")]
pub struct ConfigError {
    /// Dotted path of the field.
    pub field: String,
    /// The offending value, as written.
    pub value: String,
    /// What would have been accepted.
    pub allowed: String,
}

fn check(ok: bool, field: &str, value: impl std::fmt::Display, allowed: &str) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError {
            field: field.into(),
            value: value.to_string(),
            allowed: allowed.into(),
        })
    }
}

/// The whole simulation configuration.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Integrator and solver.
    pub physics: PhysicsConfig,
    /// PD gains, action scale, default pose.
    pub actuation: ActuationConfig,
    /// The velocity-tracking task.
    pub task: TaskConfig,
    /// Reward terms and weights.
    pub rewards: RewardConfig,
}

impl SimConfig {
    /// Checks every value; the first problem is returned.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.physics.validate()?;
        self.actuation.validate()?;
        self.task.validate()?;
        self.rewards.validate()
    }

    /// Control period in seconds (physics dt times decimation).
    pub fn control_dt_s(&self) -> f32 {
        self.physics.dt_s * self.physics.decimation as f32
    }

    /// Episode length in control steps.
    pub fn episode_steps(&self) -> u32 {
        (self.task.episode_length_s / self.control_dt_s()).round() as u32
    }
}

/// Integrator and solver settings (the same for training, evaluation and benchmarks).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PhysicsConfig {
    /// Physics time step in seconds.
    pub dt_s: f32,
    /// Physics steps per control step.
    pub decimation: u32,
    /// Rapier solver iterations per step.
    pub solver_iterations: usize,
    /// Rapier internal PGS iterations per solver iteration.
    pub pgs_iterations: usize,
    /// Rapier stabilization iterations per solver iteration.
    pub stabilization_iterations: usize,
}

impl Default for PhysicsConfig {
    fn default() -> Self {
        // One solver iteration with one stabilization pass: stable for standing, walking and falls
        // in the physics tests, and about half the cost of two (BENCHMARKS.md).
        Self {
            dt_s: 0.005,
            decimation: 4,
            solver_iterations: 1,
            pgs_iterations: 1,
            stabilization_iterations: 1,
        }
    }
}

impl PhysicsConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check(
            self.dt_s > 0.0 && self.dt_s <= 0.02,
            "physics.dt_s",
            self.dt_s,
            "(0, 0.02]",
        )?;
        check(
            (1..=20).contains(&self.decimation),
            "physics.decimation",
            self.decimation,
            "1..=20",
        )?;
        check(
            (1..=16).contains(&self.solver_iterations),
            "physics.solver_iterations",
            self.solver_iterations,
            "1..=16",
        )?;
        check(
            (1..=8).contains(&self.pgs_iterations),
            "physics.pgs_iterations",
            self.pgs_iterations,
            "1..=8",
        )?;
        check(
            self.stabilization_iterations <= 8,
            "physics.stabilization_iterations",
            self.stabilization_iterations,
            "0..=8",
        )
    }
}

/// A value per joint group (left and right legs share them).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GroupValues {
    /// Hip pitch.
    pub hip_pitch: f32,
    /// Hip roll.
    pub hip_roll: f32,
    /// Hip yaw.
    pub hip_yaw: f32,
    /// Knee.
    pub knee: f32,
    /// Ankle pitch and roll.
    pub ankle: f32,
}

impl GroupValues {
    /// The value for joint `joint_idx` in policy order.
    pub fn for_joint(&self, joint_idx: usize) -> f32 {
        use crate::robot::JointGroup::*;
        match crate::robot::JointGroup::of(joint_idx) {
            HipPitch => self.hip_pitch,
            HipRoll => self.hip_roll,
            HipYaw => self.hip_yaw,
            Knee => self.knee,
            Ankle => self.ankle,
        }
    }

    fn all(&self) -> [f32; 5] {
        [self.hip_pitch, self.hip_roll, self.hip_yaw, self.knee, self.ankle]
    }
}

/// The default (standing) pose of one leg, mirrored to the other.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LegPose {
    /// Hip pitch angle in radians.
    pub hip_pitch: f32,
    /// Hip roll angle (left leg; the right leg gets the negative).
    pub hip_roll: f32,
    /// Hip yaw angle (left leg; the right leg gets the negative).
    pub hip_yaw: f32,
    /// Knee angle.
    pub knee: f32,
    /// Ankle pitch angle.
    pub ankle_pitch: f32,
    /// Ankle roll angle (left leg; the right leg gets the negative).
    pub ankle_roll: f32,
}

impl LegPose {
    /// The 12 joint angles in policy order.
    pub fn joint_angles(&self) -> [f32; 12] {
        let l = [
            self.hip_pitch,
            self.hip_roll,
            self.hip_yaw,
            self.knee,
            self.ankle_pitch,
            self.ankle_roll,
        ];
        let r = [
            self.hip_pitch,
            -self.hip_roll,
            -self.hip_yaw,
            self.knee,
            self.ankle_pitch,
            -self.ankle_roll,
        ];
        let mut q = [0.0; 12];
        q[..6].copy_from_slice(&l);
        q[6..].copy_from_slice(&r);
        q
    }
}

/// PD actuation: `target = default + action_scale * action`, torque computed every substep.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ActuationConfig {
    /// Name of the preset these values came from (recorded in run directories).
    pub preset: String,
    /// Proportional gains in N m/rad.
    pub kp: GroupValues,
    /// Derivative gains in N m s/rad.
    pub kd: GroupValues,
    /// Scale from policy action to joint-target offset in radians.
    pub action_scale: f32,
    /// Actions are clipped to +-this before scaling.
    pub action_clip: f32,
    /// Default joint pose.
    pub default_pose: LegPose,
    /// Pelvis height at reset above the terrain, in metres.
    pub reset_height: f32,
}

impl Default for ActuationConfig {
    /// The training preset (unitree_rl_gym's G1 gains, scale and pose).
    fn default() -> Self {
        Self {
            preset: "train".into(),
            kp: GroupValues {
                hip_pitch: 100.0,
                hip_roll: 100.0,
                hip_yaw: 100.0,
                knee: 150.0,
                ankle: 40.0,
            },
            kd: GroupValues {
                hip_pitch: 2.0,
                hip_roll: 2.0,
                hip_yaw: 2.0,
                knee: 4.0,
                ankle: 2.0,
            },
            action_scale: 0.25,
            action_clip: 100.0,
            default_pose: LegPose {
                hip_pitch: -0.1,
                hip_roll: 0.0,
                hip_yaw: 0.0,
                knee: 0.3,
                ankle_pitch: -0.2,
                ankle_roll: 0.0,
            },
            reset_height: 0.80,
        }
    }
}

impl ActuationConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check(
            self.kp.all().iter().all(|&k| k > 0.0 && k < 5000.0),
            "actuation.kp",
            format!("{:?}", self.kp),
            "each in (0, 5000)",
        )?;
        check(
            self.kd.all().iter().all(|&k| (0.0..500.0).contains(&k)),
            "actuation.kd",
            format!("{:?}", self.kd),
            "each in [0, 500)",
        )?;
        check(
            self.action_scale > 0.0 && self.action_scale <= 2.0,
            "actuation.action_scale",
            self.action_scale,
            "(0, 2]",
        )?;
        check(self.action_clip > 0.0, "actuation.action_clip", self.action_clip, "> 0")?;
        check(
            self.reset_height > 0.3 && self.reset_height < 1.5,
            "actuation.reset_height",
            self.reset_height,
            "(0.3, 1.5)",
        )
    }
}

/// The named tasks.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum TaskName {
    /// Flat ground, nominal dynamics.
    #[default]
    Flat,
    /// Flat ground, pushes and mild randomization.
    Push,
    /// Flat ground, the study's wide randomization.
    Randomized,
    /// Rough terrain with a level curriculum.
    Terrain,
}

/// The velocity-tracking task.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// Which task this is.
    pub name: TaskName,
    /// Episode time limit in seconds (a truncation, not a termination).
    pub episode_length_s: f32,
    /// Command sampling.
    pub commands: CommandConfig,
    /// Termination rules.
    pub terminations: TerminationConfig,
    /// Observation noise.
    pub observation: ObservationConfig,
    /// Reset distribution.
    pub reset: ResetConfig,
    /// Random pushes.
    pub pushes: PushConfig,
    /// Dynamics randomization ranges.
    pub randomization: RandomizationConfig,
    /// How training widens the randomization ranges from the nominal point (off by default:
    /// the full ranges from the first episode).
    pub randomization_curriculum: RandomizationCurriculum,
    /// Terrain generation and curriculum (used by the `terrain` task).
    pub terrain: TerrainConfig,
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self {
            name: TaskName::Flat,
            episode_length_s: 20.0,
            commands: CommandConfig::default(),
            terminations: TerminationConfig::default(),
            observation: ObservationConfig::default(),
            reset: ResetConfig::default(),
            pushes: PushConfig::default(),
            randomization: RandomizationConfig::default(),
            randomization_curriculum: RandomizationCurriculum::default(),
            terrain: TerrainConfig::default(),
        }
    }
}

impl TaskConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check(
            self.episode_length_s > 0.0,
            "task.episode_length_s",
            self.episode_length_s,
            "> 0",
        )?;
        self.commands.validate()?;
        self.terminations.validate()?;
        self.pushes.validate()?;
        self.randomization.validate()?;
        self.randomization_curriculum.validate()?;
        self.terrain.validate()
    }
}

/// A closed interval `[lo, hi]`; `lo == hi` pins the value.
pub type Range = [f32; 2];

fn check_range(r: Range, field: &str, bounds: Range) -> Result<(), ConfigError> {
    check(
        r[0] <= r[1] && r[0] >= bounds[0] && r[1] <= bounds[1],
        field,
        format!("{r:?}"),
        &format!("[lo, hi] with {} <= lo <= hi <= {}", bounds[0], bounds[1]),
    )
}

/// Velocity commands (Isaac Lab's G1 flat ranges by default).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CommandConfig {
    /// Forward velocity range in m/s.
    pub lin_vel_x: Range,
    /// Lateral velocity range in m/s.
    pub lin_vel_y: Range,
    /// Yaw rate range in rad/s (also the clip of the heading controller).
    pub ang_vel_z: Range,
    /// Fraction of envs whose yaw rate comes from a heading target.
    pub heading_fraction: f32,
    /// Heading controller gain: yaw rate = stiffness * heading error.
    pub heading_stiffness: f32,
    /// Fraction of envs commanded to stand still.
    pub standing_fraction: f32,
    /// Resampling period in seconds.
    pub resample_s: f32,
}

impl Default for CommandConfig {
    fn default() -> Self {
        Self {
            lin_vel_x: [0.0, 1.0],
            lin_vel_y: [-0.5, 0.5],
            ang_vel_z: [-1.0, 1.0],
            heading_fraction: 1.0,
            heading_stiffness: 0.5,
            standing_fraction: 0.02,
            resample_s: 10.0,
        }
    }
}

impl CommandConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check_range(self.lin_vel_x, "task.commands.lin_vel_x", [-5.0, 5.0])?;
        check_range(self.lin_vel_y, "task.commands.lin_vel_y", [-5.0, 5.0])?;
        check_range(self.ang_vel_z, "task.commands.ang_vel_z", [-5.0, 5.0])?;
        check(
            (0.0..=1.0).contains(&self.heading_fraction),
            "task.commands.heading_fraction",
            self.heading_fraction,
            "[0, 1]",
        )?;
        check(
            (0.0..=1.0).contains(&self.standing_fraction),
            "task.commands.standing_fraction",
            self.standing_fraction,
            "[0, 1]",
        )?;
        check(
            self.resample_s > 0.0,
            "task.commands.resample_s",
            self.resample_s,
            "> 0",
        )
    }
}

/// What ends an episode as a failure.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TerminationConfig {
    /// Robot parts whose contact with the ground terminates (collider part names).
    pub contact_parts: Vec<String>,
    /// Minimum pelvis height above the terrain under it, in metres.
    pub min_base_height: f32,
    /// Maximum |roll| in radians.
    pub max_roll: f32,
    /// Maximum |pitch| in radians.
    pub max_pitch: f32,
    /// Base speed (m/s) above which the state counts as diverged.
    pub max_base_speed: f32,
}

impl Default for TerminationConfig {
    fn default() -> Self {
        Self {
            contact_parts: ["pelvis", "torso", "head", "left_thigh", "right_thigh"]
                .map(String::from)
                .to_vec(),
            min_base_height: 0.5,
            max_roll: 0.8,
            max_pitch: 1.0,
            max_base_speed: 20.0,
        }
    }
}

/// Collider part names a termination rule may name.
pub const CONTACT_PARTS: [&str; 11] = [
    "pelvis",
    "torso",
    "head",
    "left_hip",
    "right_hip",
    "left_thigh",
    "right_thigh",
    "left_shin",
    "right_shin",
    "left_linkage_brace",
    "right_linkage_brace",
];

impl TerminationConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        for part in &self.contact_parts {
            check(
                CONTACT_PARTS.contains(&part.as_str()),
                "task.terminations.contact_parts",
                part,
                &format!("{CONTACT_PARTS:?}"),
            )?;
        }
        check(
            (0.0..1.5).contains(&self.min_base_height),
            "task.terminations.min_base_height",
            self.min_base_height,
            "[0, 1.5)",
        )?;
        check(self.max_roll > 0.0, "task.terminations.max_roll", self.max_roll, "> 0")?;
        check(
            self.max_pitch > 0.0,
            "task.terminations.max_pitch",
            self.max_pitch,
            "> 0",
        )?;
        check(
            self.max_base_speed > 0.0,
            "task.terminations.max_base_speed",
            self.max_base_speed,
            "> 0",
        )
    }
}

/// Uniform additive observation noise, Isaac Lab's levels by default.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationConfig {
    /// Whether noise is added (off for evaluation).
    pub noise: bool,
    /// Base linear velocity noise half-width.
    pub lin_vel: f32,
    /// Base angular velocity noise half-width.
    pub ang_vel: f32,
    /// Projected gravity noise half-width.
    pub gravity: f32,
    /// Joint position noise half-width.
    pub joint_pos: f32,
    /// Joint velocity noise half-width.
    pub joint_vel: f32,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self {
            noise: true,
            lin_vel: 0.1,
            ang_vel: 0.2,
            gravity: 0.05,
            joint_pos: 0.01,
            joint_vel: 1.5,
        }
    }
}

/// The reset distribution.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ResetConfig {
    /// Uniform joint-angle noise half-width around the default pose, radians.
    pub joint_noise: f32,
    /// Whether the yaw is uniform in (-pi, pi].
    pub random_yaw: bool,
    /// Whether each env's first episode starts at a random step of the time limit.
    pub stagger_first_episode: bool,
}

impl Default for ResetConfig {
    fn default() -> Self {
        Self {
            joint_noise: 0.05,
            random_yaw: true,
            stagger_first_episode: true,
        }
    }
}

/// Pushes: the study's scheduled ones plus random ones.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PushConfig {
    /// Whether pushes happen at all.
    pub enabled: bool,
    /// Push magnitude range (horizontal velocity change) in m/s.
    pub magnitude: Range,
    /// Control steps within each episode at which a push is scheduled (the study's 5, 10, 15).
    pub scheduled_steps: Vec<u32>,
    /// Interval range between random pushes, seconds.
    pub interval_s: Range,
    /// A second push regime for training once a policy walks (absent: one regime throughout).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub late: Option<LatePushes>,
}

impl Default for PushConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            magnitude: [0.0, 0.0],
            scheduled_steps: vec![],
            interval_s: [5.0, 10.0],
            late: None,
        }
    }
}

/// Harder, more frequent pushes late in training: once a run has trained `from_env_steps` env
/// steps, every push of a training env (random or scheduled) draws its magnitude from
/// `magnitude` (times the curriculum's push scale where the curriculum scales pushes, as the
/// task's own magnitudes are: 1 once it has reached the task's full ranges) and the time to the
/// next random push from `interval_s`. It acts only where `enabled` is set. Why: a policy that walks under randomization falls
/// mostly to the strongest pushes of the task's range (docs/runs/LEDGER.md, `gate-mlp-entfork`),
/// and in 20 s episodes with pushes 5-10 s apart it meets few of them. The trainer (`dynamite
/// train`, the learner service) switches the regime by the env steps trained, so a resume is
/// exact; evaluations never use it.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LatePushes {
    /// The env steps a run has trained before its rollouts use this regime (the default: the
    /// 3,000 iterations of 12,288 env steps the gate's MLP walked under randomization with).
    pub from_env_steps: u64,
    /// Push magnitude range (horizontal velocity change) in m/s.
    pub magnitude: Range,
    /// Interval range between random pushes, seconds.
    pub interval_s: Range,
}

impl Default for LatePushes {
    fn default() -> Self {
        Self {
            from_env_steps: 36_864_000,
            magnitude: [0.5, 2.5],
            interval_s: [2.5, 5.0],
        }
    }
}

impl PushConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check_range(self.magnitude, "task.pushes.magnitude", [0.0, 20.0])?;
        check_range(self.interval_s, "task.pushes.interval_s", [0.1, 1000.0])?;
        if let Some(late) = &self.late {
            check_range(late.magnitude, "task.pushes.late.magnitude", [0.0, 20.0])?;
            check_range(late.interval_s, "task.pushes.late.interval_s", [0.1, 1000.0])?;
        }
        Ok(())
    }

    /// Whether the rollouts collected after `env_steps_trained` env steps use the late regime.
    pub fn late_at(&self, env_steps_trained: u64) -> bool {
        self.late.is_some_and(|late| env_steps_trained >= late.from_env_steps)
    }

    /// The magnitude and interval ranges of a push under the late regime or not.
    pub fn ranges(&self, late: bool) -> (Range, Range) {
        match self.late {
            Some(l) if late => (l.magnitude, l.interval_s),
            _ => (self.magnitude, self.interval_s),
        }
    }
}

/// Per-episode dynamics ranges (a range with `lo == hi` pins the factor and has no aux target).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RandomizationConfig {
    /// Robot-ground friction coefficient.
    pub friction: Range,
    /// Mass added to the pelvis/torso body in kg.
    pub added_mass: Range,
    /// Centre-of-mass offset of the pelvis/torso body along x, y, z (m), the same range for each.
    pub com_offset: Range,
    /// Motor strength (scales the torque limit and the realized torque).
    pub motor_strength: Range,
    /// Proportional-gain scale.
    pub kp_scale: Range,
    /// Derivative-gain scale.
    pub kd_scale: Range,
    /// Robot-ground restitution.
    pub restitution: Range,
    /// Contact stiffness: natural frequency of the ground contact constraint in Hz (lower is softer).
    pub contact_stiffness_hz: Range,
    /// Action delay in control steps (integers).
    pub delay_steps: [u32; 2],
}

/// The largest action delay the FIFO supports (the sweeps go up to 10).
pub const MAX_DELAY_STEPS: u32 = 10;

impl Default for RandomizationConfig {
    /// Nominal dynamics: every factor pinned.
    fn default() -> Self {
        Self {
            friction: [1.0, 1.0],
            added_mass: [0.0, 0.0],
            com_offset: [0.0, 0.0],
            motor_strength: [1.0, 1.0],
            kp_scale: [1.0, 1.0],
            kd_scale: [1.0, 1.0],
            restitution: [0.0, 0.0],
            contact_stiffness_hz: [60.0, 60.0],
            delay_steps: [0, 0],
        }
    }
}

impl RandomizationConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check_range(self.friction, "task.randomization.friction", [0.0, 5.0])?;
        check_range(self.added_mass, "task.randomization.added_mass", [-5.0, 20.0])?;
        check_range(self.com_offset, "task.randomization.com_offset", [-0.2, 0.2])?;
        check_range(self.motor_strength, "task.randomization.motor_strength", [0.05, 2.0])?;
        check_range(self.kp_scale, "task.randomization.kp_scale", [0.05, 3.0])?;
        check_range(self.kd_scale, "task.randomization.kd_scale", [0.0, 3.0])?;
        check_range(self.restitution, "task.randomization.restitution", [0.0, 1.0])?;
        check_range(
            self.contact_stiffness_hz,
            "task.randomization.contact_stiffness_hz",
            [5.0, 500.0],
        )?;
        let [lo, hi] = self.delay_steps;
        check(
            lo <= hi && hi <= MAX_DELAY_STEPS,
            "task.randomization.delay_steps",
            format!("{:?}", self.delay_steps),
            &format!("[lo, hi] with 0 <= lo <= hi <= {MAX_DELAY_STEPS}"),
        )
    }
}

/// A curriculum over the randomization ranges: training starts at `start_scale` of the ranges
/// (0: the nominal point) and widens them by `step` after each iteration whose finished episodes
/// last at least `min_length_fraction` of the time limit on average and track the command within
/// `max_tracking_error` m/s, until the full ranges (scale 1) are reached. The scale never shrinks.
/// Evaluation always uses the full ranges; the scale is logged per iteration and saved with
/// every checkpoint, so a resumed run continues where it was.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RandomizationCurriculum {
    /// Whether the curriculum runs (otherwise the full ranges from the start).
    pub enabled: bool,
    /// The scale of the first iteration, in [0, 1].
    pub start_scale: f32,
    /// How much the scale grows after a qualifying iteration, in (0, 1].
    pub step: f32,
    /// Mean episode length, as a fraction of the time limit, an iteration must reach.
    pub min_length_fraction: f32,
    /// Mean tracking error (m/s) an iteration must stay within.
    pub max_tracking_error: f32,
    /// Whether the push magnitudes grow with the same scale (pushes of `scale` × the task's
    /// magnitude range; none at scale 0). Off: full-size pushes from the first iteration.
    pub scale_pushes: bool,
}

impl Default for RandomizationCurriculum {
    fn default() -> Self {
        Self {
            enabled: false,
            start_scale: 0.0,
            step: 0.05,
            min_length_fraction: 0.8,
            max_tracking_error: 0.4,
            scale_pushes: false,
        }
    }
}

impl RandomizationCurriculum {
    /// The scale training starts with: `start_scale` when enabled, else the full ranges.
    pub fn initial_scale(&self) -> f32 {
        if self.enabled { self.start_scale } else { 1.0 }
    }

    /// The scale after an iteration at `scale` whose finished episodes had mean length
    /// `length_fraction` of the time limit and mean tracking error `tracking_error` (None when
    /// no episode finished, or none was long enough to measure tracking).
    pub fn next_scale(&self, scale: f32, length_fraction: Option<f32>, tracking_error: Option<f32>) -> f32 {
        if !self.enabled || scale >= 1.0 {
            return 1.0;
        }
        // Tracking is measured from t >= 2 s on: an iteration without a measurement had only
        // short episodes, which the length gate already refuses at any useful threshold.
        let qualifies = length_fraction.is_some_and(|l| l >= self.min_length_fraction)
            && tracking_error.is_none_or(|e| e <= self.max_tracking_error);
        if qualifies { (scale + self.step).min(1.0) } else { scale }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let f = "task.randomization_curriculum";
        check(
            (0.0..=1.0).contains(&self.start_scale),
            &format!("{f}.start_scale"),
            self.start_scale,
            "[0, 1]",
        )?;
        check(
            self.step > 0.0 && self.step <= 1.0,
            &format!("{f}.step"),
            self.step,
            "(0, 1]",
        )?;
        check(
            (0.0..=1.0).contains(&self.min_length_fraction),
            &format!("{f}.min_length_fraction"),
            self.min_length_fraction,
            "[0, 1]",
        )?;
        check(
            self.max_tracking_error > 0.0,
            &format!("{f}.max_tracking_error"),
            self.max_tracking_error,
            "> 0 (m/s)",
        )
    }
}

/// Terrain tiles and their curriculum.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TerrainConfig {
    /// Tile side length in metres.
    pub tile_size_m: f32,
    /// Heightfield cell size in metres.
    pub cell_size_m: f32,
    /// Number of difficulty levels.
    pub n_levels: u32,
    /// Highest starting level.
    pub max_start_level: u32,
    /// Largest rough-patch height amplitude at the top level, metres.
    pub max_roughness_m: f32,
    /// Largest slope at the top level (rise over run).
    pub max_slope: f32,
    /// Largest stair step height at the top level, metres.
    pub max_step_height_m: f32,
    /// Distance walked (m) in an episode that promotes an env one level.
    pub promote_distance_m: f32,
}

impl Default for TerrainConfig {
    fn default() -> Self {
        Self {
            tile_size_m: 8.0,
            cell_size_m: 0.1,
            n_levels: 10,
            max_start_level: 4,
            max_roughness_m: 0.10,
            max_slope: 0.4,
            max_step_height_m: 0.20,
            promote_distance_m: 4.0,
        }
    }
}

impl TerrainConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check(
            self.tile_size_m >= 2.0 && self.tile_size_m <= 50.0,
            "task.terrain.tile_size_m",
            self.tile_size_m,
            "[2, 50]",
        )?;
        check(
            self.cell_size_m >= 0.02 && self.cell_size_m <= 0.5,
            "task.terrain.cell_size_m",
            self.cell_size_m,
            "[0.02, 0.5]",
        )?;
        check(
            (1..=50).contains(&self.n_levels),
            "task.terrain.n_levels",
            self.n_levels,
            "1..=50",
        )?;
        check(
            self.max_start_level < self.n_levels,
            "task.terrain.max_start_level",
            self.max_start_level,
            "< n_levels",
        )
    }
}

/// Reward terms, their weights (each term is multiplied by weight and the control dt) and
/// their parameters.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Name of the preset these values came from.
    pub preset: String,
    /// Weight of each active term.
    pub weights: BTreeMap<RewardTerm, f32>,
    /// Clip the per-step total at zero from below (unitree_rl_gym's `only_positive_rewards`).
    pub only_positive: bool,
    /// Std of the linear-velocity tracking kernel exp(-err^2 / std^2).
    pub tracking_lin_std: f32,
    /// Std of the yaw-rate tracking kernel.
    pub tracking_ang_std: f32,
    /// Feet air-time threshold in seconds.
    pub air_time_threshold_s: f32,
    /// Target pelvis height for `base_height`.
    pub base_height_target: f32,
    /// Target swing-foot height for `feet_swing_height`.
    pub swing_height_target: f32,
    /// Gait period in seconds for the `contact` (gait phase) term.
    pub gait_period_s: f32,
    /// Fraction of the gait period spent in stance.
    pub stance_fraction: f32,
    /// Soft joint-limit fraction for `dof_pos_limits`.
    pub soft_limit_fraction: f32,
}

impl Default for RewardConfig {
    /// Isaac Lab's G1 flat terms and weights, without the arm/finger/torso joint terms.
    fn default() -> Self {
        use RewardTerm::*;
        let weights = [
            (TrackLinVelXyExp, 1.0),
            (TrackAngVelZExp, 1.0),
            (LinVelZL2, -0.2),
            (AngVelXyL2, -0.05),
            (DofTorquesL2, -2.0e-6),
            (DofAccL2, -1.0e-7),
            (ActionRateL2, -0.005),
            (FeetAirTime, 0.75),
            (FlatOrientationL2, -1.0),
            (DofPosLimits, -1.0),
            (TerminationPenalty, -200.0),
            (FeetSlide, -0.1),
            (JointDeviationHip, -0.1),
        ]
        .into_iter()
        .collect();
        Self {
            preset: "isaaclab".into(),
            weights,
            only_positive: false,
            tracking_lin_std: 0.5,
            tracking_ang_std: 0.5,
            air_time_threshold_s: 0.4,
            base_height_target: 0.78,
            swing_height_target: 0.08,
            gait_period_s: 0.8,
            stance_fraction: 0.55,
            soft_limit_fraction: 0.9,
        }
    }
}

impl RewardConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        for (term, w) in &self.weights {
            check(
                w.is_finite(),
                &format!("rewards.weights.{}", term.name()),
                w,
                "a finite number",
            )?;
        }
        check(
            self.tracking_lin_std > 0.0,
            "rewards.tracking_lin_std",
            self.tracking_lin_std,
            "> 0",
        )?;
        check(
            self.tracking_ang_std > 0.0,
            "rewards.tracking_ang_std",
            self.tracking_ang_std,
            "> 0",
        )?;
        check(
            self.gait_period_s > 0.0,
            "rewards.gait_period_s",
            self.gait_period_s,
            "> 0",
        )?;
        check(
            (0.0..=1.0).contains(&self.stance_fraction),
            "rewards.stance_fraction",
            self.stance_fraction,
            "[0, 1]",
        )?;
        check(
            (0.0..=1.0).contains(&self.soft_limit_fraction),
            "rewards.soft_limit_fraction",
            self.soft_limit_fraction,
            "[0, 1]",
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaled_ranges_grow_from_the_nominal_point_to_the_full_ranges() {
        let full = RandomizationConfig {
            friction: [0.3, 2.0],
            added_mass: [-2.0, 5.0],
            contact_stiffness_hz: [30.0, 90.0],
            delay_steps: [0, 3],
            ..RandomizationConfig::default()
        };
        let none = full.scaled(0.0);
        assert_eq!(
            none,
            RandomizationConfig::default(),
            "scale 0 pins every factor at nominal"
        );
        let half = full.scaled(0.5);
        assert!((half.friction[0] - 0.65).abs() < 1e-6 && (half.friction[1] - 1.5).abs() < 1e-6);
        assert!((half.added_mass[0] + 1.0).abs() < 1e-6 && (half.added_mass[1] - 2.5).abs() < 1e-6);
        assert_eq!(half.contact_stiffness_hz, [45.0, 75.0]);
        assert_eq!(half.delay_steps, [0, 2]);
        assert_eq!(full.scaled(1.0), full);
    }

    #[test]
    fn the_curriculum_widens_only_after_long_well_tracked_iterations_and_stops_at_one() {
        let c = RandomizationCurriculum {
            enabled: true,
            step: 0.25,
            ..RandomizationCurriculum::default()
        };
        assert_eq!(c.initial_scale(), 0.0);
        assert_eq!(c.next_scale(0.0, Some(0.9), Some(0.3)), 0.25);
        assert_eq!(c.next_scale(0.25, Some(0.5), Some(0.3)), 0.25, "episodes too short");
        assert_eq!(c.next_scale(0.25, Some(0.9), Some(0.6)), 0.25, "tracking too poor");
        assert_eq!(c.next_scale(0.25, None, None), 0.25, "no episode finished");
        assert_eq!(
            c.next_scale(0.25, Some(0.9), None),
            0.5,
            "tracking unmeasured: the length decides"
        );
        assert_eq!(c.next_scale(0.9, Some(1.0), Some(0.1)), 1.0);
        assert_eq!(c.next_scale(1.0, Some(0.1), Some(2.0)), 1.0, "the scale never shrinks");
        let off = RandomizationCurriculum::default();
        assert_eq!((off.initial_scale(), off.next_scale(0.3, None, None)), (1.0, 1.0));
        let bad = RandomizationCurriculum { step: 0.0, ..c };
        let err = bad.validate().expect_err("a zero step never finishes");
        assert_eq!(err.field, "task.randomization_curriculum.step");
    }

    #[test]
    fn defaults_validate() {
        SimConfig::default().validate().expect("defaults are valid");
    }

    #[test]
    fn a_bad_value_names_the_field_and_the_allowed_values() {
        let mut cfg = SimConfig::default();
        cfg.task.randomization.delay_steps = [0, 12];
        let err = cfg.validate().expect_err("delay beyond the FIFO is rejected");
        assert_eq!(err.field, "task.randomization.delay_steps");
        assert!(err.allowed.contains("10"), "{err}");
    }

    #[test]
    fn episode_is_1000_control_steps() {
        assert_eq!(SimConfig::default().episode_steps(), 1000);
    }
}

//! One velocity-tracking env: commands, delay FIFO, pushes, observations, rewards,
//! terminations, resets and episode bookkeeping, on top of a `G1World` (the types it reports
//! are in `episode`).

use std::collections::VecDeque;
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::prelude::{Pose, Rotation, Vector};

use crate::bounds::{MAX_BASE_ANG_SPEED, MAX_JOINT_ANGLE, MAX_JOINT_SPEED, StateLimits, term_bound};
use crate::config::{MAX_DELAY_STEPS, SimConfig, TaskName};
use crate::dynamics::{DynamicsParams, DynamicsPins};
use crate::episode::{EndReason, EpisodeStats, EpisodeSummary, PushEvent, StepOutcome};
use crate::obs::{OBS_DIM, ObsParts, write_obs};
use crate::reward::{RewardInputs, RewardTerm};
use crate::robot::{N_JOINTS, RobotDescription};
use crate::terrain::{Ground, HeightTile, TileKind};
use crate::world::{G1World, PdGains};

/// One env. Serializable whole (physics included) for exact resume; the shared configuration
/// and robot description are not part of the state and are re-attached on restore.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct G1Env {
    #[serde(skip)]
    cfg: Arc<SimConfig>,
    #[serde(skip, default = "crate::robot::bundled_g1")]
    robot: Arc<RobotDescription>,
    rng: ChaCha8Rng,
    world: G1World,
    ground: Ground,
    dynamics: DynamicsParams,
    pins: DynamicsPins,
    /// Fraction of the randomization ranges sampled at resets (the curriculum's scale; 1 = the
    /// task's full ranges).
    randomization_scale: f32,
    gains: PdGains,
    q_default: [f32; N_JOINTS],
    soft_limits: [[f32; 2]; N_JOINTS],
    /// The weighted terms and their weights.
    active_terms: Vec<(RewardTerm, f32)>,
    /// Per active term, the bound its value is clamped to (`bounds::term_bound`). It follows
    /// from the configuration, not the state: it is not saved (saved env states keep their
    /// format) and is recomputed when the configuration is attached.
    #[serde(skip)]
    term_bounds: Vec<f32>,
    contact_part_mask: Vec<bool>,
    foot_parts: [usize; 2],
    command: [f32; 3],
    heading_target: Option<f32>,
    step_in_episode: u32,
    time_limit: u32,
    next_random_push: u32,
    /// The episode step of the latest push of this episode (random, scheduled or evaluation).
    last_push_step: Option<u32>,
    /// The velocity change of that push in the base's yaw frame at the push (forward, left),
    /// m/s. It only describes the episode (evaluations put falls down to pushes by it), so it is
    /// not saved: saved env states keep their format.
    #[serde(skip)]
    last_push_dv: Option<[f32; 2]>,
    /// Whether pushes follow the task's late regime (`task.pushes.late`). The trainer sets it
    /// before every rollout from the env steps trained, so it is not saved: saved env states keep their
    /// format.
    #[serde(skip)]
    late_pushes: bool,
    eval_pushes: Vec<PushEvent>,
    fifo: VecDeque<[f32; N_JOINTS]>,
    last_action: [f32; N_JOINTS],
    prev_qd: [f32; N_JOINTS],
    foot_contact_time: [f32; 2],
    foot_air_time: [f32; 2],
    spawn_xy: [f32; 2],
    terrain_level: u32,
    terrain_kind: TileKind,
    stats: EpisodeStats,
    n_diverged: u64,
    #[serde(with = "obs_array")]
    obs: [f32; OBS_DIM],
}

/// serde for the observation array (serde derives arrays only up to 32 elements).
mod obs_array {
    use super::OBS_DIM;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(obs: &[f32; OBS_DIM], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(obs.iter())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f32; OBS_DIM], D::Error> {
        let v = Vec::<f32>::deserialize(d)?;
        v.try_into()
            .map_err(|v: Vec<f32>| serde::de::Error::invalid_length(v.len(), &"the observation size"))
    }
}

/// A stream seed for env `env_idx` of a run seeded `seed` (SplitMix64 of both).
pub fn env_seed(seed: u64, env_idx: u64) -> u64 {
    let mut z = seed ^ env_idx.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn rotate_inv(r: &Rotation, v: Vector) -> [f32; 3] {
    (r.inverse() * v).to_array()
}

fn yaw_of(r: &Rotation) -> f32 {
    let fwd = *r * Vector::X;
    fwd.y.atan2(fwd.x)
}

fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    (a + std::f32::consts::PI).rem_euclid(two_pi) - std::f32::consts::PI
}

impl G1Env {
    /// Creates env `env_idx` of a run seeded `seed` and resets it.
    pub fn new(cfg: Arc<SimConfig>, robot: Arc<RobotDescription>, seed: u64, env_idx: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(env_seed(seed, env_idx));
        let randomization_scale = cfg.task.randomization_curriculum.initial_scale();
        let q_default = cfg.actuation.default_pose.joint_angles();
        let soft_limits = std::array::from_fn(|j| {
            let [lo, hi] = robot.links[j].limits;
            let (mid, half) = ((lo + hi) / 2.0, (hi - lo) / 2.0 * cfg.rewards.soft_limit_fraction);
            [mid - half, mid + half]
        });
        let active_terms: Vec<(RewardTerm, f32)> = cfg
            .rewards
            .weights
            .iter()
            .filter(|(_, w)| **w != 0.0)
            .map(|(t, w)| (*t, *w))
            .collect();
        let term_bounds = term_bounds(&active_terms, &cfg, &robot);
        let terrain_level = rng.random_range(0..=cfg.task.terrain.max_start_level);
        let terrain_kind = TileKind::ALL[(env_idx as usize) % TileKind::ALL.len()];
        let dynamics = DynamicsParams::nominal();
        let ground = Ground::Flat;
        let world = G1World::build(&robot, &cfg.physics, &dynamics, &ground, Pose::IDENTITY, &q_default);
        let parts = world.parts();
        let contact_part_mask = parts
            .iter()
            .map(|p| cfg.task.terminations.contact_parts.contains(&p.name))
            .collect();
        let foot = |name: &str| parts.iter().position(|p| p.name == name).expect("the G1 has both feet");
        let foot_parts = [foot("left_foot"), foot("right_foot")];
        let time_limit = cfg.episode_steps();
        let mut env = Self {
            gains: PdGains::new(&cfg.actuation, &dynamics),
            cfg,
            robot,
            rng,
            world,
            ground,
            dynamics,
            pins: DynamicsPins::default(),
            randomization_scale,
            q_default,
            soft_limits,
            active_terms,
            term_bounds,
            contact_part_mask,
            foot_parts,
            command: [0.0; 3],
            heading_target: None,
            step_in_episode: 0,
            time_limit,
            next_random_push: u32::MAX,
            last_push_step: None,
            last_push_dv: None,
            late_pushes: false,
            eval_pushes: Vec::new(),
            fifo: VecDeque::with_capacity(MAX_DELAY_STEPS as usize + 1),
            last_action: [0.0; N_JOINTS],
            prev_qd: [0.0; N_JOINTS],
            foot_contact_time: [0.0; 2],
            foot_air_time: [0.0; 2],
            spawn_xy: [0.0; 2],
            terrain_level,
            terrain_kind,
            stats: EpisodeStats::default(),
            n_diverged: 0,
            obs: [0.0; OBS_DIM],
        };
        env.reset();
        if env.cfg.task.reset.stagger_first_episode {
            env.step_in_episode = env.rng.random_range(0..env.time_limit);
        }
        env
    }

    /// The current observation.
    pub fn obs(&self) -> &[f32; OBS_DIM] {
        &self.obs
    }

    /// The episode's dynamics.
    pub fn dynamics(&self) -> &DynamicsParams {
        &self.dynamics
    }

    /// The current command (vx, vy, wz).
    pub fn command(&self) -> [f32; 3] {
        self.command
    }

    /// The current velocity-tracking error ||v_xy - cmd_xy|| (m/s) from the true state: base
    /// velocity in the yaw-aligned frame (the definition the episode summaries average).
    pub fn tracking_error_xy(&self) -> f32 {
        let pose = self.world.base_pose();
        let yaw_rot = Rotation::from_rotation_z(yaw_of(&pose.rotation));
        let v = rotate_inv(&yaw_rot, self.world.base_linvel_world());
        (v[0] - self.command[0]).hypot(v[1] - self.command[1])
    }

    /// Control steps since the latest push of the current episode (None before its first).
    pub fn steps_since_push(&self) -> Option<u32> {
        self.last_push_step.map(|s| self.step_in_episode - s)
    }

    /// The velocity change of the latest push of the current episode in the base's yaw frame
    /// at the push, (forward, left) in m/s (None before its first, and in an episode restored
    /// from a saved state until its next push).
    pub fn last_push_dv(&self) -> Option<[f32; 2]> {
        self.last_push_step.and(self.last_push_dv)
    }

    /// The speed change of the latest push of the current episode, m/s (None as for
    /// [`Self::last_push_dv`]).
    pub fn last_push_speed(&self) -> Option<f32> {
        self.last_push_dv().map(|[f, l]| f.hypot(l))
    }

    /// Control steps into the current episode.
    pub fn step_in_episode(&self) -> u32 {
        self.step_in_episode
    }

    /// The robot description this env simulates.
    pub fn robot(&self) -> &Arc<RobotDescription> {
        &self.robot
    }

    /// Re-attaches the shared configuration and robot after deserialization (they are not part
    /// of the saved state).
    pub fn attach(&mut self, cfg: Arc<SimConfig>, robot: Arc<RobotDescription>) {
        self.term_bounds = term_bounds(&self.active_terms, &cfg, &robot);
        self.cfg = cfg;
        self.robot = robot;
    }

    /// How many episodes ended because the physics diverged.
    pub fn n_diverged(&self) -> u64 {
        self.n_diverged
    }

    /// The simulated robot (read access for tests, rendering and evaluation).
    pub fn world(&self) -> &G1World {
        &self.world
    }

    /// Mutable access to the simulated robot (fault injection in tests).
    pub fn world_mut(&mut self) -> &mut G1World {
        &mut self.world
    }

    /// The ground of the current episode.
    pub fn ground(&self) -> &Ground {
        &self.ground
    }

    /// Current terrain level (the `terrain` task's curriculum).
    pub fn terrain_level(&self) -> u32 {
        self.terrain_level
    }

    /// Samples the following episodes' dynamics from `scale` of the randomization ranges
    /// (`RandomizationConfig::scaled`; takes effect at the next reset).
    pub fn set_randomization_scale(&mut self, scale: f32) {
        self.randomization_scale = scale.clamp(0.0, 1.0);
    }

    /// Switches pushes to the task's late regime (`task.pushes.late`) or back; the push already
    /// scheduled stays, the ones after it follow the regime.
    pub fn set_late_pushes(&mut self, late: bool) {
        self.late_pushes = late;
    }

    /// Pins factors for every following episode (takes effect at the next reset).
    pub fn set_pins(&mut self, pins: DynamicsPins) {
        self.pins = pins;
    }

    /// Fixes the command (vx, vy, wz) until the next resample; heading control is switched off.
    pub fn set_command(&mut self, command: [f32; 3]) {
        self.command = command;
        self.heading_target = None;
    }

    /// Schedules exact pushes for the following episodes (evaluation; random pushes stay as
    /// configured).
    pub fn set_eval_pushes(&mut self, pushes: Vec<PushEvent>) {
        self.eval_pushes = pushes;
    }

    /// Starts a new episode: samples dynamics (then applies pins), rebuilds the world with
    /// them, samples the reset state and a command.
    pub fn reset(&mut self) {
        self.dynamics = self.pins.apply(DynamicsParams::sample(
            &self.cfg.task.randomization.scaled(self.randomization_scale),
            &mut self.rng,
        ));
        self.gains = PdGains::new(&self.cfg.actuation, &self.dynamics);
        if self.cfg.task.name == TaskName::Terrain {
            let tile = HeightTile::generate(
                self.terrain_kind,
                self.terrain_level,
                &self.cfg.task.terrain,
                &mut self.rng,
            );
            self.ground = Ground::Tile(Arc::new(tile));
        }
        let reset = &self.cfg.task.reset;
        let yaw = if reset.random_yaw {
            self.rng.random_range(-std::f32::consts::PI..std::f32::consts::PI)
        } else {
            0.0
        };
        let noise = reset.joint_noise;
        let q: [f32; N_JOINTS] = std::array::from_fn(|j| {
            let [lo, hi] = self.robot.links[j].limits;
            let dq = if noise > 0.0 {
                self.rng.random_range(-noise..=noise)
            } else {
                0.0
            };
            (self.q_default[j] + dq).clamp(lo, hi)
        });
        let height = self.cfg.actuation.reset_height + self.ground.height_at(0.0, 0.0);
        let pose = Pose::from_parts(Vector::new(0.0, 0.0, height), Rotation::from_rotation_z(yaw));
        self.world = G1World::build(&self.robot, &self.cfg.physics, &self.dynamics, &self.ground, pose, &q);
        self.step_in_episode = 0;
        self.last_push_step = None;
        self.last_push_dv = None;
        self.fifo.clear();
        self.last_action = [0.0; N_JOINTS];
        self.prev_qd = self.world.joint_velocities();
        self.foot_contact_time = [0.0; 2];
        self.foot_air_time = [0.0; 2];
        self.spawn_xy = [0.0; 2];
        self.stats = EpisodeStats {
            terms: vec![0.0; self.active_terms.len()],
            ..Default::default()
        };
        self.resample_command();
        self.schedule_random_push();
        self.obs = self.observe();
    }

    fn resample_command(&mut self) {
        let c = &self.cfg.task.commands;
        let u = |rng: &mut ChaCha8Rng, r: [f32; 2]| {
            if r[0] < r[1] {
                rng.random_range(r[0]..=r[1])
            } else {
                r[0]
            }
        };
        self.command = [
            u(&mut self.rng, c.lin_vel_x),
            u(&mut self.rng, c.lin_vel_y),
            u(&mut self.rng, c.ang_vel_z),
        ];
        self.heading_target = if self.rng.random::<f32>() < c.heading_fraction {
            Some(self.rng.random_range(-std::f32::consts::PI..std::f32::consts::PI))
        } else {
            None
        };
        if self.rng.random::<f32>() < c.standing_fraction {
            self.command = [0.0; 3];
            self.heading_target = None;
        }
    }

    fn update_heading_command(&mut self) {
        if let Some(target) = self.heading_target {
            let c = &self.cfg.task.commands;
            let err = wrap_angle(target - yaw_of(&self.world.base_pose().rotation));
            self.command[2] = (c.heading_stiffness * err).clamp(c.ang_vel_z[0], c.ang_vel_z[1]);
        }
    }

    fn schedule_random_push(&mut self) {
        let p = &self.cfg.task.pushes;
        self.next_random_push = if p.enabled {
            let dt = self.cfg.control_dt_s();
            let (_, interval_s) = p.ranges(self.late_pushes);
            let s = if interval_s[0] < interval_s[1] {
                self.rng.random_range(interval_s[0]..=interval_s[1])
            } else {
                interval_s[0]
            };
            self.step_in_episode + (s / dt).round().max(1.0) as u32
        } else {
            u32::MAX
        };
    }

    /// The factor on training push magnitudes: the randomization scale when the curriculum
    /// scales pushes, else 1.
    fn push_scale(&self) -> f32 {
        if self.cfg.task.randomization_curriculum.scale_pushes {
            self.randomization_scale
        } else {
            1.0
        }
    }

    fn apply_pushes(&mut self) {
        let step = self.step_in_episode;
        let p = &self.cfg.task.pushes;
        let random_due = step >= self.next_random_push;
        let scheduled = p.enabled && p.scheduled_steps.contains(&step);
        if random_due || scheduled {
            let ([lo, hi], _) = p.ranges(self.late_pushes);
            let mag = if lo < hi { self.rng.random_range(lo..=hi) } else { lo } * self.push_scale();
            let dir = self.rng.random_range(0.0..std::f32::consts::TAU);
            // A curriculum at scale 0 draws the push (the random stream stays the same) but
            // gives none: the episode has not been pushed.
            if mag > 0.0 {
                self.record_push(step, Vector::new(mag * dir.cos(), mag * dir.sin(), 0.0));
            }
            if random_due {
                self.schedule_random_push();
            }
        }
        let evals: Vec<PushEvent> = self.eval_pushes.iter().filter(|e| e.step == step).copied().collect();
        for e in evals {
            self.record_push(step, Vector::new(e.dv[0], e.dv[1], 0.0));
        }
    }

    /// Pushes the base by `dv` (world frame) at episode step `step`, and remembers the push.
    fn record_push(&mut self, step: u32, dv: Vector) {
        let yaw = Rotation::from_rotation_z(yaw_of(&self.world.base_pose().rotation));
        let [forward, left, _] = rotate_inv(&yaw, dv);
        self.world.push(dv);
        self.last_push_step = Some(step);
        self.last_push_dv = Some([forward, left]);
    }

    /// The action the motors act on now: the one from `delay_steps` control steps ago (zero
    /// before the episode had that many steps).
    fn delayed_action(&mut self, action: [f32; N_JOINTS]) -> [f32; N_JOINTS] {
        self.fifo.push_back(action);
        while self.fifo.len() > MAX_DELAY_STEPS as usize + 1 {
            self.fifo.pop_front();
        }
        let k = self.dynamics.delay_steps as usize;
        if self.fifo.len() > k {
            self.fifo[self.fifo.len() - 1 - k]
        } else {
            [0.0; N_JOINTS]
        }
    }

    /// Advances one control step with the policy's `action`.
    pub fn step(&mut self, action: &[f32]) -> StepOutcome {
        let clip = self.cfg.actuation.action_clip;
        let action: [f32; N_JOINTS] = std::array::from_fn(|j| {
            if action[j].is_finite() {
                action[j].clamp(-clip, clip)
            } else {
                0.0
            }
        });
        let prev_action = self.last_action;
        self.last_action = action;
        let applied = self.delayed_action(action);
        let scale = self.cfg.actuation.action_scale;
        let targets: [f32; N_JOINTS] = std::array::from_fn(|j| self.q_default[j] + scale * applied[j]);

        self.apply_pushes();
        let mut forbidden_contact = false;
        let mut foot_contact = [false; 2];
        let mut sane = true;
        for _ in 0..self.cfg.physics.decimation {
            sane = self.world.substep(&targets, &self.gains);
            if !sane {
                break;
            }
            let contacts = self.world.ground_normal_forces(self.cfg.physics.dt_s);
            forbidden_contact |= contacts.iter().any(|(p, _)| self.contact_part_mask[*p]);
            foot_contact = [0, 1].map(|f| {
                contacts
                    .iter()
                    .any(|(p, force)| *p == self.foot_parts[f] && force.z > 1.0)
            });
        }
        self.step_in_episode += 1;

        if !sane || !self.state_is_sane() {
            self.n_diverged += 1;
            let penalty = self.divergence_penalty();
            return self.finish(penalty, EndReason::Diverged);
        }
        let end = self.check_termination(forbidden_contact);
        let inputs = self.reward_inputs(prev_action, foot_contact, end.is_some_and(EndReason::is_termination));
        let reward = self.accumulate_rewards(&inputs);
        self.accumulate_tracking(&inputs);

        if let Some(reason) = end {
            return self.finish(reward, reason);
        }
        let resample_steps = ((self.cfg.task.commands.resample_s / self.cfg.control_dt_s()).round() as u32).max(1);
        if self.step_in_episode.is_multiple_of(resample_steps) {
            self.resample_command();
        }
        self.update_heading_command();
        self.obs = self.observe();
        StepOutcome {
            reward,
            terminated: false,
            truncated: false,
            final_obs: None,
            episode: None,
        }
    }

    fn state_is_sane(&self) -> bool {
        self.world.is_finite()
            && self.world.base_linvel_world().length() < self.cfg.task.terminations.max_base_speed
            && self.world.base_angvel_world().length() < MAX_BASE_ANG_SPEED
            && self.world.joint_velocities().iter().all(|v| v.abs() < MAX_JOINT_SPEED)
            && self.world.joint_positions().iter().all(|q| q.abs() < MAX_JOINT_ANGLE)
    }

    fn check_termination(&self, forbidden_contact: bool) -> Option<EndReason> {
        let t = &self.cfg.task.terminations;
        let pose = self.world.base_pose();
        let g = rotate_inv(&pose.rotation, Vector::new(0.0, 0.0, -1.0));
        // Roll and pitch from the projected gravity (exact for the z-y-x convention).
        let pitch = (-g[0]).clamp(-1.0, 1.0).asin().abs();
        let roll = g[1].atan2(-g[2]).abs();
        let height = pose.translation.z - self.ground.height_at(pose.translation.x, pose.translation.y);
        if forbidden_contact {
            Some(EndReason::BodyContact)
        } else if height < t.min_base_height {
            Some(EndReason::BaseHeight)
        } else if roll > t.max_roll || pitch > t.max_pitch {
            Some(EndReason::Orientation)
        } else if self.step_in_episode >= self.time_limit {
            Some(EndReason::TimeLimit)
        } else {
            None
        }
    }

    fn reward_inputs(
        &mut self,
        prev_action: [f32; N_JOINTS],
        foot_contact: [bool; 2],
        terminated: bool,
    ) -> RewardInputs {
        let dt = self.cfg.control_dt_s();
        let pose = self.world.base_pose();
        let v = self.world.base_linvel_world();
        let w = self.world.base_angvel_world();
        let yaw_rot = Rotation::from_rotation_z(yaw_of(&pose.rotation));
        let qd = self.world.joint_velocities();
        let qdd = std::array::from_fn(|j| (qd[j] - self.prev_qd[j]) / dt);
        self.prev_qd = qd;
        for (f, &in_contact) in foot_contact.iter().enumerate() {
            if in_contact {
                self.foot_contact_time[f] += dt;
                self.foot_air_time[f] = 0.0;
            } else {
                self.foot_air_time[f] += dt;
                self.foot_contact_time[f] = 0.0;
            }
        }
        let foot_body = [6, 12];
        let foot_vel = foot_body.map(|b| self.world.body_linvel(b).to_array());
        let foot_height = foot_body.map(|b| {
            let p = self.world.body_pose(b).translation;
            p.z - self.ground.height_at(p.x, p.y)
        });
        RewardInputs {
            command: self.command,
            lin_vel_base: rotate_inv(&pose.rotation, v),
            lin_vel_yaw: rotate_inv(&yaw_rot, v),
            ang_vel_base: rotate_inv(&pose.rotation, w),
            ang_vel_world: w.to_array(),
            projected_gravity: rotate_inv(&pose.rotation, Vector::new(0.0, 0.0, -1.0)),
            base_height: pose.translation.z - self.ground.height_at(pose.translation.x, pose.translation.y),
            q: self.world.joint_positions(),
            q_default: self.q_default,
            qd,
            qdd,
            torques: self.world.last_torques(),
            soft_limits: self.soft_limits,
            action: self.last_action,
            prev_action,
            foot_contact,
            foot_contact_time: self.foot_contact_time,
            foot_air_time: self.foot_air_time,
            foot_vel,
            foot_height,
            gait_phase: (self.step_in_episode as f32 * dt / self.cfg.rewards.gait_period_s).fract(),
            terminated,
        }
    }

    /// The reward of a step whose physics diverged: the termination penalty alone, booked like
    /// any reward. A diverged episode ends as a fall would; without the penalty, diverging
    /// would be a way out of the fall's penalty that a policy could learn to use.
    fn divergence_penalty(&mut self) -> f32 {
        self.book_rewards(|term| f32::from(u8::from(term == RewardTerm::TerminationPenalty)))
    }

    fn accumulate_rewards(&mut self, inputs: &RewardInputs) -> f32 {
        let cfg = Arc::clone(&self.cfg);
        self.book_rewards(|term| term.value(inputs, &cfg.rewards))
    }

    /// Books one step's reward: each active term's `value` times its weight and the control dt,
    /// into the episode's per-term sums and total. Returns the step's reward.
    fn book_rewards(&mut self, value: impl Fn(RewardTerm) -> f32) -> f32 {
        let dt = self.cfg.control_dt_s();
        let mut total = 0.0;
        for (i, (term, weight)) in self.active_terms.iter().enumerate() {
            // The clamp binds only beyond every state a walking robot reaches (`bounds`); it
            // makes the reward's bound, which the learner checks chunks against, hold. (An env
            // restored but not yet attached to its configuration has no bounds: no clamp.)
            let bound = self.term_bounds.get(i).copied().unwrap_or(f32::INFINITY);
            let r = value(*term).min(bound) * weight * dt;
            self.stats.terms[i] += r;
            total += r;
        }
        if self.cfg.rewards.only_positive {
            total = total.max(0.0);
        }
        self.stats.total += total;
        total
    }

    fn accumulate_tracking(&mut self, inputs: &RewardInputs) {
        if self.step_in_episode as f32 * self.cfg.control_dt_s() >= 2.0 {
            let e = [
                inputs.lin_vel_yaw[0] - inputs.command[0],
                inputs.lin_vel_yaw[1] - inputs.command[1],
            ];
            self.stats.track_xy_sum += (e[0] * e[0] + e[1] * e[1]).sqrt();
            self.stats.track_yaw_sum += (inputs.ang_vel_world[2] - inputs.command[2]).abs();
            self.stats.track_n += 1;
        }
    }

    fn finish(&mut self, reward: f32, reason: EndReason) -> StepOutcome {
        let final_obs = if reason == EndReason::Diverged {
            [0.0; OBS_DIM]
        } else {
            self.observe()
        };
        let p = self.world.base_pose().translation;
        let distance_m = ((p.x - self.spawn_xy[0]).powi(2) + (p.y - self.spawn_xy[1]).powi(2)).sqrt();
        let n = self.stats.track_n as f32;
        let summary = EpisodeSummary {
            length: self.step_in_episode,
            reason,
            total_reward: self.stats.total,
            terms: self
                .active_terms
                .iter()
                .zip(&self.stats.terms)
                .map(|((t, _), v)| (t.name(), *v))
                .collect(),
            tracking_error_xy: if n > 0.0 { self.stats.track_xy_sum / n } else { f32::NAN },
            tracking_error_yaw: if n > 0.0 {
                self.stats.track_yaw_sum / n
            } else {
                f32::NAN
            },
            distance_m: if distance_m.is_finite() { distance_m } else { 0.0 },
            dynamics: self.dynamics,
        };
        self.update_curriculum(&summary);
        self.reset();
        StepOutcome {
            reward,
            terminated: reason.is_termination(),
            truncated: !reason.is_termination(),
            final_obs: Some(final_obs),
            episode: Some(summary),
        }
    }

    /// The `terrain` task's curriculum: promote after walking far enough, demote after a fall
    /// that covered less than half the commanded distance.
    fn update_curriculum(&mut self, summary: &EpisodeSummary) {
        if self.cfg.task.name != TaskName::Terrain {
            return;
        }
        let t = &self.cfg.task.terrain;
        let commanded = (self.command[0].powi(2) + self.command[1].powi(2)).sqrt()
            * summary.length as f32
            * self.cfg.control_dt_s();
        if summary.distance_m > t.promote_distance_m {
            self.terrain_level = (self.terrain_level + 1).min(t.n_levels - 1);
        } else if summary.reason.is_termination() && summary.distance_m < commanded / 2.0 {
            self.terrain_level = self.terrain_level.saturating_sub(1);
        }
    }

    fn observe(&mut self) -> [f32; OBS_DIM] {
        let pose = self.world.base_pose();
        let q = self.world.joint_positions();
        let parts = ObsParts {
            lin_vel: rotate_inv(&pose.rotation, self.world.base_linvel_world()),
            ang_vel: rotate_inv(&pose.rotation, self.world.base_angvel_world()),
            gravity: rotate_inv(&pose.rotation, Vector::new(0.0, 0.0, -1.0)),
            command: self.command,
            joint_pos_rel: std::array::from_fn(|j| q[j] - self.q_default[j]),
            joint_vel: self.world.joint_velocities(),
            last_action: self.last_action,
        };
        let mut out = [0.0; OBS_DIM];
        write_obs(&parts, &self.cfg.task.observation, &mut self.rng, &mut out);
        // A diverging state must not leak non-finite numbers into the policy.
        if out.iter().any(|x| !x.is_finite()) {
            out = [0.0; OBS_DIM];
        }
        out
    }
}

/// Per active term, its bound under the configuration's state limits.
fn term_bounds(active: &[(RewardTerm, f32)], cfg: &SimConfig, robot: &RobotDescription) -> Vec<f32> {
    let limits = StateLimits::of(cfg, robot);
    active.iter().map(|(t, _)| term_bound(*t, &limits, cfg)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The clamp that makes the reward's bound hold where no state limit covers a term's inputs:
    /// a foot sliding at 1e6 m/s (no limit bounds foot speeds) books the term's bound, not 1e12.
    #[test]
    fn a_term_beyond_its_bound_books_the_bound() {
        let mut cfg = SimConfig::default();
        cfg.rewards.weights = [(RewardTerm::ContactNoVel, -1.0)].into_iter().collect();
        let cfg = Arc::new(cfg);
        let robot = crate::robot::bundled_g1();
        let mut env = G1Env::new(Arc::clone(&cfg), Arc::clone(&robot), 1, 0);
        let inputs = RewardInputs {
            foot_contact: [true, false],
            foot_vel: [[1e6, 0.0, 0.0], [0.0; 3]],
            ..Default::default()
        };
        let bound = term_bound(RewardTerm::ContactNoVel, &StateLimits::of(&cfg, &robot), &cfg) * cfg.control_dt_s();
        let r = env.accumulate_rewards(&inputs);
        assert!((r + bound).abs() <= 1e-6 * bound, "{r} vs -{bound}");
    }
}

//! Physical facts the simulation must reproduce: standing, falling, PD stability with armature,
//! and each dynamics factor changing what the simulator does.

use std::sync::Arc;

use rapier3d::prelude::*;
use sim::dynamics::{DynamicsParams, DynamicsPins};
use sim::robot::RobotDescription;
use sim::terrain::Ground;
use sim::world::{G1World, PdGains};
use sim::{EndReason, G1Env, PushEvent, SimConfig, VecEnv};

const HOLD: &str = include_str!("../../presets/gains/hold.toml");
const TRAIN: &str = include_str!("../../presets/gains/train.toml");

/// A deterministic, noise-free config on top of an actuation preset.
fn config(preset: &str) -> SimConfig {
    let mut cfg: SimConfig = toml::from_str(preset).expect("preset parses");
    cfg.task.observation.noise = false;
    cfg.task.reset.stagger_first_episode = false;
    cfg.task.reset.joint_noise = 0.0;
    cfg.task.reset.random_yaw = false;
    cfg.task.commands.standing_fraction = 1.0;
    cfg
}

fn env_with(cfg: SimConfig, pins: DynamicsPins) -> G1Env {
    let robot = Arc::new(RobotDescription::g1().expect("robot parses"));
    let mut env = G1Env::new(Arc::new(cfg), robot, 7, 0);
    env.set_pins(pins);
    env.reset();
    env
}

fn run_zero(env: &mut G1Env, steps: usize) -> Option<EndReason> {
    for _ in 0..steps {
        if let Some(ep) = env.step(&[0.0; 12]).episode {
            return Some(ep.reason);
        }
    }
    None
}

/// Vertical ground force on each foot (left, right) and their y positions, averaged over `steps`.
fn foot_loads(env: &mut G1Env, steps: usize) -> ([f32; 2], [f32; 2]) {
    let dt = 0.005;
    let feet: Vec<usize> = ["left_foot", "right_foot"]
        .iter()
        .map(|n| {
            env.world()
                .parts()
                .iter()
                .position(|p| p.name == *n)
                .expect("feet exist")
        })
        .collect();
    let (mut f, mut y) = ([0.0; 2], [0.0; 2]);
    for _ in 0..steps {
        assert!(env.step(&[0.0; 12]).episode.is_none(), "robot must keep standing");
        let contacts = env.world().ground_normal_forces(dt);
        for side in 0..2 {
            f[side] += contacts
                .iter()
                .filter(|(p, _)| *p == feet[side])
                .map(|(_, v)| v.z)
                .sum::<f32>()
                / steps as f32;
            y[side] += env.world().body_pose(6 * (side + 1)).translation.y / steps as f32;
        }
    }
    (f, y)
}

#[test]
fn hold_preset_stands_for_the_full_20_s_and_the_time_limit_is_a_truncation() {
    let mut env = env_with(config(HOLD), DynamicsPins::default());
    assert_eq!(run_zero(&mut env, 999), None, "standing with zero action for 999 steps");
    assert!(env.world().base_pose().translation.z > 0.7);
    let last = env.step(&[0.0; 12]);
    assert!(
        last.truncated && !last.terminated,
        "the 1000th step is a time-out, not a termination"
    );
    assert_eq!(last.episode.map(|e| e.reason), Some(EndReason::TimeLimit));
}

#[test]
fn training_preset_with_zero_action_falls_and_ends_as_a_termination() {
    let mut env = env_with(config(TRAIN), DynamicsPins::default());
    let reason = run_zero(&mut env, 1000).expect("the robot falls");
    assert!(reason.is_termination(), "{reason:?}");
}

fn floating_world(robot: &RobotDescription, cfg: &SimConfig) -> G1World {
    let q0 = cfg.actuation.default_pose.joint_angles();
    let pose = Pose::from_translation(Vector::new(0.0, 0.0, 3.0));
    let mut w = G1World::build(
        robot,
        &cfg.physics,
        &DynamicsParams::nominal(),
        &Ground::Flat,
        pose,
        &q0,
    );
    // The whole robot is in free fall, so the legs swing as if lifted and unloaded.
    w.physics_world_mut().gravity = Vector::ZERO;
    w
}

/// Swings the left leg (hip pitch and ankle pitch sinusoids) and returns the largest joint speed.
fn swing_left_leg(w: &mut G1World, cfg: &SimConfig) -> f32 {
    let q0 = cfg.actuation.default_pose.joint_angles();
    let gains = PdGains::new(&cfg.actuation, &DynamicsParams::nominal());
    let mut max_speed: f32 = 0.0;
    for i in 0..400 {
        let t = i as f32 * 0.005;
        let mut target = q0;
        target[0] += 0.6 * (std::f32::consts::TAU * t).sin();
        target[4] += 0.3 * (std::f32::consts::TAU * 2.0 * t).sin();
        w.substep(&target, &gains);
        let speed = w.joint_velocities().iter().fold(0.0f32, |m, v| m.max(v.abs()));
        max_speed = if speed.is_finite() {
            max_speed.max(speed)
        } else {
            f32::INFINITY
        };
    }
    max_speed
}

#[test]
fn a_lifted_leg_swings_under_pd_without_diverging_thanks_to_armature() {
    let cfg = config(HOLD);
    let robot = RobotDescription::g1().expect("robot parses");
    let mut w = floating_world(&robot, &cfg);
    let speed = swing_left_leg(&mut w, &cfg);
    assert!(speed < 30.0, "joint speeds stay physical: {speed}");

    // The same swing without armature: the ankle's own inertia (~2e-3 kg m^2) is far too small
    // for an explicit PD with kd = 2.5 at 5 ms (kd dt / I > 2), and the joint blows up.
    let mut bare = robot.clone();
    for link in &mut bare.links {
        link.armature = 0.0;
    }
    let mut w = floating_world(&bare, &cfg);
    let speed = swing_left_leg(&mut w, &cfg);
    assert!(speed > 100.0, "without armature the explicit PD diverges: {speed}");
}

#[test]
fn effective_friction_and_restitution_are_the_sampled_values() {
    for (mu, e) in [(0.1, 0.0), (1.0, 0.5), (1.7, 0.8)] {
        let pins = DynamicsPins {
            friction: Some(mu),
            restitution: Some(e),
            ..Default::default()
        };
        let env = env_with(config(HOLD), pins);
        for part in 0..env.world().parts().len() {
            let (mu_eff, e_eff) = env.world().effective_ground_coefficients(part);
            assert!(
                (mu_eff - mu).abs() < 1e-6 && (e_eff - e).abs() < 1e-6,
                "{mu_eff} {e_eff}"
            );
        }
    }
}

fn feet_slide_after_push(mu: f32) -> f32 {
    let pins = DynamicsPins {
        friction: Some(mu),
        ..Default::default()
    };
    let mut env = env_with(config(HOLD), pins);
    env.set_eval_pushes(vec![PushEvent {
        step: 50,
        dv: [0.0, 1.0],
    }]);
    env.reset();
    run_zero(&mut env, 50);
    let before = env.world().body_pose(6).translation;
    run_zero(&mut env, 25);
    let after = env.world().body_pose(6).translation;
    ((after.x - before.x).powi(2) + (after.y - before.y).powi(2)).sqrt()
}

#[test]
fn the_same_sideways_push_slides_the_feet_farther_on_low_friction() {
    let slippery = feet_slide_after_push(0.1);
    let grippy = feet_slide_after_push(1.0);
    assert!(
        slippery > 0.05 && slippery > 3.0 * grippy,
        "mu 0.1: {slippery} m, mu 1.0: {grippy} m"
    );
}

#[test]
fn ground_reaction_force_while_standing_equals_total_weight() {
    for added in [0.0, 5.0] {
        let pins = DynamicsPins {
            added_mass: Some(added),
            ..Default::default()
        };
        let mut env = env_with(config(HOLD), pins);
        run_zero(&mut env, 100);
        let (f, _) = foot_loads(&mut env, 50);
        let weight = (33.341 + added) * 9.81;
        assert!(
            ((f[0] + f[1]) - weight).abs() / weight < 0.03,
            "added {added}: {} N vs {weight} N",
            f[0] + f[1]
        );
    }
}

#[test]
fn a_lateral_com_offset_moves_the_centre_of_pressure_towards_it() {
    let cop = |offset_y: f32| {
        let pins = DynamicsPins {
            com_offset: Some([0.0, offset_y, 0.0]),
            ..Default::default()
        };
        let mut env = env_with(config(HOLD), pins);
        run_zero(&mut env, 100);
        let (f, y) = foot_loads(&mut env, 50);
        (f[0] * y[0] + f[1] * y[1]) / (f[0] + f[1])
    };
    let shift = cop(0.06) - cop(0.0);
    // The base is 19 of the robot's 33 kg, so the whole-body CoM moves by about 0.034 m.
    assert!(shift > 0.015, "CoP shift {shift} m");
}

#[test]
fn motor_strength_half_halves_the_largest_torque() {
    let cfg = config(HOLD);
    let robot = RobotDescription::g1().expect("robot parses");
    let largest = |strength: f32| {
        let mut w = floating_world(&robot, &cfg);
        let dynamics = DynamicsParams {
            motor_strength: strength,
            ..DynamicsParams::nominal()
        };
        let gains = PdGains::new(&cfg.actuation, &dynamics);
        let mut target = cfg.actuation.default_pose.joint_angles();
        target[3] += 2.0; // far beyond what 400 N m/rad can reach within the 139 N m limit
        w.substep(&target, &gains);
        w.last_torques()[3].abs()
    };
    assert!((largest(1.0) - 139.0).abs() < 1e-3);
    assert!((largest(0.5) - 69.5).abs() < 1e-3);
}

#[test]
fn a_lower_kp_scale_increases_the_steady_state_error_under_gravity() {
    let knee_error = |kp_scale: f32| {
        let cfg = config(HOLD);
        let q0 = cfg.actuation.default_pose.joint_angles();
        let pins = DynamicsPins {
            kp_scale: Some(kp_scale),
            ..Default::default()
        };
        let mut env = env_with(cfg, pins);
        assert_eq!(run_zero(&mut env, 150), None, "kp x{kp_scale} still stands");
        (env.world().joint_positions()[3] - q0[3]).abs()
    };
    let (stiff, soft) = (knee_error(1.0), knee_error(0.8));
    assert!(
        soft > 1.15 * stiff && stiff > 1e-4,
        "kp x1.0: {stiff} rad, kp x0.8: {soft} rad"
    );
}

fn rebound_velocity(restitution: f32) -> f32 {
    let cfg = config(HOLD);
    let dynamics = DynamicsParams {
        restitution,
        ..DynamicsParams::nominal()
    };
    let mut world = PhysicsWorld::new();
    world.gravity = Vector::new(0.0, 0.0, -9.81);
    sim::world::configure_solver(&mut world.integration_parameters, &cfg.physics, &dynamics);
    sim::world::insert_ground(&mut world, &Ground::Flat, &dynamics);
    let ball = world
        .bodies
        .insert(RigidBodyBuilder::dynamic().translation(Vector::new(0.0, 0.0, 0.6)));
    let collider = sim::world::with_contact_material(ColliderBuilder::ball(0.05), &dynamics);
    world.colliders.insert_with_parent(collider, ball, &mut world.bodies);
    let mut max_up: f32 = 0.0;
    for _ in 0..200 {
        world.step();
        max_up = max_up.max(world.bodies[ball].linvel().z);
    }
    max_up
}

#[test]
fn rebound_velocity_at_first_impact_grows_with_restitution() {
    let v = [0.2, 0.5, 0.8].map(rebound_velocity);
    let impact = (2.0f32 * 9.81 * 0.55).sqrt();
    assert!(v[0] < v[1] && v[1] < v[2], "{v:?}");
    assert!(
        (v[2] / impact - 0.8).abs() < 0.15,
        "e = 0.8 rebounds at {} of the impact speed",
        v[2] / impact
    );
}

#[test]
fn softer_contacts_let_the_robot_sink_deeper() {
    let height = |hz: f32| {
        let pins = DynamicsPins {
            contact_stiffness_hz: Some(hz),
            ..Default::default()
        };
        let mut env = env_with(config(HOLD), pins);
        assert_eq!(run_zero(&mut env, 100), None, "{hz} Hz contacts still hold the robot");
        env.world().base_pose().translation.z
    };
    let (soft, stiff) = (height(30.0), height(120.0));
    assert!(stiff - soft > 0.001, "30 Hz: {soft} m, 120 Hz: {stiff} m");
}

/// Knee angle over `steps` control steps after a step of the knee action at step 0.
fn knee_response(delay: u32, action: f32, steps: usize) -> Vec<f32> {
    let pins = DynamicsPins {
        delay_steps: Some(delay),
        ..Default::default()
    };
    let mut env = env_with(config(HOLD), pins);
    let mut a = [0.0; 12];
    a[3] = action;
    (0..steps)
        .map(|_| {
            env.step(&a);
            env.world().joint_positions()[3]
        })
        .collect()
}

#[test]
fn an_action_delay_of_k_shifts_the_joint_response_by_exactly_k_control_steps() {
    for k in [0, 3, 7] {
        let base = knee_response(k, 0.0, 12);
        let step = knee_response(k, 1.0, 12);
        let first_change = base.iter().zip(&step).position(|(a, b)| a != b);
        assert_eq!(first_change, Some(k as usize), "delay {k}");
    }
}

#[test]
fn a_push_changes_the_base_velocity_by_the_commanded_delta() {
    let cfg = config(HOLD);
    let mut env = env_with(cfg.clone(), DynamicsPins::default());
    run_zero(&mut env, 50);
    let gains = PdGains::new(&cfg.actuation, &DynamicsParams::nominal());
    let targets = cfg.actuation.default_pose.joint_angles();
    let w = env.world_mut();
    let before = w.base_linvel_world();
    w.push(Vector::new(0.8, -0.6, 0.0));
    w.substep(&targets, &gains);
    let dv = w.base_linvel_world() - before;
    assert!((dv.x - 0.8).abs() < 0.08 && (dv.y + 0.6).abs() < 0.08, "{dv:?}");
}

#[test]
fn a_nan_in_the_physics_ends_the_episode_as_a_penalized_fall_and_is_counted() {
    let cfg = config(HOLD);
    // The isaaclab preset's termination penalty: -200 x the control dt.
    let penalty = -200.0 * cfg.control_dt_s();
    let mut env = env_with(cfg, DynamicsPins::default());
    run_zero(&mut env, 5);
    env.world_mut().push(Vector::new(f32::NAN, 0.0, 0.0));
    let out = env.step(&[0.0; 12]);
    assert!(out.terminated && !out.truncated);
    assert!(
        (out.reward - penalty).abs() < 1e-6,
        "reward {} vs penalty {penalty}",
        out.reward
    );
    let episode = out.episode.expect("the episode ended");
    assert_eq!(episode.reason, EndReason::Diverged);
    let booked = episode
        .terms
        .iter()
        .find(|(n, _)| n == "termination_penalty")
        .map(|t| t.1);
    assert!(booked.is_some_and(|v| (v - penalty).abs() < 1e-6), "{booked:?}");
    assert_eq!(env.n_diverged(), 1);
    assert!(
        env.obs().iter().all(|x| x.is_finite()),
        "the reset env observes finite values"
    );
    assert_eq!(run_zero(&mut env, 20), None, "the env keeps working after the reset");
}

/// Diverging is no way out of a fall: it earns the fall's termination penalty, which only a
/// fall step's own shaping terms (~0.1 % of the penalty) separate from a fall's reward, and less
/// than any step that carries on.
#[test]
fn diverging_earns_a_falls_penalty_and_less_than_carrying_on() {
    use rand::{Rng, SeedableRng};
    let cfg = config(TRAIN);
    let penalty = -200.0 * cfg.control_dt_s();
    let mut env = env_with(cfg, DynamicsPins::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut fall_rewards, mut worst_ongoing) = (Vec::new(), f32::INFINITY);
    while fall_rewards.len() < 20 {
        let action: [f32; 12] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        let out = env.step(&action);
        match &out.episode {
            Some(e) if e.reason.is_termination() => fall_rewards.push(out.reward),
            Some(_) => {}
            None => worst_ongoing = worst_ongoing.min(out.reward),
        }
    }
    run_zero(&mut env, 3);
    env.world_mut().push(Vector::new(f32::NAN, 0.0, 0.0));
    let diverged = env.step(&[0.0; 12]).reward;
    let best_fall = fall_rewards.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    assert!((diverged - penalty).abs() < 1e-6, "{diverged} vs {penalty}");
    assert!(
        diverged - best_fall < 0.01 * penalty.abs(),
        "a diverged step earns {diverged}, a fall at best {best_fall}"
    );
    assert!(
        diverged < worst_ongoing,
        "a diverged step ({diverged}) must earn less than any step that carries on ({worst_ongoing})"
    );
}

fn randomized_rollout(n_threads: usize) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut cfg: SimConfig = toml::from_str(include_str!("../../presets/tasks/randomized.toml")).expect("preset");
    cfg.task.observation.noise = true;
    let mut venv = VecEnv::new(cfg, 4, 11, 0, n_threads).expect("vec env");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut trace = Vec::new();
    for _ in 0..60 {
        let actions: Vec<f32> = (0..4 * 12).map(|_| rng.random_range(-1.0..1.0)).collect();
        let out = venv.step(&actions);
        trace.extend(out.obs);
        trace.extend(out.rewards);
    }
    trace
}

#[test]
fn same_seed_gives_bitwise_identical_trajectories_on_one_and_two_threads() {
    let one = randomized_rollout(1);
    let two = randomized_rollout(2);
    assert_eq!(one.len(), two.len());
    assert!(one.iter().zip(&two).all(|(a, b)| a.to_bits() == b.to_bits()));
}

/// The curriculum's scale reaches the physics: at scale 0 every episode runs the nominal
/// dynamics, at scale 1 they spread over the task's ranges.
#[test]
fn the_randomization_scale_decides_the_sampled_dynamics() {
    let mut cfg = config(TRAIN);
    cfg.task.randomization = toml::from_str::<SimConfig>(include_str!("../../presets/tasks/randomized.toml"))
        .expect("task parses")
        .task
        .randomization;
    cfg.task.randomization_curriculum.enabled = true;
    let mut env = env_with(cfg, DynamicsPins::default());
    assert_eq!(
        *env.dynamics(),
        DynamicsParams::nominal(),
        "the curriculum starts at nominal"
    );
    for _ in 0..5 {
        env.reset();
        assert_eq!(*env.dynamics(), DynamicsParams::nominal());
    }
    env.set_randomization_scale(1.0);
    let frictions: Vec<f32> = (0..20)
        .map(|_| {
            env.reset();
            env.dynamics().friction
        })
        .collect();
    let (lo, hi) = frictions
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &f| (a.min(f), b.max(f)));
    assert!(
        lo < 0.8 && hi > 1.4,
        "friction over the full range [0.3, 2.0]: {lo}..{hi}"
    );
}

/// A freshly reset env with random pushes of exactly 1 m/s every 0.1 s under a curriculum that
/// scales pushes, at `scale`.
fn env_pushed_every_tenth_of_a_second(scale: f32) -> G1Env {
    let mut cfg = config(HOLD);
    cfg.task.pushes.enabled = true;
    cfg.task.pushes.magnitude = [1.0, 1.0];
    cfg.task.pushes.interval_s = [0.1, 0.1];
    cfg.task.pushes.scheduled_steps = vec![];
    cfg.task.randomization_curriculum.enabled = true;
    cfg.task.randomization_curriculum.scale_pushes = true;
    let mut env = env_with(cfg, DynamicsPins::default());
    env.set_randomization_scale(scale);
    env.reset();
    env
}

/// Horizontal base speed at the end of the first control step that pushed, in
/// [`env_pushed_every_tenth_of_a_second`] at `scale`.
fn speed_after_first_push(scale: f32) -> Option<f32> {
    let mut env = env_pushed_every_tenth_of_a_second(scale);
    for _ in 0..30 {
        env.step(&[0.0; 12]);
        if env.steps_since_push().is_some() {
            let v = env.world().base_linvel_world();
            return Some((v.x * v.x + v.y * v.y).sqrt());
        }
    }
    None
}

/// A curriculum that scales pushes gives none at scale 0 and pushes in proportion above it.
#[test]
fn a_push_scaling_curriculum_gives_no_push_at_zero_and_half_pushes_at_half_scale() {
    assert_eq!(speed_after_first_push(0.0), None, "no push at scale 0");
    let half = speed_after_first_push(0.5).expect("a push at scale 0.5");
    let full = speed_after_first_push(1.0).expect("a push at scale 1");
    assert!(full > 0.5, "a 1 m/s push moves the base: {full}");
    assert!((half / full - 0.5).abs() < 0.1, "half {half} vs full {full}");
}

/// The env reports the speed change of its latest push as applied (the curriculum's scale
/// included), which the evaluation puts falls down to, and forgets it at a reset.
#[test]
fn the_latest_push_speed_is_the_one_applied_and_a_reset_clears_it() {
    let mut env = env_pushed_every_tenth_of_a_second(0.5);
    assert_eq!(env.last_push_speed(), None, "no push before the first");
    while env.steps_since_push().is_none() {
        env.step(&[0.0; 12]);
    }
    let speed = env.last_push_speed().expect("pushed");
    assert!((speed - 0.5).abs() < 1e-5, "a 1 m/s push at scale 0.5: {speed}");
    env.reset();
    assert_eq!(env.last_push_speed(), None, "a reset forgets the last episode's push");
}

/// The late push regime, once switched on, sets the magnitude of every following push and the
/// interval after the push already scheduled; without the switch the task's own regime holds.
#[test]
fn the_late_push_regime_sets_magnitudes_and_intervals_once_switched_on() {
    let mut cfg = config(HOLD);
    cfg.task.pushes.enabled = true;
    cfg.task.pushes.magnitude = [0.2, 0.2];
    cfg.task.pushes.interval_s = [0.1, 0.1];
    cfg.task.pushes.scheduled_steps = vec![];
    cfg.task.pushes.late = Some(sim::config::LatePushes {
        from_env_steps: 0,
        magnitude: [0.3, 0.3],
        interval_s: [0.3, 0.3],
    });
    // (control steps since the env started, push speed) of each push within `steps` steps,
    // switching the late regime on right after the first push when `switch` is set.
    let pushes = |switch: bool, steps: u32| {
        let mut env = env_with(cfg.clone(), DynamicsPins::default());
        env.reset();
        let mut out: Vec<(u32, f32)> = vec![];
        let mut since = None;
        for step in 0..steps {
            env.step(&[0.0; 12]);
            let now = env.steps_since_push();
            if now.is_some() && (since.is_none() || now < since) {
                out.push((step, env.last_push_speed().expect("pushed")));
                if switch && out.len() == 1 {
                    env.set_late_pushes(true);
                }
            }
            since = now;
        }
        out
    };
    let base = pushes(false, 40);
    assert!(base.len() >= 7, "a push every 5 steps: {base:?}");
    assert!(base.iter().all(|&(_, s)| (s - 0.2).abs() < 1e-5), "{base:?}");
    assert!(base.windows(2).all(|w| w[1].0 - w[0].0 == 5), "{base:?}");
    let late = pushes(true, 40);
    assert!(late.len() >= 3, "{late:?}");
    let first = late[0].0;
    let steps: Vec<u32> = late.iter().map(|&(s, _)| s - first).collect();
    assert_eq!(
        &steps[..3],
        &[0, 5, 20],
        "the scheduled push, then one every 15 steps: {late:?}"
    );
    assert!(
        (late[0].1 - 0.2).abs() < 1e-5,
        "the first push came before the switch: {late:?}"
    );
    assert!(late[1..].iter().all(|&(_, s)| (s - 0.3).abs() < 1e-5), "{late:?}");
}

/// An evaluation push to the robot's left reads as a push to its left in the yaw frame
/// (`last_push_dv` is (forward, left)), whatever way the robot faces in the world.
#[test]
fn a_push_to_the_robots_left_is_reported_in_its_own_frame() {
    let mut cfg = config(HOLD);
    cfg.task.reset.random_yaw = true;
    let mut env = env_with(cfg, DynamicsPins::default());
    let heading_now = |env: &G1Env| {
        let facing = env.world().base_pose().rotation * Vector::X;
        Vector::new(facing.x, facing.y, 0.0).normalize()
    };
    // Face away from both world axes, so that neither the world frame nor a rotation the wrong
    // way gives the robot's frame.
    env.reset();
    while heading_now(&env).x.abs() < 0.3 || heading_now(&env).y.abs() < 0.3 {
        env.reset();
    }
    let heading = heading_now(&env);
    let left = Vector::new(-heading.y, heading.x, 0.0) * 1.5;
    env.set_eval_pushes(vec![PushEvent {
        step: 0,
        dv: [left.x, left.y],
    }]);
    while env.steps_since_push().is_none() {
        env.step(&[0.0; 12]);
    }
    let [forward, leftward] = env.last_push_dv().expect("pushed");
    assert!(
        forward.abs() < 1e-3 && (leftward - 1.5).abs() < 1e-3,
        "{forward}, {leftward}"
    );
}

/// Everything a randomized rollout of flailing, falling, pushed robots produces lies within the
/// bounds its configuration implies (`sim::bounds`), which the learner checks chunks against:
/// the bounds never reject a real env's data.
#[test]
fn a_flailing_randomized_rollout_stays_within_its_configs_bounds() {
    use rand::{Rng, SeedableRng};
    let cfg: SimConfig = toml::from_str(include_str!("../../presets/tasks/randomized.toml")).expect("preset");
    let bounds = sim::bounds::Bounds::of(&cfg, &RobotDescription::g1().expect("robot"));
    let n = 8;
    let mut venv = VecEnv::new(cfg.clone(), n, 5, 0, 2).expect("vec env");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let (mut falls, mut largest) = (0, [0.0f32; sim::OBS_DIM]);
    let mut check = |obs: &[f32]| {
        for (i, x) in obs.iter().enumerate() {
            let d = i % sim::OBS_DIM;
            assert!(
                x.abs() <= bounds.observation[d],
                "obs {d}: {x} > {}",
                bounds.observation[d]
            );
            largest[d] = largest[d].max(x.abs());
        }
    };
    for step in 0..300 {
        // Actions beyond the clip too: the env clips them.
        let scale = if step % 50 < 5 { 300.0 } else { 3.0 };
        let actions: Vec<f32> = (0..n * 12).map(|_| rng.random_range(-scale..scale)).collect();
        let out = venv.step(&actions);
        check(&out.obs);
        for (_, final_obs) in &out.final_obs {
            check(final_obs);
        }
        for r in &out.rewards {
            assert!(r.abs() <= bounds.step_reward, "reward {r} > {}", bounds.step_reward);
        }
        falls += out.terminated.iter().filter(|t| **t).count();
    }
    assert!(falls >= n, "the robots fall ({falls} falls)");
    assert_eq!(
        largest[36], cfg.actuation.action_clip,
        "the previous action is the clipped one"
    );
}

/// A base spinning faster than any fall (a solver blow-up) ends the episode as diverged, with
/// the termination penalty, before it is observed.
#[test]
fn a_base_spinning_beyond_the_limit_is_a_diverged_episode() {
    let cfg = config(HOLD);
    let penalty = -200.0 * cfg.control_dt_s();
    let mut env = env_with(cfg, DynamicsPins::default());
    run_zero(&mut env, 5);
    env.world_mut()
        .spin(Vector::new(0.0, 0.0, 1.2 * sim::bounds::MAX_BASE_ANG_SPEED));
    let out = env.step(&[0.0; 12]);
    assert_eq!(out.episode.map(|e| e.reason), Some(EndReason::Diverged));
    assert!((out.reward - penalty).abs() < 1e-6, "{}", out.reward);
    assert_eq!(env.n_diverged(), 1);
    assert!(
        env.obs()[3..6].iter().all(|w| w.abs() < 1.0),
        "the reset env does not spin"
    );
}

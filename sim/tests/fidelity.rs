//! Physics fidelity: conservation laws and kinematic consistency of the simulated G1, and the
//! discrete stability of its PD gains.
//!
//! Each test names a fact of rigid-body mechanics that the simulator must reproduce: a free
//! robot keeps its momentum and its centre of mass, reported velocities are the derivatives of
//! the reported poses, an undamped passive system keeps its energy.

use rapier3d::prelude::*;
use sim::SimConfig;
use sim::dynamics::DynamicsParams;
use sim::robot::{N_JOINTS, RobotDescription};
use sim::terrain::Ground;
use sim::world::{G1World, PdGains};

const HOLD: &str = include_str!("../../presets/gains/hold.toml");
const TRAIN: &str = include_str!("../../presets/gains/train.toml");
const TASKS: [&str; 4] = [
    include_str!("../../presets/tasks/flat.toml"),
    include_str!("../../presets/tasks/push.toml"),
    include_str!("../../presets/tasks/randomized.toml"),
    include_str!("../../presets/tasks/terrain.toml"),
];

fn config(preset: &str, dt_s: f32) -> SimConfig {
    let mut cfg: SimConfig = toml::from_str(preset).expect("preset parses");
    cfg.physics.dt_s = dt_s;
    cfg
}

/// The G1 at its default pose, 3 m up, optionally without gravity.
fn world_in_the_air(cfg: &SimConfig, gravity: bool) -> G1World {
    let robot = RobotDescription::g1().expect("robot parses");
    let q0 = cfg.actuation.default_pose.joint_angles();
    let pose = Pose::from_translation(Vector::new(0.0, 0.0, 3.0));
    let mut w = G1World::build(
        &robot,
        &cfg.physics,
        &DynamicsParams::nominal(),
        &Ground::Flat,
        pose,
        &q0,
    );
    if !gravity {
        w.physics_world_mut().gravity = Vector::ZERO;
    }
    w
}

fn passive() -> PdGains {
    PdGains {
        kp: [0.0; N_JOINTS],
        kd: [0.0; N_JOINTS],
        strength: 1.0,
    }
}

/// The minimal case behind the base's frame placement (see `G1World::build`): a free multibody
/// root whose centre of mass is 0.5 m off its frame origin, spun at 1 rad/s without gravity.
/// Its centre of mass must stay put; in rapier 0.36 it moves (the root integrates its
/// centre-of-mass velocity as its origin's and rotates about the origin). This test records
/// the defect upstream: when it fails, rapier has fixed it and the workaround can go.
#[test]
fn rapier_free_multibody_root_off_its_centre_of_mass_drifts_when_spun() {
    let mut world = PhysicsWorld::new();
    world.gravity = Vector::ZERO;
    let mprops = MassProperties::new(Vector::new(0.5, 0.0, 0.0), 1.0, Vector::splat(0.1));
    let root = world.bodies.insert(
        RigidBodyBuilder::dynamic()
            .can_sleep(false)
            .additional_mass_properties(mprops),
    );
    let child = world.bodies.insert(
        RigidBodyBuilder::dynamic()
            .can_sleep(false)
            .additional_mass_properties(MassProperties::new(Vector::ZERO, 1e-3, Vector::splat(1e-4))),
    );
    let joint = RevoluteJointBuilder::new(Vector::Z).local_anchor1(Vector::new(-0.2, 0.0, 0.0));
    world.multibody_joints.insert(root, child, joint, true);
    let mb_idx = world.multibody_joints.rigid_body_link(root).expect("root").multibody;
    world
        .multibody_joints
        .get_multibody_mut(mb_idx)
        .expect("the multibody exists")
        .generalized_velocity_mut()[5] = 1.0;
    world.step();
    let com0 = world.bodies[root].center_of_mass();
    for _ in 0..100 {
        world.step();
    }
    let drift = (world.bodies[root].center_of_mass() - com0).length();
    assert!(
        drift > 0.1,
        "the spun root's centre of mass moved {drift:.4} m in 0.5 s: rapier now integrates the root \
         about its centre of mass, and the base-frame workaround in `G1World::build` can be removed"
    );
}

/// Free flight without gravity for `seconds`, the PD driving the legs to `targets(t)` (internal
/// torques only). Returns the largest deviation of the centre of mass from its straight-line
/// motion at the initial momentum, and the largest change of the linear momentum.
fn free_flight(
    w: &mut G1World,
    gains: &PdGains,
    dt_s: f32,
    seconds: f32,
    targets: impl Fn(f32) -> [f32; N_JOINTS],
) -> (f32, f32) {
    let com0 = w.center_of_mass();
    let p0 = w.linear_momentum();
    let v0 = p0 / w.total_mass();
    let (mut drift, mut dp): (f32, f32) = (0.0, 0.0);
    let n = (seconds / dt_s).round() as usize;
    for i in 0..n {
        assert!(w.substep(&targets(i as f32 * dt_s), gains));
        let t = (i + 1) as f32 * dt_s;
        drift = drift.max((w.center_of_mass() - com0 - v0 * t).length());
        dp = dp.max((w.linear_momentum() - p0).length());
    }
    (drift, dp)
}

/// Spins the whole robot about each axis at 1 rad/s, motors off, for 0.5 s.
fn spin(dt_s: f32) -> (f32, f32) {
    let cfg = config(TRAIN, dt_s);
    let q0 = cfg.actuation.default_pose.joint_angles();
    let (mut drift, mut dp): (f32, f32) = (0.0, 0.0);
    for axis in 0..3 {
        let mut w = world_in_the_air(&cfg, false);
        w.generalized_velocity_mut()[3 + axis] = 1.0;
        let (d, p) = free_flight(&mut w, &passive(), dt_s, 0.5, |_| q0);
        drift = drift.max(d);
        dp = dp.max(p);
    }
    (drift, dp)
}

#[test]
fn a_spinning_robot_in_free_flight_keeps_its_momentum_and_centre_of_mass() {
    let (drift, dp) = spin(0.005);
    eprintln!("spin: centre-of-mass deviation {drift:.2e} m, momentum change {dp:.2e} kg m/s");
    // Before the base was placed at its centre of mass: ~0.1 m at 1 rad/s.
    assert!(drift < 2e-3, "centre of mass left its straight line by {drift:.5} m");
    assert!(dp < 0.05, "linear momentum changed by {dp:.4} kg m/s");
}

/// Swings both legs with the PD in free flight without gravity for 2 s.
fn swing_in_flight(dt_s: f32) -> (f32, f32) {
    let cfg = config(TRAIN, dt_s);
    let mut w = world_in_the_air(&cfg, false);
    let gains = PdGains::new(&cfg.actuation, &DynamicsParams::nominal());
    let q0 = cfg.actuation.default_pose.joint_angles();
    free_flight(&mut w, &gains, dt_s, 2.0, |t| {
        let mut target = q0;
        let phase = (std::f32::consts::TAU * 1.5 * t).sin();
        // Pitch the legs in antiphase and bend the knees, clear of the joint limits and of each
        // other, so that only the PD's internal torques act. (A joint-limit impulse in rapier's
        // multibody does not conserve the momentum exactly: a larger swing that drives a hip roll
        // into its limit changes the momentum by ~0.7 kg m/s at any dt.)
        target[0] += 0.3 * phase;
        target[6] -= 0.3 * phase;
        target[3] += 0.2 * (1.0 + phase);
        target[9] += 0.2 * (1.0 - phase);
        target
    })
}

#[test]
fn swinging_legs_in_free_flight_keep_momentum_and_centre_of_mass_and_the_error_shrinks_with_dt() {
    let (drift_5, dp_5) = swing_in_flight(0.005);
    let (drift_2, dp_2) = swing_in_flight(0.0025);
    let (drift_1, dp_1) = swing_in_flight(0.00125);
    eprintln!(
        "centre-of-mass deviation / momentum change: dt 5 ms {drift_5:.2e} m / {dp_5:.2e}; \
         2.5 ms {drift_2:.2e} / {dp_2:.2e}; 1.25 ms {drift_1:.2e} / {dp_1:.2e}"
    );
    // Before the base was placed at its centre of mass: 5.6 cm at either dt.
    assert!(drift_5 < 0.02, "centre of mass moved {drift_5:.5} m at dt 5 ms");
    assert!(drift_1 < 0.005, "centre of mass moved {drift_1:.5} m at dt 1.25 ms");
    assert!(
        drift_2 < drift_5,
        "the drift does not shrink with dt: {drift_5:.2e}, {drift_2:.2e} m"
    );
    assert!(
        dp_2 < 0.5 * dp_5 && dp_1 < 0.5 * dp_2,
        "the momentum error does not shrink with dt: {dp_5:.2e}, {dp_2:.2e}, {dp_1:.2e} kg m/s"
    );
}

#[test]
fn free_fall_velocity_is_read_after_the_step_it_belongs_to() {
    let cfg = config(TRAIN, 0.005);
    let mut w = world_in_the_air(&cfg, true);
    let q0 = cfg.actuation.default_pose.joint_angles();
    let gains = PdGains::new(&cfg.actuation, &DynamicsParams::nominal());
    for _ in 0..100 {
        assert!(w.substep(&q0, &gains));
    }
    // Semi-implicit Euler gives v = -g t exactly after n steps of dt; one step late would read
    // -4.856 m/s.
    let vz = w.base_linvel_world().z;
    assert!((vz + 9.81 * 0.5).abs() < 2e-3, "vz after 0.5 s of free fall: {vz}");
}

/// The robot falling through the air, its base pitching and rolling while the legs swing:
/// the reported base velocities must be the derivatives of the reported pelvis pose.
///
/// (In contact, rapier moves the bodies with the contact's position-correction velocity, which
/// its stabilization pass then removes from the stored velocity, so the finite difference there
/// differs by the correction; in flight nothing but the dynamics moves the bodies.)
#[test]
fn observed_base_velocity_equals_the_finite_difference_of_the_pelvis_pose() {
    let cfg = config(TRAIN, 0.005);
    let mut w = world_in_the_air(&cfg, true);
    w.generalized_velocity_mut()[4] = 1.0; // 1 rad/s of pitch
    w.generalized_velocity_mut()[3] = 0.5; // and some roll
    let gains = PdGains::new(&cfg.actuation, &DynamicsParams::nominal());
    let q0 = cfg.actuation.default_pose.joint_angles();
    let dt = cfg.physics.dt_s;
    let (mut worst_lin, mut worst_ang, mut peak_w): (f32, f32, f32) = (0.0, 0.0, 0.0);
    for i in 0..100 {
        let phase = (std::f32::consts::TAU * 2.0 * i as f32 * dt).sin();
        let mut target = q0;
        target[0] += 0.4 * phase;
        target[9] += 0.3 * (1.0 + phase);
        let before = w.base_pose();
        assert!(w.substep(&target, &gains));
        let after = w.base_pose();
        let fd_lin = (after.translation - before.translation) / dt;
        let (axis, angle) = (after.rotation * before.rotation.inverse()).to_axis_angle();
        let fd_ang = axis * angle / dt;
        worst_lin = worst_lin.max((w.base_linvel_world() - fd_lin).length());
        worst_ang = worst_ang.max((w.base_angvel_world() - fd_ang).length());
        peak_w = peak_w.max(w.base_angvel_world().length());
    }
    eprintln!("worst |v - dp/dt| {worst_lin:.2e} m/s, |w - dR/dt| {worst_ang:.2e} rad/s, peak |w| {peak_w:.2}");
    assert!(
        peak_w > 0.8,
        "the base must rotate for the check to mean anything: {peak_w}"
    );
    // Before: 0.14 m/s at 1 rad/s of pitch (the base rotated about its frame origin, not its
    // centre of mass), and the velocity of the previous substep (one step of gravity, 0.05 m/s).
    // What is left is the chord of the pelvis origin's arc within one step, O(|w|^2 r dt).
    // Here |w| peaks at 3.7 rad/s and r = 0.14 m: ~5e-3 m/s.
    assert!(worst_lin < 1e-2, "base velocity vs finite difference: {worst_lin} m/s");
    assert!(
        worst_ang < 5e-3,
        "base angular velocity vs finite difference: {worst_ang} rad/s"
    );
}

/// The robot coasting in free flight without gravity, motors off, its base turning and its
/// joints moving slowly (clear of their limits and of each other). Returns the relative spread
/// of its kinetic energy over 5 s.
fn coasting_energy_spread(dt_s: f32) -> f32 {
    let cfg = config(TRAIN, dt_s);
    let q0 = cfg.actuation.default_pose.joint_angles();
    let mut w = world_in_the_air(&cfg, false);
    {
        let mut v = w.generalized_velocity_mut();
        v[5] = 0.3; // base yaw rate
        v[3] = 0.1; // base roll rate
    }
    let joint_speeds = [(0, 0.08), (3, 0.06), (6, -0.08), (9, 0.06), (4, 0.03)];
    for (j, speed) in joint_speeds {
        let d = w.dof_index(j);
        w.generalized_velocity_mut()[d] = speed;
    }
    let e0 = w.kinetic_energy();
    let (mut lo, mut hi) = (e0, e0);
    for _ in 0..(5.0 / dt_s).round() as usize {
        assert!(w.substep(&q0, &passive()));
        let e = w.kinetic_energy();
        lo = lo.min(e);
        hi = hi.max(e);
    }
    (hi - lo) / e0
}

#[test]
fn an_undamped_robot_coasting_in_free_flight_keeps_its_kinetic_energy_within_one_percent_over_5_s() {
    let spread = coasting_energy_spread(0.005);
    eprintln!("kinetic energy spread over 5 s: {:.3} %", 100.0 * spread);
    // With rapier's default damping (0.1 N m s/rad on every angular degree of freedom, the
    // base's included) a swinging leg lost 42 % of its energy in 5 s.
    assert!(spread < 0.01, "kinetic energy spread {:.2} %", 100.0 * spread);
}

#[test]
fn body_masses_are_set_when_the_world_is_built() {
    let cfg = config(TRAIN, 0.005);
    let w = world_in_the_air(&cfg, true);
    let robot = RobotDescription::g1().expect("robot parses");
    assert!(
        (w.total_mass() - robot.total_mass()).abs() < 1e-3,
        "{} vs {}",
        w.total_mass(),
        robot.total_mass()
    );
}

/// The discrete stability figure of an explicit PD integrated by semi-implicit Euler on a joint
/// of effective inertia `inertia`: the iteration is stable iff kp dt²/I + 2 kd dt/I < 4 (and
/// kd dt/I < 2, implied).
fn stability_figure(kp: f32, kd: f32, inertia: f32, dt: f32) -> f32 {
    (kp * dt * dt + 2.0 * kd * dt) / inertia
}

/// The largest gain scales any task preset samples.
fn largest_gain_scales() -> (f32, f32) {
    TASKS.iter().fold((1.0f32, 1.0f32), |(kp, kd), text| {
        let cfg: SimConfig = toml::from_str(text).expect("task parses");
        let r = &cfg.task.randomization;
        (kp.max(r.kp_scale[1]), kd.max(r.kd_scale[1]))
    })
}

/// Every joint's PD is stable by the discrete criterion at the smallest inertia it can see:
/// the robot in the air (every other degree of freedom free; a contact or a pinned pelvis only
/// adds inertia), and with the pelvis pinned as a check, at the largest gain scales any task
/// samples.
#[test]
fn both_actuation_presets_are_discretely_stable_on_every_joint_in_the_air_and_pinned() {
    let (kp_scale, kd_scale) = largest_gain_scales();
    for (name, preset) in [("hold", HOLD), ("train", TRAIN)] {
        let scales = (kp_scale, kd_scale);
        let cfg = config(preset, 0.005);
        let gains = PdGains::new(&cfg.actuation, &DynamicsParams::nominal());
        let mut w = world_in_the_air(&cfg, true);
        let floating = w.effective_joint_inertias();
        w.fix_base();
        let pinned = w.effective_joint_inertias();
        for j in 0..N_JOINTS {
            assert!(
                pinned[j] >= floating[j] * 0.999,
                "pinning cannot lower inertia: joint {j}"
            );
            let figure = stability_figure(gains.kp[j] * scales.0, gains.kd[j] * scales.1, floating[j], 0.005);
            eprintln!("{name} joint {j}: I = {:.4} kg m^2, figure {figure:.2}", floating[j]);
            assert!(
                figure < 3.8,
                "{name} preset, joint {j}: kp dt²/I + 2 kd dt/I = {figure:.2} at the largest gain \
                 scales (I = {:.4} kg m²; stable below 4, kept below 3.8 for margin)",
                floating[j]
            );
        }
    }
}

/// The hold preset with a foot off the ground: a 1 mrad nudge of the ankle roll dies out
/// instead of growing to the torque limit.
#[test]
fn a_nudged_ankle_roll_in_the_air_settles_under_the_hold_gains() {
    let cfg = config(HOLD, 0.005);
    let mut w = world_in_the_air(&cfg, true);
    w.fix_base();
    let gains = PdGains::new(&cfg.actuation, &DynamicsParams::nominal());
    let q0 = cfg.actuation.default_pose.joint_angles();
    let mut target = q0;
    target[5] += 1e-3;
    let mut peak_torque: f32 = 0.0;
    for _ in 0..400 {
        assert!(w.substep(&target, &gains));
        peak_torque = peak_torque.max(w.last_torques()[5].abs());
    }
    let err = (w.joint_positions()[5] - target[5]).abs();
    let speed = w.joint_velocities()[5].abs();
    eprintln!("peak ankle-roll torque {peak_torque:.3} N m, final error {err:.2e} rad, speed {speed:.2e}");
    assert!(peak_torque < 5.0, "the nudge drove the ankle to {peak_torque} N m");
    assert!(speed < 1e-2, "the ankle still moves at {speed} rad/s after 2 s");
}

/// The joint-space mass matrix rapier factorizes for the solver is the one of rigid-body
/// mechanics, M = Σ_links Jᵀ diag(m, m, m, I_world) J + diag(armature), at a bent, moving
/// configuration: checked through diag(M⁻¹) (rapier's `dof_inverse_inertia`, which assembles M
/// and solves with its factorization) against a dense f64 reference built from each link's body
/// Jacobian and mass properties. The vendored rapier assembles M on each link's ancestor DoFs
/// only (`vendor/patches/rapier3d`); leaving even the base's first DoF out of every link's list
/// moves diag(M⁻¹) of that DoF by 16 %. (This covers the plain mass matrix; the Coriolis and
/// gyroscopic parts the solver adds for the acceleration solve are not reachable from rapier's
/// public API.)
#[test]
fn the_factorized_mass_matrix_is_the_sum_over_links_of_jt_m_j() {
    let cfg = config(TRAIN, 0.005);
    let gains = PdGains::new(&cfg.actuation, &DynamicsParams::nominal());
    let mut w = world_in_the_air(&cfg, true);
    let q0 = cfg.actuation.default_pose.joint_angles();
    // Every joint bent and moving, so that no Jacobian entry is zero by symmetry.
    for k in 0..100 {
        let t = k as f32 * 0.005;
        let targets = std::array::from_fn(|j| q0[j] + 0.4 * (6.0 * t + j as f32).sin());
        w.substep(&targets, &gains);
    }
    let physics = w.physics_world_mut();
    let bodies = &physics.bodies;
    let index = bodies
        .iter()
        .find_map(|(h, _)| physics.multibody_joints.rigid_body_link(h))
        .expect("the robot is a multibody")
        .multibody;
    let mb = physics
        .multibody_joints
        .get_multibody_mut(index)
        .expect("the robot's multibody exists");
    let inv_diag = mb.dof_inverse_inertia(bodies);
    let n = mb.ndofs();
    assert_eq!(n, 6 + N_JOINTS, "a free base and the 12 leg joints");

    let mut m = rapier3d::na::DMatrix::<f64>::zeros(n, n);
    for (i, link) in mb.links().enumerate() {
        let props = bodies[link.rigid_body_handle()].mass_properties();
        let mass = props.effective_mass();
        let inertia = props.effective_angular_inertia();
        let mut spatial = rapier3d::na::Matrix6::<f64>::zeros();
        for (a, v) in [mass.x, mass.y, mass.z].into_iter().enumerate() {
            spatial[(a, a)] = v as f64;
        }
        let rows = [
            [inertia.m11, inertia.m12, inertia.m13],
            [inertia.m12, inertia.m22, inertia.m23],
            [inertia.m13, inertia.m23, inertia.m33],
        ];
        for (a, row) in rows.iter().enumerate() {
            for (b, v) in row.iter().enumerate() {
                spatial[(3 + a, 3 + b)] = *v as f64;
            }
        }
        let j = mb.body_jacobian(i).map(|v| v as f64);
        m += j.transpose() * spatial * &j;
    }
    for (d, a) in mb.armature().iter().enumerate() {
        m[(d, d)] += *a as f64;
    }
    let reference = m.try_inverse().expect("the mass matrix is invertible");
    for d in 0..n {
        let (ours, expected) = (inv_diag[d] as f64, reference[(d, d)]);
        assert!(
            (ours - expected).abs() <= 1e-3 * expected.abs(),
            "DoF {d}: diag(M^-1) = {ours:.6e}, the dense reference {expected:.6e}"
        );
    }
}

//! One G1 in its own rapier world: building it (with the sampled dynamics applied to the
//! physics), explicit PD actuation every substep, pushes, and reading the state back.
//!
//! The robot is a reduced-coordinate multibody: a free-floating base (pelvis with the welded upper
//! body) and two 6-joint leg chains. PD torques are explicit and clamped at the effort limit; the
//! motors' reflected rotor inertia is joint armature, which is what keeps the explicit PD of the
//! light ankle links stable at dt = 5 ms.

use rapier3d::prelude::*;

use crate::config::{ActuationConfig, PhysicsConfig};
use crate::dynamics::DynamicsParams;
use crate::robot::{ColliderShape, N_JOINTS, RobotDescription};
use crate::terrain::Ground;

/// Gravity in m/s^2 along -z.
pub const GRAVITY: f32 = 9.81;

/// Passive viscous damping on every degree of freedom of the multibody (the twelve joints and
/// the base's six), N m s/rad. Zero, as in the reference model: mjlab's `g1.xml` (from which the
/// description is derived) sets no joint damping, and MuJoCo's free joint has none; the only
/// joint damping is the PD's `kd`, which the actuation presets set and the episode scales.
pub const JOINT_DAMPING: f32 = 0.0;

/// Which part of the robot a collider belongs to (index into the robot's part list).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Part {
    /// Part name, e.g. `left_foot` or `torso`.
    pub name: String,
    /// The collider.
    pub collider: ColliderHandle,
    /// Body index: 0 is the base, `1 + j` the link of joint `j`.
    pub body_idx: usize,
}

const GROUND_GROUP: Group = Group::GROUP_1;
const BASE_GROUP: Group = Group::GROUP_2;
const LEFT_GROUP: Group = Group::GROUP_3;
const RIGHT_GROUP: Group = Group::GROUP_4;

/// The state of one simulated robot (serializable whole, rapier's sets included, for exact
/// resume).
#[derive(serde::Serialize, serde::Deserialize)]
pub struct G1World {
    world: PhysicsWorld,
    base: RigidBodyHandle,
    links: [RigidBodyHandle; N_JOINTS],
    multibody: MultibodyIndex,
    /// Degree-of-freedom index of each joint in the multibody's generalized coordinates.
    dof_idx: [usize; N_JOINTS],
    /// Link index of each joint's child in the multibody.
    link_ids: [usize; N_JOINTS],
    /// Joint axis in the child link frame.
    local_axes: [Vector; N_JOINTS],
    effort_limits: [f32; N_JOINTS],
    ground_collider: ColliderHandle,
    parts: Vec<Part>,
    /// Torques applied in the last substep (after clamping and strength), N m.
    last_torques: [f32; N_JOINTS],
    /// Where the base body's frame origin sits in the pelvis frame: the base's centre of mass
    /// (with the episode's offset). See [`G1World::build`] for why the body is placed there.
    base_com_in_pelvis: Vector,
}

/// Joint-level gains after the per-episode scales.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct PdGains {
    /// Proportional gain per joint.
    pub kp: [f32; N_JOINTS],
    /// Derivative gain per joint.
    pub kd: [f32; N_JOINTS],
    /// Motor strength (scales the realized torque and its limit).
    pub strength: f32,
}

impl PdGains {
    /// Gains of `actuation` scaled by the episode's dynamics.
    pub fn new(actuation: &ActuationConfig, dynamics: &DynamicsParams) -> Self {
        let kp = std::array::from_fn(|j| actuation.kp.for_joint(j) * dynamics.kp_scale);
        let kd = std::array::from_fn(|j| actuation.kd.for_joint(j) * dynamics.kd_scale);
        Self {
            kp,
            kd,
            strength: dynamics.motor_strength,
        }
    }
}

fn vec3(v: [f32; 3]) -> Vector {
    Vector::new(v[0], v[1], v[2])
}

fn quat(q: [f32; 4]) -> Rotation {
    Rotation::from_xyzw(q[1], q[2], q[3], q[0]).normalize()
}

impl G1World {
    /// Builds the robot standing at `base_pose` with joint angles `q`, in a world whose contact
    /// and inertial properties are those of `dynamics`.
    pub fn build(
        robot: &RobotDescription,
        physics: &PhysicsConfig,
        dynamics: &DynamicsParams,
        ground: &Ground,
        base_pose: Pose,
        q: &[f32; N_JOINTS],
    ) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, -GRAVITY);
        configure_solver(&mut world.integration_parameters, physics, dynamics);

        let ground_collider = insert_ground(&mut world, ground, dynamics);
        let mut parts = Vec::new();

        // rapier 0.36's free multibody root integrates its generalized velocity as the velocity
        // of the body's frame origin and rotates about that origin, while its dynamics treat the
        // same velocity as the centre of mass's. With the pelvis frame (CoM 0.14 m above its
        // origin) every base rotation would add a fake translation of ω × 0.14 m. The base body
        // therefore has its frame origin at its centre of mass; colliders and hip joints are
        // placed relative to it, and `base_pose` maps back to the pelvis frame.
        let base_com_in_pelvis = vec3(robot.base.com) + vec3(dynamics.com_offset);
        let from_pelvis = -base_com_in_pelvis;
        let base = world.bodies.insert(
            RigidBodyBuilder::dynamic()
                .pose(base_pose * Pose::from_translation(base_com_in_pelvis))
                .can_sleep(false)
                .additional_mass_properties(base_mass_properties(robot, dynamics)),
        );
        for shape in &robot.base.colliders {
            let collider = world.colliders.insert_with_parent(
                robot_collider(shape, from_pelvis, dynamics, BASE_GROUP, GROUND_GROUP),
                base,
                &mut world.bodies,
            );
            parts.push(Part {
                name: shape.name().to_string(),
                collider,
                body_idx: 0,
            });
        }

        let mut links = [base; N_JOINTS];
        let mut local_axes = [Vector::X; N_JOINTS];
        let mut effort_limits = [0.0; N_JOINTS];
        for (j, link) in robot.links.iter().enumerate() {
            let left = j < 6;
            let (own, other, side) = if left {
                (LEFT_GROUP, RIGHT_GROUP, "left")
            } else {
                (RIGHT_GROUP, LEFT_GROUP, "right")
            };
            let parent = if j.is_multiple_of(6) { base } else { links[j - 1] };
            let mprops = MassProperties::with_principal_inertia_frame(
                vec3(link.com),
                link.mass,
                vec3(link.principal_inertia),
                quat(link.inertia_quat),
            );
            let body = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(base_pose)
                    .can_sleep(false)
                    .additional_mass_properties(mprops),
            );
            for shape in &link.colliders {
                let collider = world.colliders.insert_with_parent(
                    robot_collider(shape, Vector::ZERO, dynamics, own, GROUND_GROUP | other),
                    body,
                    &mut world.bodies,
                );
                parts.push(Part {
                    name: format!("{side}_{}", shape.name()),
                    collider,
                    body_idx: 1 + j,
                });
            }
            local_axes[j] = vec3(link.axis);
            effort_limits[j] = link.effort_limit;
            // The hips hang from the pelvis frame, whose origin is `from_pelvis` off the base's.
            let parent_offset = if parent == base { from_pelvis } else { Vector::ZERO };
            world
                .multibody_joints
                .insert(parent, body, revolute_joint(link, parent_offset), true);
            links[j] = body;
        }
        // Mass properties otherwise reach the bodies only inside the first step (masses read 0
        // before it).
        for h in std::iter::once(base).chain(links) {
            world.bodies[h].recompute_mass_properties_from_colliders(&world.colliders);
        }

        let multibody = world
            .multibody_joints
            .rigid_body_link(base)
            .expect("the base was just inserted as the multibody root")
            .multibody;
        let mut g1 = Self {
            world,
            base,
            links,
            multibody,
            dof_idx: [0; N_JOINTS],
            link_ids: [0; N_JOINTS],
            local_axes,
            effort_limits,
            ground_collider,
            parts,
            last_torques: [0.0; N_JOINTS],
            base_com_in_pelvis,
        };
        g1.init_multibody(robot, q);
        g1
    }

    /// Sets armature, self-contacts and the initial joint angles, then places the links.
    fn init_multibody(&mut self, robot: &RobotDescription, q: &[f32; N_JOINTS]) {
        for j in 0..N_JOINTS {
            self.link_ids[j] = self
                .world
                .multibody_joints
                .rigid_body_link(self.links[j])
                .expect("every leg link is in the multibody")
                .id;
        }
        self.refresh_dof_indices();
        let mb = self
            .world
            .multibody_joints
            .get_multibody_mut(self.multibody)
            .expect("the robot's multibody exists");
        mb.set_self_contacts_enabled(true);
        let mut disp = vec![0.0; mb.ndofs()];
        // rapier gives every angular degree of freedom (the base's rotation included) a damping
        // of 0.1 N m s/rad by default; the reference model has none (see `JOINT_DAMPING`).
        mb.damping_mut().fill(JOINT_DAMPING);
        for j in 0..N_JOINTS {
            mb.armature_mut()[self.dof_idx[j]] = robot.links[j].armature;
            disp[self.dof_idx[j]] = q[j];
        }
        mb.apply_displacements(&disp);
        mb.forward_kinematics(&self.world.bodies, true);
        mb.update_rigid_bodies(&mut self.world.bodies, true);
    }

    /// Reads each joint's index in the generalized coordinates (they move when the root changes
    /// between free and fixed).
    fn refresh_dof_indices(&mut self) {
        let mb = &self.world.multibody_joints[self.multibody];
        for (j, id) in self.link_ids.iter().enumerate() {
            self.dof_idx[j] = mb.link(*id).expect("link ids come from the set").assembly_id();
        }
    }

    fn multibody(&self) -> &Multibody {
        &self.world.multibody_joints[self.multibody]
    }

    /// Joint angles in policy order, radians.
    pub fn joint_positions(&self) -> [f32; N_JOINTS] {
        let mb = self.multibody();
        std::array::from_fn(|j| {
            mb.link(self.link_ids[j])
                .map(|l| l.joint().coords()[3])
                .unwrap_or(f32::NAN)
        })
    }

    /// Index of joint `j` (policy order) in the multibody's generalized coordinates.
    pub fn dof_index(&self, j: usize) -> usize {
        self.dof_idx[j]
    }

    /// Joint velocities in policy order, rad/s.
    pub fn joint_velocities(&self) -> [f32; N_JOINTS] {
        let v = self.multibody().generalized_velocity();
        std::array::from_fn(|j| v[self.dof_idx[j]])
    }

    /// One physics substep: explicit, clamped PD towards `targets`, then the rapier step.
    ///
    /// Returns `false`, without stepping, if the state is no longer finite, and also if rapier
    /// panicked on a degenerate state: a diverged world is reported, never allowed to take the
    /// process down (the env rebuilds it at the reset that follows).
    pub fn substep(&mut self, targets: &[f32; N_JOINTS], gains: &PdGains) -> bool {
        if !self.is_finite() {
            return false;
        }
        let q = self.joint_positions();
        let qd = self.joint_velocities();
        for h in std::iter::once(self.base).chain(self.links) {
            // User torques persist across steps and `reset_forces` clears forces only.
            self.world.bodies[h].reset_torques(false);
        }
        for j in 0..N_JOINTS {
            let limit = self.effort_limits[j];
            let pd = gains.kp[j] * (targets[j] - q[j]) - gains.kd[j] * qd[j];
            let torque = gains.strength * pd.clamp(-limit, limit);
            self.last_torques[j] = torque;
            self.apply_joint_torque(j, torque);
        }
        let world = &mut self.world;
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| world.step())).is_ok() && self.is_finite()
    }

    /// Applies a torque about joint `j`'s axis: +torque on the child link, -torque on its parent.
    fn apply_joint_torque(&mut self, j: usize, torque: f32) {
        let child = self.links[j];
        let parent = if j.is_multiple_of(6) {
            self.base
        } else {
            self.links[j - 1]
        };
        let axis_world = self.world.bodies[child].rotation() * self.local_axes[j];
        self.world.bodies[child].add_torque(axis_world * torque, false);
        self.world.bodies[parent].add_torque(-axis_world * torque, false);
    }

    /// Torques applied in the last substep, N m.
    pub fn last_torques(&self) -> [f32; N_JOINTS] {
        self.last_torques
    }

    /// Adds `dv` (world frame, m/s) to the base's linear velocity. Rapier ignores `set_linvel` on
    /// an awake multibody root, so this writes the root's generalized velocity directly (the
    /// velocity of the base's centre of mass, which is the base body's frame origin).
    pub fn push(&mut self, dv: Vector) {
        let mut v = self.multibody_mut().generalized_velocity_mut();
        v[0] += dv.x;
        v[1] += dv.y;
        v[2] += dv.z;
    }

    /// Adds `dw` (world frame, rad/s) to the base's angular velocity (fault injection in tests:
    /// a solver blow-up shows as a spin first).
    pub fn spin(&mut self, dw: Vector) {
        let mut v = self.multibody_mut().generalized_velocity_mut();
        v[3] += dw.x;
        v[4] += dw.y;
        v[5] += dw.z;
    }

    /// Base (pelvis) pose in the world.
    pub fn base_pose(&self) -> Pose {
        *self.world.bodies[self.base].position() * Pose::from_translation(-self.base_com_in_pelvis)
    }

    /// Base linear velocity of the pelvis origin in the world frame.
    pub fn base_linvel_world(&self) -> Vector {
        self.velocity_at(0, self.base_pose().translation)
    }

    /// Base angular velocity in the world frame.
    pub fn base_angvel_world(&self) -> Vector {
        self.body_velocity(0).1
    }

    /// Pose of body `body_idx` (0 = base, in the pelvis frame; 1 + j = link of joint j).
    pub fn body_pose(&self, body_idx: usize) -> Pose {
        if body_idx == 0 {
            self.base_pose()
        } else {
            *self.world.bodies[self.links[body_idx - 1]].position()
        }
    }

    /// World velocity of the origin of body `body_idx` (the pelvis origin for the base).
    pub fn body_linvel(&self, body_idx: usize) -> Vector {
        self.velocity_at(body_idx, self.body_pose(body_idx).translation)
    }

    /// World velocity of the point `p` (world frame) moving with body `body_idx`.
    fn velocity_at(&self, body_idx: usize, p: Vector) -> Vector {
        let (v_com, w) = self.body_velocity(body_idx);
        v_com + w.cross(p - self.body_center_of_mass(body_idx))
    }

    /// World centre of mass of body `body_idx`.
    fn body_center_of_mass(&self, body_idx: usize) -> Vector {
        self.world.bodies[self.body_handle(body_idx)].center_of_mass()
    }

    fn body_handle(&self, body_idx: usize) -> RigidBodyHandle {
        if body_idx == 0 {
            self.base
        } else {
            self.links[body_idx - 1]
        }
    }

    /// Linear velocity of the centre of mass and angular velocity of body `body_idx`, both in
    /// the world frame, from the multibody's current generalized velocity and body Jacobian.
    ///
    /// The rigid bodies' own velocities are refreshed from the multibody only at the start of
    /// the next step, so after a step they are one substep old; the Jacobians and generalized
    /// velocities are current (the poses were updated with them).
    fn body_velocity(&self, body_idx: usize) -> (Vector, Vector) {
        let mb = self.multibody();
        let link = if body_idx == 0 { 0 } else { self.link_ids[body_idx - 1] };
        let jac = mb.body_jacobian(link);
        let qd = mb.generalized_velocity();
        let row = |r: usize| jac.row(r).iter().zip(qd.iter()).map(|(a, b)| a * b).sum::<f32>();
        (Vector::new(row(0), row(1), row(2)), Vector::new(row(3), row(4), row(5)))
    }

    /// Linear momentum of the whole robot, kg m/s.
    pub fn linear_momentum(&self) -> Vector {
        (0..=N_JOINTS)
            .map(|b| self.body_velocity(b).0 * self.world.bodies[self.body_handle(b)].mass())
            .sum()
    }

    /// Kinetic energy of the robot: every body's translation and rotation plus the motors'
    /// reflected rotor inertia (armature), J.
    pub fn kinetic_energy(&self) -> f32 {
        let bodies: f32 = (0..=N_JOINTS)
            .map(|b| {
                let rb = &self.world.bodies[self.body_handle(b)];
                let (v, w) = self.body_velocity(b);
                let rot = rb.rotation();
                let w_local = rot.inverse() * w;
                let inertia = rb.mass_properties().local_mprops.reconstruct_inertia_matrix();
                0.5 * rb.mass() * v.length_squared() + 0.5 * w_local.dot(inertia * w_local)
            })
            .sum();
        let mb = self.multibody();
        let qd = mb.generalized_velocity();
        let rotors: f32 = self
            .dof_idx
            .iter()
            .map(|&d| 0.5 * mb.armature()[d] * qd[d] * qd[d])
            .sum();
        bodies + rotors
    }

    /// Gravitational potential energy of the robot relative to z = 0, J.
    pub fn potential_energy(&self) -> f32 {
        let g = -self.world.gravity.z;
        (0..=N_JOINTS)
            .map(|b| self.world.bodies[self.body_handle(b)].mass() * g * self.body_center_of_mass(b).z)
            .sum()
    }

    /// Pins the base in place (a robot hung on a stand): the multibody root becomes fixed.
    pub fn fix_base(&mut self) {
        self.world.bodies[self.base].set_body_type(RigidBodyType::Fixed, true);
        let (bodies, mb) = self.bodies_and_multibody();
        mb.forward_kinematics(bodies, true);
        self.refresh_dof_indices();
    }

    /// Per-joint effective inertia `1 / (M⁻¹)_jj` (kg m², armature included) at the current
    /// configuration: what joint `j`'s PD acts on with every other degree of freedom free. A
    /// contact or a pinned body can only add to it.
    pub fn effective_joint_inertias(&mut self) -> [f32; N_JOINTS] {
        let (bodies, mb) = self.bodies_and_multibody();
        let inv = mb.dof_inverse_inertia(bodies);
        std::array::from_fn(|j| 1.0 / inv[self.dof_idx[j]])
    }

    /// The rigid bodies (read) beside the multibody (written), for rapier calls that need both.
    fn bodies_and_multibody(&mut self) -> (&RigidBodySet, &mut Multibody) {
        let mb = self
            .world
            .multibody_joints
            .get_multibody_mut(self.multibody)
            .expect("the robot's multibody exists");
        (&self.world.bodies, mb)
    }

    fn multibody_mut(&mut self) -> &mut Multibody {
        self.bodies_and_multibody().1
    }

    /// The multibody's generalized velocity (the base's 6 degrees of freedom first, while the
    /// base is free), for tests and tools that stage unusual motions.
    pub fn generalized_velocity_mut(&mut self) -> rapier3d::na::DVectorViewMut<'_, f32> {
        self.multibody_mut().generalized_velocity_mut()
    }

    /// The robot's collision parts.
    pub fn parts(&self) -> &[Part] {
        &self.parts
    }

    /// World pose of a part's collider.
    pub fn collider_pose(&self, collider: ColliderHandle) -> Pose {
        *self.world.colliders[collider].position()
    }

    /// The collider of a part, for drawing.
    pub fn collider(&self, collider: ColliderHandle) -> &Collider {
        &self.world.colliders[collider]
    }

    /// Normal ground-contact force (world frame, N, on the robot) of every part touching the
    /// ground in the last substep; parts not in contact are absent. Friction is not included:
    /// rapier keeps the friction impulses in a per-step tangent basis it does not expose.
    pub fn ground_normal_forces(&self, dt_s: f32) -> Vec<(usize, Vector)> {
        let mut res = Vec::new();
        for pair in self.world.narrow_phase.contact_pairs_with(self.ground_collider) {
            if !pair.has_any_active_contact() {
                continue;
            }
            let robot_collider = if pair.collider1 == self.ground_collider {
                pair.collider2
            } else {
                pair.collider1
            };
            // The impulse acts along the normal from collider1 to collider2; flip it so that it
            // is the force of the ground on the robot.
            let sign = if pair.collider1 == self.ground_collider {
                1.0
            } else {
                -1.0
            };
            if let Some(part_idx) = self.parts.iter().position(|p| p.collider == robot_collider) {
                res.push((part_idx, pair.total_impulse() * (sign / dt_s)));
            }
        }
        res
    }

    /// Total mass of the robot as simulated, kg.
    pub fn total_mass(&self) -> f32 {
        std::iter::once(self.base)
            .chain(self.links)
            .map(|h| self.world.bodies[h].mass())
            .sum()
    }

    /// Whole-robot centre of mass in the world.
    pub fn center_of_mass(&self) -> Vector {
        let mut acc = Vector::ZERO;
        let mut m = 0.0;
        for h in std::iter::once(self.base).chain(self.links) {
            let rb = &self.world.bodies[h];
            acc += rb.center_of_mass() * rb.mass();
            m += rb.mass();
        }
        acc / m
    }

    /// Effective friction and restitution between a robot part and the ground, as rapier
    /// combines them.
    pub fn effective_ground_coefficients(&self, part_idx: usize) -> (f32, f32) {
        let a = &self.world.colliders[self.parts[part_idx].collider];
        let b = &self.world.colliders[self.ground_collider];
        let mu = CoefficientCombineRule::combine(
            a.friction(),
            b.friction(),
            a.friction_combine_rule(),
            b.friction_combine_rule(),
        );
        let e = CoefficientCombineRule::combine(
            a.restitution(),
            b.restitution(),
            a.restitution_combine_rule(),
            b.restitution_combine_rule(),
        );
        (mu, e)
    }

    /// Whether any simulated quantity is non-finite.
    pub fn is_finite(&self) -> bool {
        let pose = self.base_pose();
        pose.translation.is_finite()
            && pose.rotation.is_finite()
            && self.multibody().generalized_velocity().iter().all(|v| v.is_finite())
    }

    /// Direct access for tests and tools that need to stage unusual scenes.
    pub fn physics_world_mut(&mut self) -> &mut PhysicsWorld {
        &mut self.world
    }
}

/// Applies the physics settings and the episode's contact stiffness to rapier's parameters.
pub fn configure_solver(params: &mut IntegrationParameters, physics: &PhysicsConfig, dynamics: &DynamicsParams) {
    params.dt = physics.dt_s;
    params.num_solver_iterations = physics.solver_iterations;
    params.num_internal_pgs_iterations = physics.pgs_iterations;
    params.num_internal_stabilization_iterations = physics.stabilization_iterations;
    // The ground is a fixed body, so its contacts use the static softness: this is where the
    // sampled contact stiffness acts.
    params.static_contact_softness.natural_frequency = dynamics.contact_stiffness_hz;
}

/// The base's mass properties with the episode's added mass, in the base body's frame (whose
/// origin is the centre of mass, the episode's offset included). The inertia is scaled with the
/// mass, so the body stays a consistent (scaled) rigid body.
fn base_mass_properties(robot: &RobotDescription, dynamics: &DynamicsParams) -> MassProperties {
    let base = &robot.base;
    let mass = base.mass + dynamics.added_mass;
    let scale = mass / base.mass;
    let i = base.inertia;
    let inertia = Matrix::from_cols(
        Vector::new(i[0][0], i[1][0], i[2][0]) * scale,
        Vector::new(i[0][1], i[1][1], i[2][1]) * scale,
        Vector::new(i[0][2], i[1][2], i[2][2]) * scale,
    );
    MassProperties::with_inertia_matrix(Vector::ZERO, mass, inertia)
}

/// The collider of `shape`, moved by `offset` (the shape is given in the description's frame,
/// the collider is placed in the body's).
fn robot_collider(
    shape: &ColliderShape,
    offset: Vector,
    dynamics: &DynamicsParams,
    own: Group,
    filter: Group,
) -> ColliderBuilder {
    let builder = match shape {
        ColliderShape::Sphere { center, radius, .. } => {
            ColliderBuilder::ball(*radius).translation(vec3(*center) + offset)
        }
        ColliderShape::Capsule { a, b, radius, .. } => {
            ColliderBuilder::capsule_from_endpoints(vec3(*a) + offset, vec3(*b) + offset, *radius)
        }
        ColliderShape::Box {
            center,
            half_extents: h,
            ..
        } => ColliderBuilder::cuboid(h[0], h[1], h[2]).translation(vec3(*center) + offset),
    };
    with_contact_material(builder, dynamics)
        .density(0.0)
        .collision_groups(InteractionGroups::new(own, filter, InteractionTestMode::And))
}

/// Robot and ground both carry the sampled coefficients with the `Average` rule, so the value
/// rapier combines is exactly the sampled one whatever the pair.
pub fn with_contact_material(builder: ColliderBuilder, dynamics: &DynamicsParams) -> ColliderBuilder {
    builder
        .friction(dynamics.friction)
        .friction_combine_rule(CoefficientCombineRule::Average)
        .restitution(dynamics.restitution)
        .restitution_combine_rule(CoefficientCombineRule::Average)
}

/// Inserts the ground (a fixed body) with the episode's contact material.
pub fn insert_ground(world: &mut PhysicsWorld, ground: &Ground, dynamics: &DynamicsParams) -> ColliderHandle {
    let body = world.bodies.insert(RigidBodyBuilder::fixed());
    let builder = with_contact_material(ground.collider_builder(), dynamics).collision_groups(InteractionGroups::new(
        GROUND_GROUP,
        Group::ALL,
        InteractionTestMode::And,
    ));
    world.colliders.insert_with_parent(builder, body, &mut world.bodies)
}

/// The revolute joint of `link`: frame 1 is the child frame's pose in the parent, rotated so that
/// its x axis is the joint axis; frame 2 is the same rotation in the child. At angle 0 the child
/// frame therefore sits exactly where the description puts it. `parent_offset` moves the anchor
/// from the description's parent frame into the parent body's frame.
fn revolute_joint(link: &crate::robot::LinkDescription, parent_offset: Vector) -> GenericJoint {
    let axis = vec3(link.axis);
    let mut joint: GenericJoint = RevoluteJointBuilder::new(axis)
        .limits(link.limits)
        .contacts_enabled(false)
        .build()
        .into();
    let axis_frame = joint.local_frame2.rotation;
    joint.set_local_frame1(Pose::from_parts(
        vec3(link.parent_pos) + parent_offset,
        quat(link.parent_quat) * axis_frame,
    ));
    joint.set_local_frame2(Pose::from_parts(Vector::ZERO, axis_frame));
    joint
}

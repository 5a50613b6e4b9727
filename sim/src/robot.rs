//! The robot description: the project's own 12-joint G1, loaded from `assets/g1_12dof.toml`.
//!
//! This module owns the data (links, joint frames, inertias, limits, armature, colliders) and
//! its validation; building it into a rapier world is `world`'s job.

use serde::Deserialize;

use crate::SimError;

/// The description shipped with the crate (see `tools/g1_model_from_mjcf.py` for its derivation).
pub const G1_12DOF_TOML: &str = include_str!("../assets/g1_12dof.toml");

/// Number of actuated joints.
pub const N_JOINTS: usize = 12;

/// Joint names in policy order (left leg, then right leg), matching unitree_rl_gym's G1 order.
pub const JOINT_NAMES: [&str; N_JOINTS] = [
    "left_hip_pitch",
    "left_hip_roll",
    "left_hip_yaw",
    "left_knee",
    "left_ankle_pitch",
    "left_ankle_roll",
    "right_hip_pitch",
    "right_hip_roll",
    "right_hip_yaw",
    "right_knee",
    "right_ankle_pitch",
    "right_ankle_roll",
];

/// Joint groups sharing PD gains (the actuation presets are written per group).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointGroup {
    /// Hip pitch.
    HipPitch,
    /// Hip roll.
    HipRoll,
    /// Hip yaw.
    HipYaw,
    /// Knee.
    Knee,
    /// Ankle pitch and roll.
    Ankle,
}

impl JointGroup {
    /// The group of joint `joint_idx` in policy order.
    pub fn of(joint_idx: usize) -> Self {
        match joint_idx % 6 {
            0 => Self::HipPitch,
            1 => Self::HipRoll,
            2 => Self::HipYaw,
            3 => Self::Knee,
            _ => Self::Ankle,
        }
    }
}

/// A primitive collision shape in its body's frame.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case", deny_unknown_fields)]
pub enum ColliderShape {
    /// A sphere.
    Sphere {
        /// Part name (used for contact classification).
        name: String,
        /// Centre in the body frame.
        center: [f32; 3],
        /// Radius in metres.
        radius: f32,
    },
    /// A capsule between two points.
    Capsule {
        /// Part name.
        name: String,
        /// First end point.
        a: [f32; 3],
        /// Second end point.
        b: [f32; 3],
        /// Radius in metres.
        radius: f32,
    },
    /// An axis-aligned box in the body frame.
    Box {
        /// Part name.
        name: String,
        /// Centre in the body frame.
        center: [f32; 3],
        /// Half extents in metres.
        half_extents: [f32; 3],
    },
}

impl ColliderShape {
    /// The part name of this collider.
    pub fn name(&self) -> &str {
        match self {
            Self::Sphere { name, .. } | Self::Capsule { name, .. } | Self::Box { name, .. } => name,
        }
    }
}

/// The floating base (pelvis with the welded upper body).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseDescription {
    /// Body name.
    pub name: String,
    /// Total mass in kg.
    pub mass: f32,
    /// Centre of mass in the base frame.
    pub com: [f32; 3],
    /// Inertia tensor about the centre of mass, base frame, row-major.
    pub inertia: [[f32; 3]; 3],
    /// Pelvis height of the zero pose above flat ground.
    pub default_height: f32,
    /// Collision primitives.
    pub colliders: Vec<ColliderShape>,
}

/// One actuated leg link and the revolute joint that connects it to its parent.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkDescription {
    /// Joint/link name (see `JOINT_NAMES`).
    pub name: String,
    /// Position of the child frame in the parent frame.
    pub parent_pos: [f32; 3],
    /// Orientation (w, x, y, z) of the child frame in the parent frame.
    pub parent_quat: [f32; 4],
    /// Joint axis in the child frame.
    pub axis: [f32; 3],
    /// Position limits in radians.
    pub limits: [f32; 2],
    /// Effort limit in N m.
    pub effort_limit: f32,
    /// Velocity limit in rad/s.
    pub velocity_limit: f32,
    /// Reflected rotor inertia in kg m^2.
    pub armature: f32,
    /// Link mass in kg.
    pub mass: f32,
    /// Centre of mass in the child frame.
    pub com: [f32; 3],
    /// Principal moments of inertia in kg m^2.
    pub principal_inertia: [f32; 3],
    /// Orientation (w, x, y, z) of the principal axes in the child frame.
    pub inertia_quat: [f32; 4],
    /// Collision primitives.
    pub colliders: Vec<ColliderShape>,
}

/// The whole robot.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotDescription {
    /// The floating base.
    pub base: BaseDescription,
    /// Leg links in policy order; each leg is a chain whose first link hangs from the base.
    pub links: Vec<LinkDescription>,
}

/// The bundled G1 description, parsed once and shared.
pub fn bundled_g1() -> std::sync::Arc<RobotDescription> {
    static G1: std::sync::OnceLock<std::sync::Arc<RobotDescription>> = std::sync::OnceLock::new();
    G1.get_or_init(|| {
        std::sync::Arc::new(RobotDescription::g1().expect("the bundled G1 description parses (a test checks it)"))
    })
    .clone()
}

impl RobotDescription {
    /// The bundled G1 description.
    pub fn g1() -> Result<Self, SimError> {
        Self::from_toml(G1_12DOF_TOML)
    }

    /// Parses and validates a description.
    pub fn from_toml(text: &str) -> Result<Self, SimError> {
        let desc: Self = toml::from_str(text).map_err(|e| SimError::Robot(format!("parse error: {e}")))?;
        desc.validate()?;
        Ok(desc)
    }

    /// Total mass in kg.
    pub fn total_mass(&self) -> f32 {
        self.base.mass + self.links.iter().map(|l| l.mass).sum::<f32>()
    }

    fn validate(&self) -> Result<(), SimError> {
        if self.links.len() != N_JOINTS {
            return Err(SimError::Robot(format!(
                "expected {N_JOINTS} links, found {}",
                self.links.len()
            )));
        }
        for (link, expected) in self.links.iter().zip(JOINT_NAMES) {
            if link.name != expected {
                return Err(SimError::Robot(format!(
                    "link order: expected `{expected}`, found `{}`",
                    link.name
                )));
            }
            let [lo, hi] = link.limits;
            if lo >= hi
                || lo.is_nan()
                || hi.is_nan()
                || link.mass <= 0.0
                || link.effort_limit <= 0.0
                || link.armature < 0.0
            {
                return Err(SimError::Robot(format!(
                    "link `{}` has invalid limits or mass",
                    link.name
                )));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn g1_total_mass_matches_the_29_dof_reference() {
        let desc = RobotDescription::g1().expect("bundled description parses");
        // Unitree rev-1.0 29-DoF total mass (mjlab g1.xml / URDF): 33.341 kg.
        assert!(
            (desc.total_mass() - 33.341).abs() / 33.341 < 0.01,
            "{}",
            desc.total_mass()
        );
    }

    #[test]
    fn joint_groups_follow_policy_order() {
        assert_eq!(JointGroup::of(3), JointGroup::Knee);
        assert_eq!(JointGroup::of(11), JointGroup::Ankle);
        assert_eq!(JointGroup::of(6), JointGroup::HipPitch);
    }
}

//! The reward terms by name: the closed set a config may weight (`rewards.weights`), below
//! both the config that names them and the reward code that computes them.

use serde::{Deserialize, Serialize};

/// Every reward term either preset uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardTerm {
    /// Isaac Lab: exp(-|cmd_xy - v_xy|^2 / std^2), base velocity in the yaw-aligned frame.
    TrackLinVelXyExp,
    /// Isaac Lab: exp(-(cmd_wz - w_z)^2 / std^2), world yaw rate.
    TrackAngVelZExp,
    /// Base vertical velocity squared (base frame).
    LinVelZL2,
    /// Base roll/pitch rate squared (base frame).
    AngVelXyL2,
    /// Squared torques of hips and knees (Isaac Lab flat).
    DofTorquesL2,
    /// Squared joint accelerations of hips and knees (Isaac Lab flat).
    DofAccL2,
    /// Squared change of the action.
    ActionRateL2,
    /// Isaac Lab's positive biped air time: single-stance time capped at the threshold.
    FeetAirTime,
    /// Squared horizontal part of the projected gravity.
    FlatOrientationL2,
    /// Ankle positions beyond the soft limits (Isaac Lab); all joints for the unitree preset.
    DofPosLimits,
    /// 1 on a non-timeout termination.
    TerminationPenalty,
    /// Foot horizontal speed while in contact.
    FeetSlide,
    /// |q - q0| of hip yaw and hip roll.
    JointDeviationHip,
    /// unitree_rl_gym: exp(-|cmd_xy - v_xy|^2 / std^2), base frame.
    TrackingLinVel,
    /// unitree_rl_gym: exp(-(cmd_wz - w_z)^2 / std^2), base frame.
    TrackingAngVel,
    /// (z - target)^2 of the pelvis above the terrain.
    BaseHeight,
    /// Squared joint accelerations, all joints.
    DofAccAll,
    /// Squared joint velocities.
    DofVel,
    /// Squared torques, all joints.
    TorquesAll,
    /// Joint positions beyond the soft limits, all joints.
    DofPosLimitsAll,
    /// 1 per step alive.
    Alive,
    /// Squared hip roll and hip yaw angles.
    HipPos,
    /// Squared foot velocity while in contact.
    ContactNoVel,
    /// (z_foot - target)^2 for feet in the air.
    FeetSwingHeight,
    /// Feet whose contact state matches the gait clock.
    Contact,
}

impl RewardTerm {
    /// Every term.
    pub const ALL: [RewardTerm; 25] = {
        use RewardTerm::*;
        [
            TrackLinVelXyExp,
            TrackAngVelZExp,
            LinVelZL2,
            AngVelXyL2,
            DofTorquesL2,
            DofAccL2,
            ActionRateL2,
            FeetAirTime,
            FlatOrientationL2,
            DofPosLimits,
            TerminationPenalty,
            FeetSlide,
            JointDeviationHip,
            TrackingLinVel,
            TrackingAngVel,
            BaseHeight,
            DofAccAll,
            DofVel,
            TorquesAll,
            DofPosLimitsAll,
            Alive,
            HipPos,
            ContactNoVel,
            FeetSwingHeight,
            Contact,
        ]
    };

    /// The config name (snake case).
    pub fn name(self) -> String {
        serde_json_like_name(self)
    }
}

fn serde_json_like_name(term: RewardTerm) -> String {
    // Debug is CamelCase; the config spelling is its snake_case form.
    let camel = format!("{term:?}");
    let mut out = String::new();
    for (i, ch) in camel.chars().enumerate() {
        if ch.is_uppercase() {
            if i > 0 {
                out.push('_');
            }
            out.extend(ch.to_lowercase());
        } else {
            out.push(ch);
        }
    }
    out
}

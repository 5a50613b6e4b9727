//! The deployment spec (`deploy.json`): everything a deploy loop needs to run an exported policy
//! the way it was trained, in the project's action order, with units.

use serde::{Deserialize, Serialize};
use sim::robot::{JOINT_NAMES, RobotDescription};

/// The spec's format name and version.
pub const DEPLOY_FORMAT: &str = "dynamite-deploy/2";

/// `deploy.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeploySpec {
    /// [`DEPLOY_FORMAT`].
    pub format: String,
    /// The ONNX file and its interface.
    pub model: ModelSpec,
    /// Where the policy came from.
    pub checkpoint: CheckpointSpec,
    /// Control timing.
    pub control: ControlSpec,
    /// The actuated joints in action order.
    pub joints: Vec<JointSpec>,
    /// From the policy's output to joint torques.
    pub action: ActionSpec,
    /// How the observation is made, term by term, in order.
    pub observation: ObservationSpec,
    /// The command the policy tracks.
    pub command: CommandSpec,
}

/// The ONNX file and its interface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// The model kind (`mlp`, `lstm`, `transformer`, `dynamite`).
    pub kind: String,
    /// The file, relative to the spec.
    pub onnx: String,
    /// ONNX operator set.
    pub opset: i64,
    /// The graph's inputs, in order (observations raw: the normalizer is in the graph).
    pub inputs: Vec<TensorSpec>,
    /// The graph's outputs, in order; the deploy loop acts with `action_mean`.
    pub outputs: Vec<TensorSpec>,
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Whether the observation normalizer is folded into the graph (always, so far).
    pub normalizer_in_graph: bool,
    /// History steps the model reads (0: the current observation only).
    pub history_len: usize,
    /// What the deploy loop feeds and keeps between steps, in words.
    pub step: String,
    /// What the deploy loop does at each episode reset (nothing for a model without state).
    pub on_reset: String,
}

/// One input or output of the graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TensorSpec {
    /// Its name in the graph.
    pub name: String,
    /// Its shape (`batch` is symbolic).
    pub shape: Vec<String>,
    /// What it holds.
    pub meaning: String,
}

fn tensor(name: &str, shape: &[String], meaning: &str) -> TensorSpec {
    TensorSpec {
        name: name.into(),
        shape: shape.to_vec(),
        meaning: meaning.into(),
    }
}

/// The graph's interface, the step and the reset of a model of `cfg` (see `crate::graph`).
fn interface(cfg: &policy::PolicyConfig) -> (Vec<TensorSpec>, Vec<TensorSpec>, String, String) {
    use crate::graph::*;
    use policy::ModelKind;
    let dims = |d: &[usize]| -> Vec<String> {
        std::iter::once("batch".to_string())
            .chain(d.iter().map(usize::to_string))
            .collect()
    };
    let (o, a, l, h) = (cfg.obs_dim, cfg.act_dim, cfg.history_len, cfg.d_model);
    let mean = tensor(
        OUTPUT_ACTION_MEAN,
        &dims(&[a]),
        "the action mean, before the clip; the deploy loop acts with it",
    );
    let obs = tensor(INPUT_OBS, &dims(&[o]), "the raw observation (see `observation`)");
    match cfg.kind {
        ModelKind::Mlp => (
            vec![obs],
            vec![mean],
            "feed the current observation".into(),
            "nothing: the model has no state".into(),
        ),
        ModelKind::Lstm => (
            vec![
                obs,
                tensor(
                    INPUT_PREV_ACTION,
                    &dims(&[a]),
                    "the policy's previous action before the clip (training fed its sampled action, a deploy loop its mean)",
                ),
                tensor(INPUT_H, &dims(&[h]), "the LSTM hidden state"),
                tensor(INPUT_C, &dims(&[h]), "the LSTM cell state"),
            ],
            vec![
                mean,
                tensor(OUTPUT_H, &dims(&[h]), "the hidden state to feed at the next step"),
                tensor(OUTPUT_C, &dims(&[h]), "the cell state to feed at the next step"),
            ],
            "feed the observation, the previous action and the state the previous step returned".into(),
            "zero the hidden state, the cell state and the previous action".into(),
        ),
        ModelKind::Transformer | ModelKind::Dynamite => {
            let mut outputs = vec![mean];
            if cfg.kind == ModelKind::Dynamite {
                outputs.push(tensor(
                    OUTPUT_LATENT,
                    &dims(&[cfg.latent_dim()]),
                    "the factor latent z (friction, mass, motor, contact, delay subspaces in order)",
                ));
            }
            (
                vec![
                    tensor(
                        INPUT_OBS_HISTORY,
                        &dims(&[l, o]),
                        "the last L raw observations of the episode, oldest first, the current one last",
                    ),
                    tensor(
                        INPUT_PREV_ACTION_HISTORY,
                        &dims(&[l, a]),
                        "for each token, the policy action taken before its observation (before the clip; zero for an episode's first token)",
                    ),
                    tensor(
                        INPUT_MASK,
                        &dims(&[l]),
                        "1 for a token of the current episode, 0 for padding before its first token (the padding's values are ignored)",
                    ),
                ],
                outputs,
                format!(
                    "token t = (o_t, a_(t-1)); keep the episode's last {l} tokens, pad at the front with mask 0 while it is shorter"
                ),
                "clear the token window: the next token is the first of an episode, with a zero previous action".into(),
            )
        }
    }
}

/// Where the policy came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointSpec {
    /// The checkpoint stem exported.
    pub path: String,
    /// Its policy version (learner iteration).
    pub policy_version: u64,
    /// Its model-file format version.
    pub format_version: u32,
    /// The run configuration's hash (simulation + model + PPO), as the services check it.
    pub config_hash: String,
    /// The simulation it was trained on (`task/gains/rewards`).
    pub sim_preset: String,
}

/// Control timing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlSpec {
    /// Policy period (s): one action per this many seconds.
    pub policy_dt_s: f32,
    /// Physics (and PD) period (s) of training.
    pub physics_dt_s: f32,
    /// Physics steps per policy step, the action held over them.
    pub decimation: u32,
    /// Action delays seen in training, in policy steps (`[lo, hi]`; a deploy loop with more
    /// latency than `hi` leaves what the policy knows).
    pub trained_delay_steps: [u32; 2],
}

/// One actuated joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointSpec {
    /// Name, as in the Unitree G1 description (`left_hip_pitch` = `left_hip_pitch_joint`).
    pub name: String,
    /// Default angle (rad): the action's zero and the observation's joint reference.
    pub default_angle_rad: f32,
    /// PD stiffness (N m / rad).
    pub kp_nm_per_rad: f32,
    /// PD damping (N m s / rad).
    pub kd_nm_s_per_rad: f32,
    /// Torque limit (N m).
    pub effort_limit_nm: f32,
    /// Position limits (rad).
    pub limits_rad: [f32; 2],
}

/// From the policy's output to joint torques.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpec {
    /// Scale from action to joint offset (rad per unit).
    pub scale: f32,
    /// Clip of the action before scaling.
    pub clip: f32,
    /// The joint target, in words.
    pub target: String,
    /// The torque law, in words.
    pub torque: String,
}

/// The observation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationSpec {
    /// Size.
    pub dim: usize,
    /// Terms in order.
    pub terms: Vec<ObsTerm>,
}

/// One observation term.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsTerm {
    /// Name, as checkpoints record the layout.
    pub name: String,
    /// `[start, end)` in the observation vector.
    pub range: [usize; 2],
    /// Units.
    pub unit: String,
    /// What it is, including its frame.
    pub definition: String,
    /// Scale applied before the policy's normalizer (1: none; the normalizer is in the graph).
    pub scale: f32,
    /// Half-width of the uniform noise added in training (0 at deployment).
    pub training_noise: f32,
}

/// The command.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandSpec {
    /// The command vector's entries, in order.
    pub layout: Vec<String>,
    /// `lin_vel_x` range of training (m/s).
    pub lin_vel_x_mps: [f32; 2],
    /// `lin_vel_y` range of training (m/s).
    pub lin_vel_y_mps: [f32; 2],
    /// `ang_vel_z` range of training (rad/s).
    pub ang_vel_z_radps: [f32; 2],
}

/// The units and definitions of the observation terms of `sim::obs::OBS_LAYOUT`.
fn obs_term_meaning(name: &str) -> (&'static str, &'static str) {
    match name {
        "base_lin_vel" => (
            "m/s",
            "pelvis linear velocity in the pelvis frame (x forward, y left, z up)",
        ),
        "base_ang_vel" => ("rad/s", "pelvis angular velocity in the pelvis frame"),
        "projected_gravity" => ("1", "unit gravity direction in the pelvis frame ([0, 0, -1] upright)"),
        "command" => (
            "m/s, m/s, rad/s",
            "the command: lin_vel_x, lin_vel_y (pelvis frame), ang_vel_z",
        ),
        "joint_pos_rel" => ("rad", "joint angles minus the default angles, in action order"),
        "joint_vel" => ("rad/s", "joint velocities, in action order"),
        "last_action" => ("1", "the previous policy action after the clip (zero after a reset)"),
        _ => ("?", "not described"),
    }
}

impl DeploySpec {
    /// The spec of a policy trained with `cfg`, exported from checkpoint `meta` at `path`.
    pub fn new(
        cfg: &spec::RunConfig,
        meta: &policy::checkpoint::ModelMeta,
        path: &str,
        onnx_file: &str,
    ) -> anyhow::Result<Self> {
        let sim = &cfg.sim;
        let robot = RobotDescription::g1()?;
        let pose = sim.actuation.default_pose.joint_angles();
        let joints = JOINT_NAMES
            .iter()
            .enumerate()
            .map(|(j, name)| JointSpec {
                name: name.to_string(),
                default_angle_rad: pose[j],
                kp_nm_per_rad: sim.actuation.kp.for_joint(j),
                kd_nm_s_per_rad: sim.actuation.kd.for_joint(j),
                effort_limit_nm: robot.links[j].effort_limit,
                limits_rad: robot.links[j].limits,
            })
            .collect();
        let o = &sim.task.observation;
        let noise = |name: &str| match name {
            "base_lin_vel" => o.lin_vel,
            "base_ang_vel" => o.ang_vel,
            "projected_gravity" => o.gravity,
            "joint_pos_rel" => o.joint_pos,
            "joint_vel" => o.joint_vel,
            _ => 0.0,
        };
        let terms = sim::obs::OBS_LAYOUT
            .iter()
            .map(|(name, range)| {
                let (unit, definition) = obs_term_meaning(name);
                ObsTerm {
                    name: name.to_string(),
                    range: [range.start, range.end],
                    unit: unit.into(),
                    definition: definition.into(),
                    scale: 1.0,
                    training_noise: if o.noise { noise(name) } else { 0.0 },
                }
            })
            .collect();
        let c = &sim.task.commands;
        let delay = sim.task.randomization.delay_steps;
        let (inputs, outputs, step, on_reset) = interface(&meta.policy);
        Ok(Self {
            format: DEPLOY_FORMAT.into(),
            model: ModelSpec {
                kind: format!("{:?}", meta.policy.kind).to_lowercase(),
                onnx: onnx_file.into(),
                opset: crate::graph::OPSET,
                inputs,
                outputs,
                obs_dim: meta.policy.obs_dim,
                act_dim: meta.policy.act_dim,
                normalizer_in_graph: true,
                history_len: if meta.policy.uses_history() {
                    meta.policy.history_len
                } else {
                    0
                },
                step,
                on_reset,
            },
            checkpoint: CheckpointSpec {
                path: path.into(),
                policy_version: meta.policy_version,
                format_version: meta.format_version,
                config_hash: format!("{:016x}", cfg.config_hash()?),
                sim_preset: meta.sim_preset.clone(),
            },
            control: ControlSpec {
                policy_dt_s: sim.physics.dt_s * sim.physics.decimation as f32,
                physics_dt_s: sim.physics.dt_s,
                decimation: sim.physics.decimation,
                trained_delay_steps: [delay[0], delay[1]],
            },
            joints,
            action: ActionSpec {
                scale: sim.actuation.action_scale,
                clip: sim.actuation.action_clip,
                target: "q_target[j] = default_angle_rad[j] + scale * clamp(action[j], -clip, clip); a non-finite \
                         action entry is 0"
                    .into(),
                torque: "tau[j] = clamp(kp[j] * (q_target[j] - q[j]) - kd[j] * qdot[j], -effort_limit[j], \
                         effort_limit[j]), every physics step"
                    .into(),
            },
            observation: ObservationSpec {
                dim: sim::OBS_DIM,
                terms,
            },
            command: CommandSpec {
                layout: vec!["lin_vel_x_mps".into(), "lin_vel_y_mps".into(), "ang_vel_z_radps".into()],
                lin_vel_x_mps: c.lin_vel_x,
                lin_vel_y_mps: c.lin_vel_y,
                ang_vel_z_radps: c.ang_vel_z,
            },
        })
    }
}

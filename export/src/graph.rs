//! ONNX graphs of the policies, built from ONNX's own message types (`crate::onnx`).
//!
//! Opset 13, IR version 8: within what maintained runtimes (tract, onnxruntime) are tested on.
//! The observation normalizer is folded into the graph, so that a deploy loop feeds raw
//! observations and reads the action mean. Each model kind has its own interface:
//!
//! | kind | inputs | outputs |
//! | --- | --- | --- |
//! | MLP | `obs` `[batch, obs]` | `action_mean` |
//! | LSTM | `obs` `[batch, obs]`, `prev_action` `[batch, act]`, `h_in`, `c_in` `[batch, hidden]` | `action_mean`, `h_out`, `c_out` |
//! | Transformer, DynaMITE | `obs_history` `[batch, L, obs]`, `prev_action_history` `[batch, L, act]`, `mask` `[batch, L]` | `action_mean` (DynaMITE also `latent` `[batch, 24]`) |
//!
//! The LSTM graph is one step of the recurrence, written out from primitives (PyTorch's gate
//! order i, f, g, o, as the model stores its weights), not ONNX's `LSTM` operator, whose gate
//! order (i, o, f, c) differs. GELU (tanh form, as the model computes it) and layer norm are
//! written out from primitives too: both became operators only in opset 17/20.

use std::collections::HashMap;

use anyhow::Context;
use policy::{ActorCritic, LatentKind, ModelKind, ObsNormalizer};

use crate::onnx::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto, TensorShapeProto, TypeProto,
    ValueInfoProto, attribute_proto, tensor_proto, tensor_shape_proto, type_proto,
};

/// The operator set the graphs use.
pub const OPSET: i64 = 13;
/// The ONNX IR version of the files.
pub const IR_VERSION: i64 = 8;
/// Input of the MLP and the LSTM: raw observations `[batch, obs_dim]`.
pub const INPUT_OBS: &str = "obs";
/// Input of the LSTM: the previous step's policy action `[batch, act_dim]` (zero at a reset).
pub const INPUT_PREV_ACTION: &str = "prev_action";
/// Input of the LSTM: the hidden state `[batch, hidden]` (zero at a reset).
pub const INPUT_H: &str = "h_in";
/// Input of the LSTM: the cell state `[batch, hidden]` (zero at a reset).
pub const INPUT_C: &str = "c_in";
/// Input of the history models: raw observations `[batch, L, obs_dim]`, oldest first.
pub const INPUT_OBS_HISTORY: &str = "obs_history";
/// Input of the history models: each token's previous action `[batch, L, act_dim]`.
pub const INPUT_PREV_ACTION_HISTORY: &str = "prev_action_history";
/// Input of the history models: 1 for a token of the current episode, 0 for padding
/// `[batch, L]`; the newest token (last) is always 1.
pub const INPUT_MASK: &str = "mask";
/// Output: action means `[batch, act_dim]`, before the deploy loop's clip.
pub const OUTPUT_ACTION_MEAN: &str = "action_mean";
/// Output of the LSTM: the hidden state after the step.
pub const OUTPUT_H: &str = "h_out";
/// Output of the LSTM: the cell state after the step.
pub const OUTPUT_C: &str = "c_out";
/// Output of DynaMITE: the latent `[batch, latent_dim]`, its factor subspaces in order.
pub const OUTPUT_LATENT: &str = "latent";

/// Nodes and initializers under construction, with fresh names for intermediate values.
#[derive(Default)]
struct Builder {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    next: usize,
}

impl Builder {
    fn fresh(&mut self, what: &str) -> String {
        self.next += 1;
        format!("{what}_{}", self.next)
    }

    /// A constant f32 tensor named `name`.
    fn constant(&mut self, name: &str, dims: &[usize], data: Vec<f32>) -> String {
        self.initializers.push(TensorProto {
            name: name.to_string(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: tensor_proto::DataType::Float as i32,
            float_data: data,
            ..Default::default()
        });
        name.to_string()
    }

    /// A constant f32 scalar with a fresh name.
    fn scalar(&mut self, value: f32) -> String {
        let name = self.fresh("const");
        self.constant(&name, &[], vec![value])
    }

    /// A constant i64 tensor (shapes, axes, indices) with a fresh name.
    fn ints(&mut self, dims: &[usize], data: Vec<i64>) -> String {
        let name = self.fresh("ints");
        self.initializers.push(TensorProto {
            name: name.clone(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: tensor_proto::DataType::Int64 as i32,
            int64_data: data,
            ..Default::default()
        });
        name
    }

    /// Node `op` over `inputs`, writing `output` (or a fresh name); returns the output's name.
    fn node(&mut self, op: &str, inputs: &[&str], attributes: Vec<AttributeProto>, output: Option<&str>) -> String {
        let out = output.map_or_else(|| self.fresh(&op.to_lowercase()), str::to_string);
        self.node_n(op, inputs, attributes, vec![out]).remove(0)
    }

    /// Node `op` with several outputs.
    fn node_n(
        &mut self,
        op: &str,
        inputs: &[&str],
        attributes: Vec<AttributeProto>,
        outputs: Vec<String>,
    ) -> Vec<String> {
        let name = self.fresh(op);
        self.nodes.push(NodeProto {
            op_type: op.to_string(),
            name,
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.clone(),
            attribute: attributes,
            ..Default::default()
        });
        outputs
    }

    fn binary(&mut self, op: &str, a: &str, b: &str) -> String {
        self.node(op, &[a, b], vec![], None)
    }

    /// `x W^T + b` for a 2-d `x` and a candle linear layer's weight `[out, in]` and bias `[out]`.
    fn linear(&mut self, x: &str, prefix: &str, vars: &Vars, output: Option<&str>) -> anyhow::Result<String> {
        let (w, w_dims) = vars.get(&format!("{prefix}.weight"))?;
        let (b, b_dims) = vars.get(&format!("{prefix}.bias"))?;
        let w = self.constant(&format!("{prefix}.weight"), &w_dims, w);
        let b = self.constant(&format!("{prefix}.bias"), &b_dims, b);
        Ok(self.node("Gemm", &[x, &w, &b], vec![int_attr("transB", 1)], output))
    }

    /// `x W^T + b` for `x` of any rank (`MatMul` with the transposed weight, then `Add`).
    fn linear_nd(&mut self, x: &str, prefix: &str, vars: &Vars) -> anyhow::Result<String> {
        let (w, w_dims) = vars.get(&format!("{prefix}.weight"))?;
        let (b, b_dims) = vars.get(&format!("{prefix}.bias"))?;
        let (out, inp) = (w_dims[0], w_dims[1]);
        let wt: Vec<f32> = (0..inp * out).map(|k| w[(k % out) * inp + k / out]).collect();
        let wt = self.constant(&format!("{prefix}.weight_t"), &[inp, out], wt);
        let b = self.constant(&format!("{prefix}.bias"), &b_dims, b);
        let y = self.binary("MatMul", x, &wt);
        Ok(self.binary("Add", &y, &b))
    }

    /// A `policy::mlp::MlpStack` of `layers` linear layers under `prefix` (`prefix.0`, ...) with
    /// ELU between them; `nd` for inputs of rank above 2.
    fn mlp(
        &mut self,
        x: &str,
        prefix: &str,
        layers: usize,
        vars: &Vars,
        nd: bool,
        output: Option<&str>,
    ) -> anyhow::Result<String> {
        let mut h = x.to_string();
        for i in 0..layers {
            let last = i + 1 == layers;
            let name = format!("{prefix}.{i}");
            h = if nd {
                self.linear_nd(&h, &name, vars)?
            } else {
                self.linear(&h, &name, vars, if last { output } else { None })?
            };
            if !last {
                h = self.node("Elu", &[&h], vec![float_attr("alpha", 1.0)], None);
            }
        }
        Ok(h)
    }

    /// Layer norm over the last axis (biased variance, eps 1e-5), as `policy::ops::layer_norm`.
    fn layer_norm(&mut self, x: &str, prefix: &str, vars: &Vars) -> anyhow::Result<String> {
        let (g, g_dims) = vars.get(&format!("{prefix}.weight"))?;
        let (b, b_dims) = vars.get(&format!("{prefix}.bias"))?;
        let last = vec![ints_attr("axes", &[-1]), int_attr("keepdims", 1)];
        let mean = self.node("ReduceMean", &[x], last.clone(), None);
        let centred = self.binary("Sub", x, &mean);
        let sq = self.binary("Mul", &centred, &centred);
        let var = self.node("ReduceMean", &[&sq], last, None);
        let eps = self.scalar(1e-5);
        let var_eps = self.binary("Add", &var, &eps);
        let std = self.node("Sqrt", &[&var_eps], vec![], None);
        let normed = self.binary("Div", &centred, &std);
        let g = self.constant(&format!("{prefix}.weight"), &g_dims, g);
        let b = self.constant(&format!("{prefix}.bias"), &b_dims, b);
        let scaled = self.binary("Mul", &normed, &g);
        Ok(self.binary("Add", &scaled, &b))
    }

    /// GELU in its tanh form, as `policy::ops::gelu`: 0.5 x (1 + tanh(k (x + c x^3))).
    fn gelu(&mut self, x: &str) -> String {
        let (k, c, half, one) = (
            self.scalar(0.797_884_6),
            self.scalar(0.044_715),
            self.scalar(0.5),
            self.scalar(1.0),
        );
        let x2 = self.binary("Mul", x, x);
        let x3 = self.binary("Mul", &x2, x);
        let cx3 = self.binary("Mul", &x3, &c);
        let inner = self.binary("Add", x, &cx3);
        let scaled = self.binary("Mul", &inner, &k);
        let t = self.node("Tanh", &[&scaled], vec![], None);
        let one_t = self.binary("Add", &t, &one);
        let half_x = self.binary("Mul", x, &half);
        self.binary("Mul", &half_x, &one_t)
    }
}

fn int_attr(name: &str, value: i64) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        r#type: attribute_proto::AttributeType::Int as i32,
        i: value,
        ..Default::default()
    }
}

fn ints_attr(name: &str, values: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        r#type: attribute_proto::AttributeType::Ints as i32,
        ints: values.to_vec(),
        ..Default::default()
    }
}

fn float_attr(name: &str, value: f32) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        r#type: attribute_proto::AttributeType::Float as i32,
        f: value,
        ..Default::default()
    }
}

/// The model's variables by name: values (row-major) and dimensions.
struct Vars(HashMap<String, (Vec<f32>, Vec<usize>)>);

impl Vars {
    fn of(model: &ActorCritic) -> anyhow::Result<Self> {
        let mut map = HashMap::new();
        for (name, var) in model.named_vars() {
            let t = var.as_tensor();
            map.insert(name, (t.flatten_all()?.to_vec1::<f32>()?, t.dims().to_vec()));
        }
        Ok(Self(map))
    }

    fn get(&self, name: &str) -> anyhow::Result<(Vec<f32>, Vec<usize>)> {
        self.0
            .get(name)
            .cloned()
            .with_context(|| format!("the model has no tensor `{name}`"))
    }
}

/// A float tensor's type: a symbolic batch dimension, then fixed dimensions.
fn batch_by(name: &str, dims: &[usize]) -> ValueInfoProto {
    let dim = |value| tensor_shape_proto::Dimension {
        value: Some(value),
        ..Default::default()
    };
    let batch = dim(tensor_shape_proto::dimension::Value::DimParam("batch".into()));
    let fixed = dims
        .iter()
        .map(|&d| dim(tensor_shape_proto::dimension::Value::DimValue(d as i64)));
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: tensor_proto::DataType::Float as i32,
                shape: Some(TensorShapeProto {
                    dim: std::iter::once(batch).chain(fixed).collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The normalized observation `(x - mean) * scale` of input `x` (last axis the observation),
/// with the normalizer's own arithmetic (`scale = 1 / (std + eps)`).
fn normalize(b: &mut Builder, normalizer: &ObsNormalizer, x: &str) -> String {
    let d = normalizer.dim();
    let mean: Vec<f32> = normalizer.mean.iter().map(|&m| m as f32).collect();
    let scale: Vec<f32> = normalizer
        .variance()
        .iter()
        .map(|&v| (1.0 / (v.sqrt() + policy::normalizer::STD_EPS)) as f32)
        .collect();
    let mean = b.constant("normalizer.mean", &[d], mean);
    let scale = b.constant("normalizer.scale", &[d], scale);
    let centred = b.binary("Sub", x, &mean);
    b.binary("Mul", &centred, &scale)
}

/// A graph's interface: its inputs and outputs.
struct Interface {
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
}

/// The MLP: the actor stack over the normalized observation.
fn mlp_graph(b: &mut Builder, model: &ActorCritic, vars: &Vars, norm: &ObsNormalizer) -> anyhow::Result<Interface> {
    let cfg = model.config();
    let x = normalize(b, norm, INPUT_OBS);
    b.mlp(&x, "actor", cfg.hidden.len() + 1, vars, false, Some(OUTPUT_ACTION_MEAN))?;
    Ok(Interface {
        inputs: vec![batch_by(INPUT_OBS, &[cfg.obs_dim])],
        outputs: vec![batch_by(OUTPUT_ACTION_MEAN, &[cfg.act_dim])],
    })
}

/// One LSTM step: the embedding of `[normalized o_t ; a_{t-1}]`, the cell, and the actor head
/// over the new hidden state.
fn lstm_graph(b: &mut Builder, model: &ActorCritic, vars: &Vars, norm: &ObsNormalizer) -> anyhow::Result<Interface> {
    let cfg = model.config();
    let h = cfg.d_model;
    let o = normalize(b, norm, INPUT_OBS);
    let input = b.node("Concat", &[&o, INPUT_PREV_ACTION], vec![int_attr("axis", 1)], None);
    let embedded = b.linear(&input, "embed", vars, None)?;
    let x = b.node("Elu", &[&embedded], vec![float_attr("alpha", 1.0)], None);
    // Gates: x W_ih^T + (b_ih + b_hh) + h W_hh^T, `[batch, 4H]` in the order i, f, g, o.
    let (w_ih, w_ih_dims) = vars.get("lstm.weight_ih_l0")?;
    let (w_hh, w_hh_dims) = vars.get("lstm.weight_hh_l0")?;
    let (b_ih, _) = vars.get("lstm.bias_ih_l0")?;
    let (b_hh, _) = vars.get("lstm.bias_hh_l0")?;
    let bias: Vec<f32> = b_ih.iter().zip(&b_hh).map(|(a, c)| a + c).collect();
    let w_ih = b.constant("lstm.weight_ih_l0", &w_ih_dims, w_ih);
    let w_hh = b.constant("lstm.weight_hh_l0", &w_hh_dims, w_hh);
    let bias = b.constant("lstm.bias", &[4 * h], bias);
    let from_x = b.node("Gemm", &[&x, &w_ih, &bias], vec![int_attr("transB", 1)], None);
    let from_h = b.node("Gemm", &[INPUT_H, &w_hh], vec![int_attr("transB", 1)], None);
    let gates = b.binary("Add", &from_x, &from_h);
    let split = b.ints(&[4], vec![h as i64; 4]);
    let names: Vec<String> = ["gate_i", "gate_f", "gate_g", "gate_o"]
        .iter()
        .map(|n| b.fresh(n))
        .collect();
    let g = b.node_n("Split", &[&gates, &split], vec![int_attr("axis", 1)], names);
    let i = b.node("Sigmoid", &[&g[0]], vec![], None);
    let f = b.node("Sigmoid", &[&g[1]], vec![], None);
    let cand = b.node("Tanh", &[&g[2]], vec![], None);
    let out_gate = b.node("Sigmoid", &[&g[3]], vec![], None);
    let kept = b.binary("Mul", &f, INPUT_C);
    let added = b.binary("Mul", &i, &cand);
    b.node("Add", &[&kept, &added], vec![], Some(OUTPUT_C));
    let tanh_c = b.node("Tanh", &[OUTPUT_C], vec![], None);
    b.node("Mul", &[&out_gate, &tanh_c], vec![], Some(OUTPUT_H));
    // The heads read h_t, or [o_t ; h_t] (`obs_pooled`).
    let head_in = if cfg.head_input().reads_obs() {
        b.node("Concat", &[&o, OUTPUT_H], vec![int_attr("axis", 1)], None)
    } else {
        OUTPUT_H.to_string()
    };
    let head_depth = cfg.head_hidden_sizes().len() + 1;
    b.mlp(&head_in, "actor", head_depth, vars, false, Some(OUTPUT_ACTION_MEAN))?;
    Ok(Interface {
        inputs: vec![
            batch_by(INPUT_OBS, &[cfg.obs_dim]),
            batch_by(INPUT_PREV_ACTION, &[cfg.act_dim]),
            batch_by(INPUT_H, &[h]),
            batch_by(INPUT_C, &[h]),
        ],
        outputs: vec![
            batch_by(OUTPUT_ACTION_MEAN, &[cfg.act_dim]),
            batch_by(OUTPUT_H, &[h]),
            batch_by(OUTPUT_C, &[h]),
        ],
    })
}

/// One post-norm encoder layer (`policy::transformer::EncoderLayer`) over `x` `[batch, L, d]`
/// with the key bias `[batch, 1, 1, L]`.
fn encoder_layer(
    b: &mut Builder,
    x: &str,
    key_bias: &str,
    prefix: &str,
    model: &ActorCritic,
    vars: &Vars,
) -> anyhow::Result<String> {
    let cfg = model.config();
    let (l, d, heads) = (cfg.history_len, cfg.d_model, cfg.n_heads);
    let hd = d / heads;
    let qkv = b.linear_nd(x, &format!("{prefix}.qkv"), vars)?;
    let shape = b.ints(&[5], vec![0, l as i64, 3, heads as i64, hd as i64]);
    let qkv = b.binary("Reshape", &qkv, &shape);
    let qkv = b.node("Transpose", &[&qkv], vec![ints_attr("perm", &[2, 0, 3, 1, 4])], None);
    let pick = |b: &mut Builder, k: i64| {
        let index = b.ints(&[], vec![k]);
        b.node("Gather", &[&qkv, &index], vec![int_attr("axis", 0)], None)
    };
    let (q, k, v) = (pick(b, 0), pick(b, 1), pick(b, 2));
    let kt = b.node("Transpose", &[&k], vec![ints_attr("perm", &[0, 1, 3, 2])], None);
    let scores = b.binary("MatMul", &q, &kt);
    let root = b.scalar((hd as f32).sqrt());
    let scores = b.binary("Div", &scores, &root);
    let scores = b.binary("Add", &scores, key_bias);
    let attn = b.node("Softmax", &[&scores], vec![int_attr("axis", -1)], None);
    let ctx = b.binary("MatMul", &attn, &v);
    let ctx = b.node("Transpose", &[&ctx], vec![ints_attr("perm", &[0, 2, 1, 3])], None);
    let flat = b.ints(&[3], vec![0, l as i64, d as i64]);
    let ctx = b.binary("Reshape", &ctx, &flat);
    let projected = b.linear_nd(&ctx, &format!("{prefix}.out"), vars)?;
    let residual = b.binary("Add", x, &projected);
    let x = b.layer_norm(&residual, &format!("{prefix}.ln1"), vars)?;
    let ff = b.linear_nd(&x, &format!("{prefix}.ff1"), vars)?;
    let ff = b.gelu(&ff);
    let ff = b.linear_nd(&ff, &format!("{prefix}.ff2"), vars)?;
    let residual = b.binary("Add", &x, &ff);
    b.layer_norm(&residual, &format!("{prefix}.ln2"), vars)
}

/// The Transformer and DynaMITE: the history encoder, DynaMITE's latent, and the actor head
/// over what `PolicyConfig::head_input` names.
fn history_graph(b: &mut Builder, model: &ActorCritic, vars: &Vars, norm: &ObsNormalizer) -> anyhow::Result<Interface> {
    let cfg = model.config();
    let (l, d) = (cfg.history_len, cfg.d_model);
    let obs = normalize(b, norm, INPUT_OBS_HISTORY);
    let obs_tokens = b.mlp(&obs, "encoder.obs_embed", 2, vars, true, None)?;
    let act_tokens = b.mlp(INPUT_PREV_ACTION_HISTORY, "encoder.act_embed", 2, vars, true, None)?;
    let tokens = b.node("Concat", &[&obs_tokens, &act_tokens], vec![int_attr("axis", -1)], None);
    let x = b.linear_nd(&tokens, "encoder.proj", vars)?;
    let pe = policy::transformer::positions(l, d, &candle_core::Device::Cpu)?;
    let pe = b.constant("encoder.positions", &[l, d], pe.flatten_all()?.to_vec1::<f32>()?);
    let mut x = b.binary("Add", &x, &pe);
    // Key bias: 0 for valid keys, -1e9 for padding, `[batch, 1, 1, L]`.
    let one = b.scalar(1.0);
    let big = b.scalar(1e9);
    let off = b.binary("Sub", INPUT_MASK, &one);
    let bias = b.binary("Mul", &off, &big);
    let bias_shape = b.ints(&[4], vec![0, 1, 1, l as i64]);
    let key_bias = b.binary("Reshape", &bias, &bias_shape);
    for i in 0..cfg.n_layers {
        x = encoder_layer(b, &x, &key_bias, &format!("encoder.layer{i}"), model, vars)?;
    }
    // Masked mean over the tokens.
    let mask_shape = b.ints(&[3], vec![0, l as i64, 1]);
    let m = b.binary("Reshape", INPUT_MASK, &mask_shape);
    let masked = b.binary("Mul", &x, &m);
    let axis1 = b.ints(&[1], vec![1]);
    let summed = b.node("ReduceSum", &[&masked, &axis1], vec![int_attr("keepdims", 0)], None);
    let count = b.node("ReduceSum", &[&m, &axis1], vec![int_attr("keepdims", 0)], None);
    let pooled = b.binary("Div", &summed, &count);
    let mut outputs = vec![batch_by(OUTPUT_ACTION_MEAN, &[cfg.act_dim])];
    let latent = if cfg.kind == ModelKind::Dynamite {
        let n_heads = match cfg.latent {
            LatentKind::Factorized => cfg.factor_latent_dims.len(),
            LatentKind::Single => 1,
        };
        let zs = (0..n_heads)
            .map(|i| {
                let z = b.mlp(&pooled, &format!("latent.latent{i}"), 2, vars, false, None)?;
                Ok(b.node("Tanh", &[&z], vec![], None))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let zs: Vec<&str> = zs.iter().map(String::as_str).collect();
        b.node("Concat", &zs, vec![int_attr("axis", 1)], Some(OUTPUT_LATENT));
        outputs.push(batch_by(OUTPUT_LATENT, &[cfg.latent_dim()]));
        Some(OUTPUT_LATENT.to_string())
    } else {
        None
    };
    // The heads' input, in the order o_t, h, z.
    let heads = cfg.head_input();
    let mut parts = Vec::new();
    if heads.reads_obs() {
        let newest = b.ints(&[], vec![l as i64 - 1]);
        parts.push(b.node("Gather", &[&obs, &newest], vec![int_attr("axis", 1)], None));
    }
    if heads.reads_pooled() {
        parts.push(pooled);
    }
    if heads.reads_latent() {
        parts.push(latent.context("the heads read a latent this model lacks")?);
    }
    let head_in = if parts.len() == 1 {
        parts.remove(0)
    } else {
        let parts: Vec<&str> = parts.iter().map(String::as_str).collect();
        b.node("Concat", &parts, vec![int_attr("axis", 1)], None)
    };
    let head_depth = cfg.head_hidden_sizes().len() + 1;
    b.mlp(&head_in, "actor", head_depth, vars, false, Some(OUTPUT_ACTION_MEAN))?;
    Ok(Interface {
        inputs: vec![
            batch_by(INPUT_OBS_HISTORY, &[l, cfg.obs_dim]),
            batch_by(INPUT_PREV_ACTION_HISTORY, &[l, cfg.act_dim]),
            batch_by(INPUT_MASK, &[l]),
        ],
        outputs,
    })
}

/// The ONNX model of `model` with `normalizer` folded in: raw observations (and, per kind, the
/// recurrent state or the history window) in, action means out.
pub fn policy_graph(model: &ActorCritic, normalizer: &ObsNormalizer, doc: &str) -> anyhow::Result<ModelProto> {
    let vars = Vars::of(model)?;
    let mut b = Builder::default();
    let io = match model.config().kind {
        ModelKind::Mlp => mlp_graph(&mut b, model, &vars, normalizer)?,
        ModelKind::Lstm => lstm_graph(&mut b, model, &vars, normalizer)?,
        ModelKind::Transformer | ModelKind::Dynamite => history_graph(&mut b, model, &vars, normalizer)?,
    };
    let graph = GraphProto {
        name: "dynamite_policy".into(),
        node: b.nodes,
        initializer: b.initializers,
        input: io.inputs,
        output: io.outputs,
        doc_string: doc.to_string(),
        ..Default::default()
    };
    Ok(ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "dynamite".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        ..Default::default()
    })
}

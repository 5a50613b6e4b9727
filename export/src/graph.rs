//! ONNX graphs of the policies, built from ONNX's own message types (`crate::onnx`).
//!
//! Opset 13, IR version 8: within what maintained runtimes (tract, onnxruntime) are tested on.
//! The observation normalizer is folded into the graph, so that a deploy loop feeds the raw
//! observation and reads the action mean.

use std::collections::HashMap;

use anyhow::Context;
use policy::{ActorCritic, ModelKind, ObsNormalizer};

use crate::onnx::{
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto, TensorShapeProto, TypeProto,
    ValueInfoProto, attribute_proto, tensor_proto, tensor_shape_proto, type_proto,
};

/// The operator set the graphs use.
pub const OPSET: i64 = 13;
/// The ONNX IR version of the files.
pub const IR_VERSION: i64 = 8;
/// The graph's input: raw observations `[batch, obs_dim]`.
pub const INPUT_OBS: &str = "obs";
/// The graph's output: action means `[batch, act_dim]`, before the deploy loop's clip.
pub const OUTPUT_ACTION_MEAN: &str = "action_mean";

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

    /// Node `op` over `inputs`, writing `output` (or a fresh name); returns the output's name.
    fn node(&mut self, op: &str, inputs: &[&str], attributes: Vec<AttributeProto>, output: Option<&str>) -> String {
        let out = output.map_or_else(|| self.fresh(&op.to_lowercase()), str::to_string);
        let name = self.fresh(op);
        self.nodes.push(NodeProto {
            op_type: op.to_string(),
            name,
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            attribute: attributes,
            ..Default::default()
        });
        out
    }

    /// `x W^T + b` for a candle linear layer's weight `[out, in]` and bias `[out]`.
    fn linear(&mut self, x: &str, prefix: &str, vars: &Vars, output: Option<&str>) -> anyhow::Result<String> {
        let (w, w_dims) = vars.get(&format!("{prefix}.weight"))?;
        let (b, b_dims) = vars.get(&format!("{prefix}.bias"))?;
        let w = self.constant(&format!("{prefix}.weight"), &w_dims, w);
        let b = self.constant(&format!("{prefix}.bias"), &b_dims, b);
        Ok(self.node("Gemm", &[x, &w, &b], vec![int_attr("transB", 1)], output))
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

/// A float tensor's type with a symbolic batch dimension and fixed feature dimension.
fn batch_by(name: &str, features: usize) -> ValueInfoProto {
    let dim = |value| tensor_shape_proto::Dimension {
        value: Some(value),
        ..Default::default()
    };
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: tensor_proto::DataType::Float as i32,
                shape: Some(TensorShapeProto {
                    dim: vec![
                        dim(tensor_shape_proto::dimension::Value::DimParam("batch".into())),
                        dim(tensor_shape_proto::dimension::Value::DimValue(features as i64)),
                    ],
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The normalized observation `(obs - mean) * scale`, with the normalizer's own arithmetic
/// (`scale = 1 / (std + eps)`), as the first nodes of the graph.
fn normalize(b: &mut Builder, normalizer: &ObsNormalizer) -> String {
    let d = normalizer.dim();
    let mean: Vec<f32> = normalizer.mean.iter().map(|&m| m as f32).collect();
    let scale: Vec<f32> = normalizer
        .variance()
        .iter()
        .map(|&v| (1.0 / (v.sqrt() + policy::normalizer::STD_EPS)) as f32)
        .collect();
    let mean = b.constant("normalizer.mean", &[d], mean);
    let scale = b.constant("normalizer.scale", &[d], scale);
    let centred = b.node("Sub", &[INPUT_OBS, &mean], vec![], None);
    b.node("Mul", &[&centred, &scale], vec![], None)
}

/// The MLP policy's action mean: the actor stack (linear layers with ELU between them) over the
/// normalized observation.
fn mlp_actor(b: &mut Builder, model: &ActorCritic, vars: &Vars, x: String) -> anyhow::Result<()> {
    let layers = model.config().hidden.len() + 1;
    let mut h = x;
    for i in 0..layers {
        let last = i + 1 == layers;
        h = b.linear(&h, &format!("actor.{i}"), vars, last.then_some(OUTPUT_ACTION_MEAN))?;
        if !last {
            h = b.node("Elu", &[&h], vec![float_attr("alpha", 1.0)], None);
        }
    }
    Ok(())
}

/// The ONNX model of `model` with `normalizer` folded in: raw observations in, action means out.
/// Only the MLP is built so far; the history and recurrent models are refused with an error.
pub fn policy_graph(model: &ActorCritic, normalizer: &ObsNormalizer, doc: &str) -> anyhow::Result<ModelProto> {
    let cfg = model.config();
    if cfg.kind != ModelKind::Mlp {
        anyhow::bail!(
            "ONNX export of {:?} models is not built yet: only the MLP exports so far",
            cfg.kind
        );
    }
    let vars = Vars::of(model)?;
    let mut b = Builder::default();
    let x = normalize(&mut b, normalizer);
    mlp_actor(&mut b, model, &vars, x)?;
    let graph = GraphProto {
        name: "dynamite_policy".into(),
        node: b.nodes,
        initializer: b.initializers,
        input: vec![batch_by(INPUT_OBS, cfg.obs_dim)],
        output: vec![batch_by(OUTPUT_ACTION_MEAN, cfg.act_dim)],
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

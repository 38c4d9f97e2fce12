//! Writing ONNX models from Rust.
//!
//! [`GraphBuilder`] assembles the few operators the project's networks need (Mul/Add for the
//! normalisation baked into every graph, Concat, Gemm, Relu, Tanh, Sigmoid, Sub; Exp, MatMul,
//! LogSoftmax and ReduceLogSumExp for the behaviour model's mixture density) and encodes a
//! standard `ModelProto` (IR version 8, default-domain opset 17) that ONNX Runtime and any other
//! ONNX consumer can load.

pub mod proto;

use prost::Message;
use proto::*;

/// A dense layer in the layout of `torch.nn.Linear` and candle: `weight` is `[outputs, inputs]`
/// row-major, so the ONNX Gemm uses `transB = 1`.
#[derive(Clone, Debug, PartialEq)]
pub struct DenseLayer {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub inputs: usize,
    pub outputs: usize,
}

/// A multilayer perceptron: ReLU after every layer but the last, whose output is left linear.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub layers: Vec<DenseLayer>,
}

impl Mlp {
    pub fn inputs(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inputs)
    }

    pub fn outputs(&self) -> usize {
        self.layers.last().map_or(0, |l| l.outputs)
    }
}

/// Per-feature affine map `x * scale + shift`, used for input normalisation inside the graphs.
#[derive(Clone, Debug, PartialEq)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

impl Affine {
    /// The standardisation `(x - mean) / std`, with a floor on `std` so constant features pass.
    pub fn standardise(mean: &[f32], std: &[f32]) -> Self {
        let scale: Vec<f32> = std.iter().map(|s| 1.0 / s.max(1e-6)).collect();
        let shift = mean.iter().zip(&scale).map(|(m, s)| -m * s).collect();
        Affine { scale, shift }
    }

    pub fn identity(dim: usize) -> Self {
        Affine { scale: vec![1.0; dim], shift: vec![0.0; dim] }
    }
}

/// Builds one ONNX graph node by node. Names of intermediate values are generated.
pub struct GraphBuilder {
    graph: GraphProto,
    counter: usize,
}

impl GraphBuilder {
    pub fn new(name: &str) -> Self {
        GraphBuilder {
            graph: GraphProto { name: name.to_string(), ..Default::default() },
            counter: 0,
        }
    }

    fn fresh(&mut self, stem: &str) -> String {
        self.counter += 1;
        format!("{stem}_{}", self.counter)
    }

    /// Declares a float input of shape `[N, width]` with a symbolic batch dimension.
    pub fn input(&mut self, name: &str, width: usize) -> String {
        self.graph.input.push(value_info(name, width));
        name.to_string()
    }

    /// Declares `value` as a float output of shape `[N, width]` under `name`.
    pub fn output(&mut self, value: &str, name: &str, width: usize) {
        self.node("Identity", &[value], name, vec![]);
        self.graph.output.push(value_info(name, width));
    }

    fn initializer(&mut self, stem: &str, dims: &[usize], data: &[f32]) -> String {
        let name = self.fresh(stem);
        self.graph.initializer.push(TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DATA_TYPE_FLOAT,
            // raw_data is little-endian IEEE 754, which is what ONNX specifies.
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            name: name.clone(),
            ..Default::default()
        });
        name
    }

    fn node(&mut self, op: &str, inputs: &[&str], output: &str, attribute: Vec<AttributeProto>) {
        let name = self.fresh(op);
        self.graph.node.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.to_string()],
            name,
            op_type: op.to_string(),
            attribute,
        });
    }

    fn unary(&mut self, op: &str, x: &str) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.node(op, &[x], &out, vec![]);
        out
    }

    pub fn relu(&mut self, x: &str) -> String {
        self.unary("Relu", x)
    }

    pub fn tanh(&mut self, x: &str) -> String {
        self.unary("Tanh", x)
    }

    pub fn sigmoid(&mut self, x: &str) -> String {
        self.unary("Sigmoid", x)
    }

    pub fn sub(&mut self, a: &str, b: &str) -> String {
        let out = self.fresh("sub");
        self.node("Sub", &[a, b], &out, vec![]);
        out
    }

    fn binary(&mut self, op: &str, a: &str, b: &str) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.node(op, &[a, b], &out, vec![]);
        out
    }

    pub fn add(&mut self, a: &str, b: &str) -> String {
        self.binary("Add", a, b)
    }

    pub fn mul(&mut self, a: &str, b: &str) -> String {
        self.binary("Mul", a, b)
    }

    pub fn exp(&mut self, x: &str) -> String {
        self.unary("Exp", x)
    }

    /// A float constant of the given shape (broadcast against the batch by the operators).
    pub fn constant(&mut self, dims: &[usize], data: &[f32]) -> String {
        self.initializer("constant", dims, data)
    }

    /// `x @ matrix` for a constant `[inputs, outputs]` row-major matrix (used to pick and to sum
    /// columns, which ONNX would otherwise need integer-typed Slice inputs for).
    pub fn matmul_constant(
        &mut self,
        x: &str,
        matrix: &[f32],
        inputs: usize,
        outputs: usize,
    ) -> String {
        let m = self.initializer("matrix", &[inputs, outputs], matrix);
        self.binary("MatMul", x, &m)
    }

    /// Log-softmax over the feature axis.
    pub fn log_softmax(&mut self, x: &str) -> String {
        let out = self.fresh("log_softmax");
        self.node("LogSoftmax", &[x], &out, vec![int_attribute("axis", 1)]);
        out
    }

    /// log(sum(exp(x))) over the feature axis, keeping it: `[N, k]` -> `[N, 1]` (opset 17 form,
    /// axes as an attribute).
    pub fn reduce_log_sum_exp(&mut self, x: &str) -> String {
        let out = self.fresh("log_sum_exp");
        let axes = AttributeProto {
            name: "axes".to_string(),
            ints: vec![1],
            r#type: attribute_type::INTS,
            ..Default::default()
        };
        self.node("ReduceLogSumExp", &[x], &out, vec![axes, int_attribute("keepdims", 1)]);
        out
    }

    /// `x * scale + shift`, broadcast over the batch.
    pub fn affine(&mut self, x: &str, affine: &Affine) -> String {
        let scale = self.initializer("scale", &[affine.scale.len()], &affine.scale);
        let shift = self.initializer("shift", &[affine.shift.len()], &affine.shift);
        let scaled = self.fresh("mul");
        self.node("Mul", &[x, &scale], &scaled, vec![]);
        let out = self.fresh("add");
        self.node("Add", &[&scaled, &shift], &out, vec![]);
        out
    }

    pub fn concat(&mut self, xs: &[&str]) -> String {
        let out = self.fresh("concat");
        self.node("Concat", xs, &out, vec![int_attribute("axis", 1)]);
        out
    }

    pub fn dense(&mut self, x: &str, layer: &DenseLayer) -> String {
        let weight = self.initializer("weight", &[layer.outputs, layer.inputs], &layer.weight);
        let bias = self.initializer("bias", &[layer.outputs], &layer.bias);
        let out = self.fresh("gemm");
        self.node("Gemm", &[x, &weight, &bias], &out, vec![int_attribute("transB", 1)]);
        out
    }

    pub fn mlp(&mut self, x: &str, mlp: &Mlp) -> String {
        let mut h = x.to_string();
        for (i, layer) in mlp.layers.iter().enumerate() {
            h = self.dense(&h, layer);
            if i + 1 < mlp.layers.len() {
                h = self.relu(&h);
            }
        }
        h
    }

    /// Wraps the graph into a model with `metadata_props`.
    pub fn finish(self, metadata: &[(&str, String)]) -> ModelProto {
        ModelProto {
            ir_version: 8,
            producer_name: "sapa-filter".to_string(),
            producer_version: env!("CARGO_PKG_VERSION").to_string(),
            doc_string: String::new(),
            graph: Some(self.graph),
            opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
            metadata_props: metadata
                .iter()
                .map(|(k, v)| StringStringEntryProto { key: k.to_string(), value: v.clone() })
                .collect(),
        }
    }
}

pub fn encode(model: &ModelProto) -> Vec<u8> {
    model.encode_to_vec()
}

fn int_attribute(name: &str, value: i64) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        i: value,
        r#type: attribute_type::INT,
        ..Default::default()
    }
}

fn value_info(name: &str, width: usize) -> ValueInfoProto {
    let dims = vec![
        Dimension { value: Some(dimension::Value::DimParam("N".to_string())) },
        Dimension { value: Some(dimension::Value::DimValue(width as i64)) },
    ];
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            tensor_type: Some(TypeProtoTensor {
                elem_type: DATA_TYPE_FLOAT,
                shape: Some(TensorShapeProto { dim: dims }),
            }),
        }),
    }
}

/// Scorer F: `obs`, `act` -> `score` in (0, 1).
pub fn scorer_graph(obs_norm: &Affine, act_norm: &Affine, mlp: &Mlp) -> ModelProto {
    let (obs_dim, act_dim) = (obs_norm.scale.len(), act_norm.scale.len());
    let mut g = GraphBuilder::new("sapa_scorer");
    let obs = g.input("obs", obs_dim);
    let act = g.input("act", act_dim);
    let obs_n = g.affine(&obs, obs_norm);
    let act_n = g.affine(&act, act_norm);
    let features = g.concat(&[&obs_n, &act_n]);
    let logit = g.mlp(&features, mlp);
    let score = g.sigmoid(&logit);
    g.output(&score, "score", 1);
    g.finish(&[
        ("sapa.kind", "scorer".to_string()),
        ("sapa.obs_dim", obs_dim.to_string()),
        ("sapa.act_dim", act_dim.to_string()),
    ])
}

/// CVAE decoder: `obs`, `value`, `z` -> `act` inside the action bounds.
/// The last layer's output goes through tanh and is rescaled to `[low, high]`.
pub fn generator_graph(
    obs_norm: &Affine,
    latent_dim: usize,
    low: &[f32],
    high: &[f32],
    mlp: &Mlp,
) -> ModelProto {
    let obs_dim = obs_norm.scale.len();
    let act_dim = low.len();
    let mut g = GraphBuilder::new("sapa_generator");
    let obs = g.input("obs", obs_dim);
    let value = g.input("value", 1);
    let z = g.input("z", latent_dim);
    let obs_n = g.affine(&obs, obs_norm);
    let features = g.concat(&[&obs_n, &value, &z]);
    let h = g.mlp(&features, mlp);
    let squashed = g.tanh(&h);
    let to_bounds = Affine {
        scale: low.iter().zip(high).map(|(l, h)| (h - l) / 2.0).collect(),
        shift: low.iter().zip(high).map(|(l, h)| (h + l) / 2.0).collect(),
    };
    let act = g.affine(&squashed, &to_bounds);
    g.output(&act, "act", act_dim);
    g.finish(&[
        ("sapa.kind", "generator".to_string()),
        ("sapa.obs_dim", obs_dim.to_string()),
        ("sapa.act_dim", act_dim.to_string()),
        ("sapa.latent_dim", latent_dim.to_string()),
    ])
}

/// Critic (baselines only): `obs`, `act` -> `advantage` = Q(s,a) - V(s), and `q`.
pub fn critic_graph(obs_norm: &Affine, act_norm: &Affine, q: &Mlp, v: &Mlp) -> ModelProto {
    let (obs_dim, act_dim) = (obs_norm.scale.len(), act_norm.scale.len());
    let mut g = GraphBuilder::new("sapa_critic");
    let obs = g.input("obs", obs_dim);
    let act = g.input("act", act_dim);
    let obs_n = g.affine(&obs, obs_norm);
    let act_n = g.affine(&act, act_norm);
    let features = g.concat(&[&obs_n, &act_n]);
    let q_value = g.mlp(&features, q);
    let v_value = g.mlp(&obs_n, v);
    let advantage = g.sub(&q_value, &v_value);
    g.output(&advantage, "advantage", 1);
    g.output(&q_value, "q", 1);
    g.finish(&[
        ("sapa.kind", "critic".to_string()),
        ("sapa.obs_dim", obs_dim.to_string()),
        ("sapa.act_dim", act_dim.to_string()),
    ])
}

/// The shape of a mixture density network's output layer: `components` mixture logits, then
/// `components * act_dim` means, then as many raw log standard deviations.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MixtureShape {
    pub components: usize,
    pub act_dim: usize,
    /// Range the raw log standard deviations are squashed into (tanh), in standardised units.
    pub log_std_min: f32,
    pub log_std_max: f32,
}

impl MixtureShape {
    pub fn outputs(&self) -> usize {
        self.components * (1 + 2 * self.act_dim)
    }
}

/// Behaviour model (docs/attack.md): `obs`, `act` -> `log_prob` = log p(act | obs) under a Gaussian
/// mixture whose weights, means and scales an MLP computes from the standardised state. The
/// density is of the raw action (the standardisation's Jacobian is included).
pub fn behaviour_graph(
    obs_norm: &Affine,
    act_norm: &Affine,
    mlp: &Mlp,
    shape: MixtureShape,
) -> ModelProto {
    let (obs_dim, act_dim) = (obs_norm.scale.len(), act_norm.scale.len());
    let (m, a) = (shape.components, shape.act_dim);
    let width = shape.outputs();
    let mut g = GraphBuilder::new("sapa_behaviour");
    let obs = g.input("obs", obs_dim);
    let act = g.input("act", act_dim);
    let obs_n = g.affine(&obs, obs_norm);
    let act_n = g.affine(&act, act_norm);
    let out = g.mlp(&obs_n, mlp);
    // Column pickers: the output layer's three parts by multiplication with 0/1 matrices.
    let pick = |first: usize, count: usize| -> Vec<f32> {
        let mut matrix = vec![0f32; width * count];
        for c in 0..count {
            matrix[(first + c) * count + c] = 1.0;
        }
        matrix
    };
    let logits = g.matmul_constant(&out, &pick(0, m), width, m);
    let means = g.matmul_constant(&out, &pick(m, m * a), width, m * a);
    let raw = g.matmul_constant(&out, &pick(m + m * a, m * a), width, m * a);
    let squashed = g.tanh(&raw);
    let half_range = (shape.log_std_max - shape.log_std_min) / 2.0;
    let log_std = g.affine(
        &squashed,
        &Affine {
            scale: vec![half_range; m * a],
            shift: vec![shape.log_std_min + half_range; m * a],
        },
    );
    // z = (a - mu) * exp(-log_std), per component and dimension.
    let tiled = g.concat(&vec![act_n.as_str(); m]);
    let diff = g.sub(&tiled, &means);
    let minus_one = g.constant(&[1], &[-1.0]);
    let neg_log_std = g.mul(&log_std, &minus_one);
    let inv_std = g.exp(&neg_log_std);
    let z = g.mul(&diff, &inv_std);
    let z2 = g.mul(&z, &z);
    let minus_half = g.constant(&[1], &[-0.5]);
    let half_z2 = g.mul(&z2, &minus_half);
    let per_dim = g.sub(&half_z2, &log_std);
    // Sum each component's dimensions: a block matrix [m * a, m].
    let mut blocks = vec![0f32; m * a * m];
    for c in 0..m {
        for j in 0..a {
            blocks[(c * a + j) * m + c] = 1.0;
        }
    }
    let per_component = g.matmul_constant(&per_dim, &blocks, m * a, m);
    let weights = g.log_softmax(&logits);
    let joint = g.add(&per_component, &weights);
    let mixture = g.reduce_log_sum_exp(&joint);
    // Constants: -a/2 log(2 pi) and the Jacobian sum_j log |scale_j| of the standardisation.
    let jacobian: f32 = act_norm.scale.iter().map(|s| s.abs().ln()).sum();
    let offset = g.constant(&[1], &[jacobian - 0.5 * a as f32 * (2.0 * std::f32::consts::PI).ln()]);
    let log_prob = g.add(&mixture, &offset);
    g.output(&log_prob, "log_prob", 1);
    g.finish(&[
        ("sapa.kind", "behaviour".to_string()),
        ("sapa.obs_dim", obs_dim.to_string()),
        ("sapa.act_dim", act_dim.to_string()),
        ("sapa.components", m.to_string()),
    ])
}

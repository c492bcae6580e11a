//! The int8 blob as a standard ONNX graph (`handcount export-onnx`), so
//! users can open it in their tools and run it in ONNX Runtime or tract.
//!
//! A QDQ graph (opset 13): activations are `uint8` in the core's u8 form
//! (`u = q + 128`, zero point `zp + 128`), weights `int8` symmetric per
//! output channel, biases `int32` at `s_in * s_w[c]`, each through
//! `DequantizeLinear`, around float `Conv`, `GlobalAveragePool` and `Gemm`
//! (the spatial head's flatten: a `Transpose` to channels innermost and a
//! `Reshape`), each output through `QuantizeLinear`: the pattern ONNX Runtime fuses
//! into QLinearConv / QGemm. The per-channel weight scales are the ones the
//! blob implies, `s_w[c] = M[c] * s_out / s_in` (a shortcut's from its
//! multiplier to the main accumulator's scale). The input is the four raw
//! RGB8 views, `uint8 [4, side, side, 3]` in capture order, tiled 2x2 in the
//! graph; the output the logits, `float [1, classes]` (the core's i32 logits
//! times the last layer's output scale).
//!
//! Where the graph differs from the core (so its logits are close, not bit
//! for bit): float accumulation and ONNX's rounding (half to even, the core
//! half up); a block's second conv and its shortcut are two float convs
//! added before the block's `QuantizeLinear` (the core adds the shortcut's
//! rescaled accumulator; no int8 tensor between, the same here); the
//! Fourier stage (steps 1-6 of the contract) is float ONNX ops, the DFT one
//! `MatMul` with a `[128, 256]` cos | sin matrix over all bins.
//!
//! The ONNX messages are the subset of `onnx.proto` this needs, declared
//! with prost (field numbers from onnx.proto3, IR version 7).

use super::net::{Kind, QuantLayer, QuantNet};
use prost::Message;

/// The ONNX messages used, with onnx.proto3's field numbers.
#[allow(clippy::doc_markdown)]
pub mod proto {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ModelProto {
        #[prost(int64, tag = "1")]
        pub ir_version: i64,
        #[prost(message, repeated, tag = "8")]
        pub opset_import: Vec<OperatorSetIdProto>,
        #[prost(string, tag = "2")]
        pub producer_name: String,
        #[prost(string, tag = "3")]
        pub producer_version: String,
        #[prost(string, tag = "6")]
        pub doc_string: String,
        #[prost(message, optional, tag = "7")]
        pub graph: Option<GraphProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct OperatorSetIdProto {
        #[prost(string, tag = "1")]
        pub domain: String,
        #[prost(int64, tag = "2")]
        pub version: i64,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct GraphProto {
        #[prost(message, repeated, tag = "1")]
        pub node: Vec<NodeProto>,
        #[prost(string, tag = "2")]
        pub name: String,
        #[prost(message, repeated, tag = "5")]
        pub initializer: Vec<TensorProto>,
        #[prost(message, repeated, tag = "11")]
        pub input: Vec<ValueInfoProto>,
        #[prost(message, repeated, tag = "12")]
        pub output: Vec<ValueInfoProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct NodeProto {
        #[prost(string, repeated, tag = "1")]
        pub input: Vec<String>,
        #[prost(string, repeated, tag = "2")]
        pub output: Vec<String>,
        #[prost(string, tag = "3")]
        pub name: String,
        #[prost(string, tag = "4")]
        pub op_type: String,
        #[prost(message, repeated, tag = "5")]
        pub attribute: Vec<AttributeProto>,
    }

    /// `type`: 1 float, 2 int, 7 ints (AttributeProto.AttributeType).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct AttributeProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(int32, tag = "20")]
        pub r#type: i32,
        #[prost(float, tag = "2")]
        pub f: f32,
        #[prost(int64, tag = "3")]
        pub i: i64,
        #[prost(int64, repeated, tag = "8")]
        pub ints: Vec<i64>,
    }

    /// `data_type`: 1 float, 2 uint8, 3 int8, 6 int32, 7 int64
    /// (TensorProto.DataType); the values little-endian in `raw_data`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorProto {
        #[prost(int64, repeated, tag = "1")]
        pub dims: Vec<i64>,
        #[prost(int32, tag = "2")]
        pub data_type: i32,
        #[prost(string, tag = "8")]
        pub name: String,
        #[prost(bytes = "vec", tag = "9")]
        pub raw_data: Vec<u8>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ValueInfoProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(message, optional, tag = "2")]
        pub r#type: Option<TypeProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TypeProto {
        #[prost(message, optional, tag = "1")]
        pub tensor_type: Option<TensorTypeProto>,
    }

    /// TypeProto.Tensor.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorTypeProto {
        #[prost(int32, tag = "1")]
        pub elem_type: i32,
        #[prost(message, optional, tag = "2")]
        pub shape: Option<TensorShapeProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorShapeProto {
        #[prost(message, repeated, tag = "1")]
        pub dim: Vec<Dimension>,
    }

    /// TensorShapeProto.Dimension (`dim_value` only).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Dimension {
        #[prost(int64, tag = "1")]
        pub dim_value: i64,
    }
}

use proto::*;

const FLOAT: i32 = 1;
const UINT8: i32 = 2;
const INT8: i32 = 3;
const INT32: i32 = 6;
const INT64: i32 = 7;
/// The ONNX operator set the graph is written for.
pub const OPSET: i64 = 13;

/// A graph under construction: nodes and initializers with unique names.
#[derive(Default)]
struct Graph {
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
    n: usize,
}

/// A node attribute.
enum Attr {
    Int(i64),
    Ints(Vec<i64>),
}

impl Graph {
    fn name(&mut self, base: &str) -> String {
        self.n += 1;
        format!("{base}_{}", self.n)
    }

    fn tensor(&mut self, base: &str, data_type: i32, dims: &[usize], raw_data: Vec<u8>) -> String {
        let name = self.name(base);
        let dims = dims.iter().map(|&d| d as i64).collect();
        self.inits.push(TensorProto { dims, data_type, name: name.clone(), raw_data });
        name
    }

    fn f32s(&mut self, base: &str, dims: &[usize], v: &[f32]) -> String {
        self.tensor(base, FLOAT, dims, v.iter().flat_map(|x| x.to_le_bytes()).collect())
    }

    fn scalar(&mut self, v: f32) -> String {
        self.f32s("c", &[], &[v])
    }

    fn i64s(&mut self, v: &[i64]) -> String {
        self.tensor("shape", INT64, &[v.len()], v.iter().flat_map(|x| x.to_le_bytes()).collect())
    }

    fn op(&mut self, op_type: &str, inputs: &[&str], attrs: &[(&str, Attr)]) -> String {
        let out = self.name(&op_type.to_lowercase());
        let attribute = attrs
            .iter()
            .map(|(name, a)| match a {
                Attr::Int(i) => AttributeProto { name: name.to_string(), r#type: 2, i: *i, ..Default::default() },
                Attr::Ints(v) => {
                    AttributeProto { name: name.to_string(), r#type: 7, ints: v.clone(), ..Default::default() }
                }
            })
            .collect();
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            name: out.clone(),
            op_type: op_type.into(),
            attribute,
        });
        out
    }

    /// `DequantizeLinear` of a u8-form activation (`scale`, i8 zero point `zp`).
    fn dq(&mut self, x: &str, scale: f32, zp: i32) -> String {
        let (s, z) = (self.scalar(scale), self.tensor("zp", UINT8, &[], vec![(zp + 128) as u8]));
        self.op("DequantizeLinear", &[x, &s, &z], &[])
    }

    /// `QuantizeLinear` to a u8-form activation.
    fn q(&mut self, y: &str, scale: f32, zp: i32) -> String {
        let (s, z) = (self.scalar(scale), self.tensor("zp", UINT8, &[], vec![(zp + 128) as u8]));
        self.op("QuantizeLinear", &[y, &s, &z], &[])
    }
}

/// `M = m * 2^-n` as f64.
fn multiplier((m, n): (i32, u8)) -> f64 {
    m as f64 * 2f64.powi(-(n as i32))
}

/// A layer's weights and bias as float tensors through `DequantizeLinear`
/// (int8 per channel, axis 0; int32 bias at `s_in * s_w`), in `dims` order.
fn weights(g: &mut Graph, l: &QuantLayer, s_in: f32, s_w: &[f32], dims: &[usize], w: Vec<u8>) -> (String, String) {
    let wq = g.tensor("w", INT8, dims, w);
    let ws = g.f32s("w_scale", &[l.c_out], s_w);
    let wz = g.tensor("w_zp", INT8, &[l.c_out], vec![0; l.c_out]);
    let w = g.op("DequantizeLinear", &[&wq, &ws, &wz], &[("axis", Attr::Int(0))]);
    let bq = g.tensor("b", INT32, &[l.c_out], l.bias.iter().flat_map(|b| b.to_le_bytes()).collect());
    let bs: Vec<f32> = s_w.iter().map(|&s| s_in * s).collect();
    let bs = g.f32s("b_scale", &[l.c_out], &bs);
    let bz = g.tensor("b_zp", INT32, &[l.c_out], vec![0; 4 * l.c_out]);
    let b = g.op("DequantizeLinear", &[&bq, &bs, &bz], &[("axis", Attr::Int(0))]);
    (w, b)
}

/// Float conv of a u8-form input `x` (scale `s_in`, zero point `l.zp_in`).
fn conv(g: &mut Graph, x: &str, l: &QuantLayer, s_in: f32, s_w: &[f32]) -> String {
    // Blob [c_out][ky][kx][c_in] -> ONNX [c_out][c_in][ky][kx].
    let (k, ci) = (l.k, l.c_in);
    let mut w = vec![0u8; l.weights.len()];
    for co in 0..l.c_out {
        for y in 0..k {
            for xx in 0..k {
                for c in 0..ci {
                    w[((co * ci + c) * k + y) * k + xx] = l.weights[((co * k + y) * k + xx) * ci + c] as u8;
                }
            }
        }
    }
    let (wt, b) = weights(g, l, s_in, s_w, &[l.c_out, ci, k, k], w);
    let xf = g.dq(x, s_in, l.zp_in);
    let p = (k / 2) as i64;
    g.op(
        "Conv",
        &[&xf, &wt, &b],
        &[
            ("kernel_shape", Attr::Ints(vec![k as i64; 2])),
            ("strides", Attr::Ints(vec![l.stride as i64; 2])),
            ("pads", Attr::Ints(vec![p; 4])),
        ],
    )
}

/// Float steps 2-5 of the contract: `z = unit(v)`, `F = |DFT(z)| / sqrt(128)`,
/// `unit(z + w1 F)`.
fn fourier_stage(g: &mut Graph, v: &str, w1: f32) -> String {
    const N: usize = handcount_core::fourier::N;
    let unit = |g: &mut Graph, x: &str| {
        let ss = g.op("ReduceSumSquare", &[x], &[("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(1))]);
        let norm = g.op("Sqrt", &[&ss], &[]);
        let floor = g.scalar(1e-12);
        let norm = g.op("Max", &[&norm, &floor], &[]);
        g.op("Div", &[x, &norm], &[])
    };
    let z = unit(g, v);
    let mut dft = vec![0f32; N * 2 * N];
    for i in 0..N {
        for k in 0..N {
            let angle = 2.0 * std::f64::consts::PI * ((i * k) % N) as f64 / N as f64;
            dft[i * 2 * N + k] = angle.cos() as f32;
            dft[i * 2 * N + N + k] = angle.sin() as f32;
        }
    }
    let dft = g.f32s("dft", &[N, 2 * N], &dft);
    let y = g.op("MatMul", &[&z, &dft], &[]);
    let sq = g.op("Mul", &[&y, &y], &[]);
    let shape = g.i64s(&[2, N as i64]);
    let sq = g.op("Reshape", &[&sq, &shape], &[]);
    // Opset 13: ReduceSum takes its axes as an input (ReduceSumSquare still as an attribute).
    let axes = g.i64s(&[0]);
    let sum = g.op("ReduceSum", &[&sq, &axes], &[("keepdims", Attr::Int(1))]);
    let mag = g.op("Sqrt", &[&sum], &[]);
    let root_n = g.scalar(11.313708);
    let f = g.op("Div", &[&mag, &root_n], &[]);
    let w = g.scalar(w1);
    let wf = g.op("Mul", &[&f, &w], &[]);
    let u = g.op("Add", &[&z, &wf], &[]);
    unit(g, &u)
}

/// Per output channel weight scales the blob implies: `s_w = M * s_out / s_in`
/// (a zero multiplier, a dead channel, gets a tiny positive scale).
fn weight_scales(l: &QuantLayer, s_in: f32) -> Vec<f32> {
    l.requant.iter().map(|&r| ((multiplier(r) * l.scale_out as f64 / s_in as f64) as f32).max(1e-30)).collect()
}

fn value_info(name: &str, elem_type: i32, dims: &[usize]) -> ValueInfoProto {
    let dim = dims.iter().map(|&d| Dimension { dim_value: d as i64 }).collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto { elem_type, shape: Some(TensorShapeProto { dim }) }),
        }),
    }
}

/// Name of the graph's input (`uint8 [4, side, side, 3]`, the raw views).
pub const INPUT: &str = "views";
/// Name of the graph's output (`float [1, classes]`).
pub const OUTPUT: &str = "logits";

/// Why a blob has no ONNX graph.
#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    #[error("the blob does not read: {0}")]
    Blob(#[from] super::blob::ReadError),
    #[error("the network has no final dense layer to give the logits")]
    NoLogits,
}

/// The ONNX model of `net` (see the module text).
pub fn model(net: &QuantNet) -> Result<ModelProto, OnnxError> {
    let mut g = Graph::default();
    let side = net.view_side;
    // Tile: [4, s, s, 3] -> [row, col, y, x, c] -> [row, y, col, x, c] -> NCHW [1, 3, 2s, 2s].
    let shape = g.i64s(&[2, 2, side as i64, side as i64, 3]);
    let t = g.op("Reshape", &[INPUT, &shape], &[]);
    let t = g.op("Transpose", &[&t], &[("perm", Attr::Ints(vec![0, 2, 1, 3, 4]))]);
    let shape = g.i64s(&[1, 2 * side as i64, 2 * side as i64, 3]);
    let t = g.op("Reshape", &[&t, &shape], &[]);
    let mut x = g.op("Transpose", &[&t], &[("perm", Attr::Ints(vec![0, 3, 1, 2]))]);
    let mut s_in = net.input_scale;
    // The block input a pending shortcut reads, with its scale.
    let mut block_in: Option<(String, f32, usize)> = None;
    let mut logits = None;
    for (i, l) in net.layers.iter().enumerate() {
        let last = i + 1 == net.layers.len();
        match l.kind {
            Kind::Shortcut => block_in = Some((x.clone(), s_in, i)),
            Kind::Conv => {
                let s_w = weight_scales(l, s_in);
                let mut y = conv(&mut g, &x, l, s_in, &s_w);
                // The block's second conv: the shortcut's float conv added.
                if let Some((bx, bs, j)) = block_in.take_if(|(_, _, j)| *j + 2 == i) {
                    let sc = &net.layers[j];
                    // to_main M_sc = s_bx * s_w_sc / (s_in * s_w): s_w_sc = M_sc * s_in * s_w / s_bx.
                    let s_w_sc: Vec<f32> = sc
                        .requant
                        .iter()
                        .zip(&s_w)
                        .map(|(&r, &sw)| ((multiplier(r) * s_in as f64 * sw as f64 / bs as f64) as f32).max(1e-30))
                        .collect();
                    let ysc = conv(&mut g, &bx, sc, bs, &s_w_sc);
                    y = g.op("Add", &[&y, &ysc], &[]);
                }
                // QuantizeLinear clamps at 0 (u8 form of -128): a ReLU with zp_out = -128 is already there.
                if l.relu && l.zp_out != -128 {
                    y = g.op("Relu", &[&y], &[]);
                }
                x = g.q(&y, l.scale_out, l.zp_out);
                s_in = l.scale_out;
            }
            Kind::GlobalAveragePool => {
                let xf = g.dq(&x, s_in, l.zp_in);
                let p = g.op("GlobalAveragePool", &[&xf], &[]);
                let p = g.q(&p, l.scale_out, l.zp_out);
                let shape = g.i64s(&[1, l.c_out as i64]);
                x = g.op("Reshape", &[&p, &shape], &[]);
                s_in = l.scale_out;
            }
            Kind::Flatten => {
                // NCHW -> NHWC, then one row: cells row-major, channels innermost, as the blob.
                let t = g.op("Transpose", &[&x], &[("perm", Attr::Ints(vec![0, 2, 3, 1]))]);
                let shape = g.i64s(&[1, l.c_out as i64]);
                x = g.op("Reshape", &[&t, &shape], &[]);
            }
            Kind::Dense => {
                let s_w = weight_scales(l, s_in);
                let w: Vec<u8> = l.weights.iter().map(|&v| v as u8).collect();
                let (wt, b) = weights(&mut g, l, s_in, &s_w, &[l.c_out, l.c_in], w);
                let xf = g.dq(&x, s_in, l.zp_in);
                let mut y = g.op("Gemm", &[&xf, &wt, &b], &[("transB", Attr::Int(1))]);
                if last {
                    logits = Some(y);
                    break;
                }
                if l.relu && l.zp_out != -128 {
                    y = g.op("Relu", &[&y], &[]);
                }
                x = g.q(&y, l.scale_out, l.zp_out);
                s_in = l.scale_out;
                if l.projection {
                    let v = g.dq(&x, l.scale_out, l.zp_out);
                    let z = fourier_stage(&mut g, &v, net.fourier_weight);
                    let s = net.classifier_input_scale;
                    let (lo, hi) = (g.scalar(-127.0 * s), g.scalar(127.0 * s));
                    let z = g.op("Clip", &[&z, &lo, &hi], &[]);
                    x = g.q(&z, s, 0);
                    s_in = s;
                }
            }
        }
    }
    let logits = logits.ok_or(OnnxError::NoLogits)?;
    // The output under its public name.
    g.nodes.push(NodeProto {
        input: vec![logits],
        output: vec![OUTPUT.into()],
        name: OUTPUT.into(),
        op_type: "Identity".into(),
        attribute: vec![],
    });
    let graph = GraphProto {
        node: g.nodes,
        name: "handcount_int8".into(),
        initializer: g.inits,
        input: vec![value_info(INPUT, UINT8, &[4, side, side, 3])],
        output: vec![value_info(OUTPUT, FLOAT, &[1, net.classes])],
    };
    Ok(ModelProto {
        ir_version: 7,
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
        producer_name: "handcount".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: format!(
            "handcount int8 counting network, {side} px views, counts 0..{}: QDQ graph of the .hcm blob",
            net.classes - 1
        ),
        graph: Some(graph),
    })
}

/// The ONNX bytes of the blob `bytes`.
pub fn export(bytes: &[u8]) -> Result<Vec<u8>, OnnxError> {
    Ok(model(&super::blob::from_blob(bytes)?)?.encode_to_vec())
}

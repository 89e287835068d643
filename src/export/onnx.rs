//! The network as an ONNX model (opset 17), written by this tool.
//!
//! Inputs are float32 `[N, 3, S, S]` with pixel values in [0, 1] — `rgb` and `depth` (the
//! surface-normal image) for the fusion network, the stream's own one for a single-modality
//! model — and the ImageNet normalisation is the graph's first step. Outputs are `logits` and
//! `probabilities`, `[N, K]`; N is dynamic. Evaluation-mode batch norms are folded into the
//! convolutions before them, and the paper's GRU is ONNX's `GRU` with `linear_before_reset = 0`
//! (its reset gate scales the state before the recurrent product, as the paper's does). ONNX
//! orders the gates z, r, h and interpolates h' = (1 − z) ⊙ n + z ⊙ h, the other way round from
//! the paper, so the paper's z is ONNX's 1 − z: that gate's weights and biases are negated
//! (σ(−x) = 1 − σ(x)).

use anyhow::{Result, bail};
use burn::nn::conv::Conv2d;
use burn::nn::pool::MaxPool2d;
use burn::nn::{BatchNorm, Linear, PaddingConfig2d};
use burn::tensor::Tensor;
use prost::Message;

use super::proto::{
    AttributeProto, AttributeType, FLOAT, GraphProto, INT64, ModelProto, NodeProto,
    OperatorSetIdProto, StringStringEntryProto, TensorProto, TensorShapeProto, TypeProto,
    ValueInfoProto, tensor_shape_proto, type_proto,
};
use crate::data::image::{IMAGENET_MEAN, IMAGENET_STD};
use crate::model::gru::PaperGru;
use crate::model::projection::ProjectionBlock;
use crate::model::resnet::{BasicBlock, ResNet18};
use crate::model::{Modality, Network, RcFusion, SingleStream};

/// The operator set the graph is written against.
pub const OPSET: i64 = 17;
/// The IR version that goes with opset 17.
const IR_VERSION: i64 = 8;

/// The encoded model file of `network`, which reads `size`×`size` images, with `metadata` in
/// its `metadata_props`.
pub fn model_bytes(
    network: &Network,
    size: usize,
    metadata: &[(String, String)],
) -> Result<Vec<u8>> {
    let mut g = Builder::default();
    let (inputs, logits) = match network {
        Network::Fusion(net) => {
            let rgb = g.normalised("rgb");
            let depth = g.normalised("depth");
            let logits = fusion(&mut g, net, &rgb, &depth)?;
            (vec!["rgb", "depth"], logits)
        }
        Network::Single { net, modality } => {
            let name = match modality {
                Modality::Depth => "depth",
                _ => "rgb",
            };
            let x = g.normalised(name);
            (vec![name], single(&mut g, net, &x)?)
        }
    };
    g.node_to("Identity", &[&logits], &[], "logits");
    g.node_to("Softmax", &["logits"], &[int("axis", 1)], "probabilities");
    let s = size as i64;
    let image = |name: &str| value_info(name, vec![dim_param("N"), dim(3), dim(s), dim(s)]);
    let classes = g.classes;
    let graph = GraphProto {
        node: g.nodes,
        name: Some("rcfusion".into()),
        initializer: g.initializers,
        input: inputs.iter().map(|n| image(n)).collect(),
        output: ["logits", "probabilities"]
            .iter()
            .map(|n| value_info(n, vec![dim_param("N"), dim(classes as i64)]))
            .collect(),
    };
    let model = ModelProto {
        ir_version: Some(IR_VERSION),
        opset_import: vec![OperatorSetIdProto {
            domain: Some(String::new()),
            version: Some(OPSET),
        }],
        producer_name: Some("rcfusion".into()),
        producer_version: Some(env!("CARGO_PKG_VERSION").into()),
        doc_string: Some(
            "RCFusion (Loghmani et al., RA-L 2019). Inputs: float32 [N, 3, S, S] images with \
             pixel values in [0, 1], RGB channel order; the ImageNet normalisation is in the graph."
                .into(),
        ),
        graph: Some(graph),
        metadata_props: metadata
            .iter()
            .map(|(k, v)| StringStringEntryProto {
                key: Some(k.clone()),
                value: Some(v.clone()),
            })
            .collect(),
    };
    Ok(model.encode_to_vec())
}

fn dim(n: i64) -> tensor_shape_proto::Dimension {
    tensor_shape_proto::Dimension {
        value: Some(tensor_shape_proto::dimension::Value::DimValue(n)),
    }
}

fn dim_param(name: &str) -> tensor_shape_proto::Dimension {
    tensor_shape_proto::Dimension {
        value: Some(tensor_shape_proto::dimension::Value::DimParam(name.into())),
    }
}

fn value_info(name: &str, dims: Vec<tensor_shape_proto::Dimension>) -> ValueInfoProto {
    ValueInfoProto {
        name: Some(name.into()),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: Some(FLOAT),
                shape: Some(TensorShapeProto { dim: dims }),
            })),
        }),
    }
}

fn int(name: &str, value: i64) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Int as i32),
        i: Some(value),
        ..Default::default()
    }
}

fn ints(name: &str, values: &[usize]) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Ints as i32),
        ints: values.iter().map(|&v| v as i64).collect(),
        ..Default::default()
    }
}

fn strings(name: &str, values: &[&str]) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Strings as i32),
        strings: values.iter().map(|v| v.as_bytes().to_vec()).collect(),
        ..Default::default()
    }
}

fn float(name: &str, value: f32) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        r#type: Some(AttributeType::Float as i32),
        f: Some(value),
        ..Default::default()
    }
}

fn values<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("cannot read a weight back: {e:?}"))
}

/// The graph as it is built: nodes in topological order, their constants, and fresh names.
#[derive(Default)]
struct Builder {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    count: usize,
    classes: usize,
}

impl Builder {
    fn fresh(&mut self, hint: &str) -> String {
        self.count += 1;
        format!("{hint}_{}", self.count)
    }

    fn constant(&mut self, hint: &str, dims: &[usize], data: &[f32]) -> String {
        let name = self.fresh(hint);
        self.initializers.push(TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: Some(FLOAT),
            name: Some(name.clone()),
            raw_data: Some(data.iter().flat_map(|v| v.to_le_bytes()).collect()),
        });
        name
    }

    fn axes(&mut self, axes: &[i64]) -> String {
        let name = self.fresh("axes");
        self.initializers.push(TensorProto {
            dims: vec![axes.len() as i64],
            data_type: Some(INT64),
            name: Some(name.clone()),
            raw_data: Some(axes.iter().flat_map(|v| v.to_le_bytes()).collect()),
        });
        name
    }

    fn node_to(&mut self, op: &str, inputs: &[&str], attrs: &[AttributeProto], out: &str) {
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.into()],
            name: Some(format!("{op}_{}", self.nodes.len())),
            op_type: Some(op.into()),
            attribute: attrs.to_vec(),
        });
    }

    fn node(&mut self, op: &str, inputs: &[&str], attrs: &[AttributeProto]) -> String {
        let out = self.fresh(&op.to_ascii_lowercase());
        self.node_to(op, inputs, attrs, &out);
        out
    }

    /// `(x − mean) / std` per channel, the input convention of both streams.
    fn normalised(&mut self, input: &str) -> String {
        let mean = self.constant("imagenet_mean", &[1, 3, 1, 1], &IMAGENET_MEAN);
        let std = self.constant("imagenet_std", &[1, 3, 1, 1], &IMAGENET_STD);
        let centred = self.node("Sub", &[input, &mean], &[]);
        self.node("Div", &[&centred, &std], &[])
    }

    /// `bn(conv(x))` as one convolution: the batch norm's scale multiplies the filters and its
    /// shift becomes the bias.
    fn conv_bn(&mut self, conv: &Conv2d, bn: &BatchNorm, x: &str) -> Result<String> {
        if conv.bias.is_some() || conv.groups != 1 {
            bail!("only bias-free, ungrouped convolutions are exported");
        }
        let [out, c_in, kh, kw] = conv.weight.dims();
        let mut w = values(conv.weight.val())?;
        let gamma = values(bn.gamma.val())?;
        let beta = values(bn.beta.val())?;
        let mean = values(bn.running_mean.value())?;
        let var = values(bn.running_var.value())?;
        let per_filter = c_in * kh * kw;
        let mut bias = vec![0.0f32; out];
        for o in 0..out {
            // In f64, as the evaluation-mode batch norm's affine map is computed.
            let scale = gamma[o] as f64 / (var[o] as f64 + bn.epsilon).sqrt();
            for v in &mut w[o * per_filter..(o + 1) * per_filter] {
                *v = (*v as f64 * scale) as f32;
            }
            bias[o] = (beta[o] as f64 - mean[o] as f64 * scale) as f32;
        }
        let w = self.constant("conv_w", &[out, c_in, kh, kw], &w);
        let b = self.constant("conv_b", &[out], &bias);
        let pads = match conv.padding {
            PaddingConfig2d::Valid => [0, 0, 0, 0],
            PaddingConfig2d::Explicit(top, left, bottom, right) => [top, left, bottom, right],
            PaddingConfig2d::Same => bail!("`same` padding is not exported"),
        };
        let attrs = [
            ints("kernel_shape", &[kh, kw]),
            ints("strides", &conv.stride),
            ints("pads", &pads),
            ints("dilations", &conv.dilation),
        ];
        Ok(self.node("Conv", &[x, &w, &b], &attrs))
    }

    fn relu(&mut self, x: &str) -> String {
        self.node("Relu", &[x], &[])
    }

    fn max_pool(&mut self, pool: &MaxPool2d, x: &str) -> Result<String> {
        let pads = match pool.padding {
            PaddingConfig2d::Valid => [0, 0, 0, 0],
            PaddingConfig2d::Explicit(top, left, bottom, right) => [top, left, bottom, right],
            PaddingConfig2d::Same => bail!("`same` padding is not exported"),
        };
        let attrs = [
            ints("kernel_shape", &pool.kernel_size),
            ints("strides", &pool.stride),
            ints("pads", &pads),
            ints("dilations", &pool.dilation),
            int("ceil_mode", pool.ceil_mode as i64),
        ];
        Ok(self.node("MaxPool", &[x], &attrs))
    }

    /// `x · W + b` for burn's `[in, out]` weight (Gemm with no transposes).
    fn linear(&mut self, linear: &Linear, x: &str) -> Result<String> {
        let [d_in, d_out] = linear.weight.dims();
        let w = values(linear.weight.val())?;
        let w = self.constant("linear_w", &[d_in, d_out], &w);
        let b = match &linear.bias {
            Some(b) => values(b.val())?,
            None => vec![0.0; d_out],
        };
        let b = self.constant("linear_b", &[d_out], &b);
        Ok(self.node(
            "Gemm",
            &[x, &w, &b],
            &[float("alpha", 1.0), float("beta", 1.0)],
        ))
    }

    fn block(&mut self, block: &BasicBlock, x: &str) -> Result<String> {
        let identity = match &block.downsample {
            Some(d) => self.conv_bn(&d.conv, &d.bn, x)?,
            None => x.to_string(),
        };
        let out = self.conv_bn(&block.conv1, &block.bn1, x)?;
        let out = self.relu(&out);
        let out = self.conv_bn(&block.conv2, &block.bn2, &out)?;
        let sum = self.node("Add", &[&out, &identity], &[]);
        Ok(self.relu(&sum))
    }

    /// The nine levels of a stream, as `ResNet18::levels` computes them.
    fn levels(&mut self, net: &ResNet18, x: &str) -> Result<Vec<String>> {
        let stem = self.conv_bn(&net.conv1, &net.bn1, x)?;
        let stem = self.relu(&stem);
        let mut x = self.max_pool(&net.maxpool, &stem)?;
        let mut levels = vec![stem];
        for block in [&net.layer1, &net.layer2, &net.layer3, &net.layer4]
            .into_iter()
            .flatten()
        {
            x = self.block(block, &x)?;
            levels.push(x.clone());
        }
        Ok(levels)
    }

    /// A projection block: `[N, C, H, W]` → `[N, D]`.
    fn projection(&mut self, block: &ProjectionBlock, x: &str) -> Result<String> {
        let x = self.conv_bn(&block.spatial, &block.spatial_bn, x)?;
        let x = self.relu(&x);
        let x = self.conv_bn(&block.point, &block.point_bn, &x)?;
        let x = self.relu(&x);
        let x = self.node("GlobalMaxPool", &[&x], &[]);
        Ok(self.node("Flatten", &[&x], &[int("axis", 1)]))
    }

    /// The paper's GRU over `[T, N, In]` as ONNX's `GRU`; the last state `[N, M]`.
    fn gru(&mut self, gru: &PaperGru, sequence: &str) -> Result<String> {
        let m = gru.units;
        let [d_in, _] = gru.input.weight.dims();
        let w_in = values(gru.input.weight.val())?;
        let w_hid = values(gru.hidden.weight.val())?;
        let bias = |l: &Linear| -> Result<Vec<f32>> {
            Ok(match &l.bias {
                Some(b) => values(b.val())?,
                None => vec![0.0; 3 * m],
            })
        };
        let (b_in, b_hid) = (bias(&gru.input)?, bias(&gru.hidden)?);
        // Ours: `[in, 3M]` with column blocks r, z, n. ONNX: `[3M, in]` with row blocks z, r, h,
        // and z negated.
        let onnx_weight = |w: &[f32], rows_in: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(3 * m * rows_in);
            for (gate, sign) in [(1, -1.0f32), (0, 1.0), (2, 1.0)] {
                for unit in 0..m {
                    let col = gate * m + unit;
                    out.extend((0..rows_in).map(|i| sign * w[i * 3 * m + col]));
                }
            }
            out
        };
        let onnx_bias = |b: &[f32]| -> Vec<f32> {
            [(1, -1.0f32), (0, 1.0), (2, 1.0)]
                .into_iter()
                .flat_map(|(gate, sign)| b[gate * m..(gate + 1) * m].iter().map(move |v| sign * v))
                .collect()
        };
        let w = self.constant("gru_w", &[1, 3 * m, d_in], &onnx_weight(&w_in, d_in));
        let r = self.constant("gru_r", &[1, 3 * m, m], &onnx_weight(&w_hid, m));
        let b: Vec<f32> = onnx_bias(&b_in)
            .into_iter()
            .chain(onnx_bias(&b_hid))
            .collect();
        let b = self.constant("gru_b", &[1, 6 * m], &b);
        let (states, last) = (self.fresh("gru_y"), self.fresh("gru_h"));
        let mut attribute = vec![int("hidden_size", m as i64), int("linear_before_reset", 0)];
        if gru.hard_sigmoid_gates {
            // ONNX's HardSigmoid defaults (alpha 0.2, beta 0.5) are Keras' hard sigmoid.
            attribute.push(strings("activations", &["HardSigmoid", "Tanh"]));
        }
        self.nodes.push(NodeProto {
            input: vec![sequence.into(), w, r, b],
            output: vec![states, last.clone()],
            name: Some(format!("GRU_{}", self.nodes.len())),
            op_type: Some("GRU".into()),
            attribute,
        });
        let axes = self.axes(&[0]);
        Ok(self.node("Squeeze", &[&last, &axes], &[]))
    }
}

fn fusion(g: &mut Builder, net: &RcFusion, rgb: &str, depth: &str) -> Result<String> {
    let project = |g: &mut Builder, stream: &ResNet18, blocks: &[ProjectionBlock], x: &str| {
        let mut maps = g.levels(stream, x)?;
        maps.drain(..net.first_level);
        blocks
            .iter()
            .zip(&maps)
            .map(|(block, map)| g.projection(block, map))
            .collect::<Result<Vec<_>>>()
    };
    let p_rgb = project(g, &net.rgb, &net.proj_rgb, rgb)?;
    let p_depth = project(g, &net.depth, &net.proj_depth, depth)?;
    let steps: Vec<String> = p_rgb
        .iter()
        .zip(&p_depth)
        .map(|(r, d)| g.node("Concat", &[r, d], &[int("axis", 1)]))
        .collect();
    let fused = match (&net.gru, &net.fc) {
        (Some(gru), _) => {
            let axes = g.axes(&[0]);
            let rows: Vec<String> = steps
                .iter()
                .map(|s| g.node("Unsqueeze", &[s, &axes], &[]))
                .collect();
            let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
            let sequence = g.node("Concat", &refs, &[int("axis", 0)]);
            g.gru(gru, &sequence)?
        }
        (None, Some(fc)) => {
            let refs: Vec<&str> = steps.iter().map(String::as_str).collect();
            let all = g.node("Concat", &refs, &[int("axis", 1)]);
            let hidden = g.linear(fc, &all)?;
            g.relu(&hidden)
        }
        (None, None) => bail!("a fusion network without a GRU or an fc layer"),
    };
    g.classes = net.classifier.weight.dims()[1];
    g.linear(&net.classifier, &fused)
}

fn single(g: &mut Builder, net: &SingleStream, x: &str) -> Result<String> {
    let levels = g.levels(&net.backbone, x)?;
    let last = levels.last().expect("nine levels");
    let pooled = g.node("GlobalAveragePool", &[last], &[]);
    let flat = g.node("Flatten", &[&pooled], &[int("axis", 1)]);
    g.classes = net.classifier.weight.dims()[1];
    g.linear(&net.classifier, &flat)
}

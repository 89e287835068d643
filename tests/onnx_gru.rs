//! The paper's GRU against golden vectors written by others: the ONNX GRU node tests that
//! Debian ships in `libonnx-testdata` (default `linear_before_reset = 0`, i.e. the reset gate
//! scales the state before the recurrent matmul, as in the paper).
//!
//! ONNX orders gates z, r, h and interpolates h' = (1 − z) ⊙ h̃ + z ⊙ h, while the paper orders
//! r, z, n with h' = (1 − z) ⊙ h + z ⊙ n: so the paper's z is ONNX's 1 − z, which is σ of the
//! negated pre-activation. The mapping below reorders the gate blocks and negates the z block.

use crate::common;

use std::path::{Path, PathBuf};

use burn::module::Param;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor, TensorData};
use rcfusion::backend;
use rcfusion::backend::BackendKind;
use rcfusion::model::gru::PaperGru;

const ONNX_NODE_TESTS: &str = "/usr/share/libonnx-testdata/data/node";

/// A TensorProto's dims and float values. Hand-written because these four files need three
/// protobuf fields (dims = 1, float_data = 4, raw_data = 9), not a protobuf toolchain.
struct Proto {
    dims: Vec<usize>,
    values: Vec<f32>,
}

fn varint(b: &[u8], i: &mut usize) -> u64 {
    let mut v = 0u64;
    let mut shift = 0;
    loop {
        let byte = b[*i];
        *i += 1;
        v |= ((byte & 0x7f) as u64) << shift;
        if byte & 0x80 == 0 {
            return v;
        }
        shift += 7;
    }
}

fn read_proto(path: &Path) -> Proto {
    let b = std::fs::read(path).unwrap();
    let (mut i, mut dims, mut values) = (0, Vec::new(), Vec::new());
    let floats = |bytes: &[u8]| -> Vec<f32> {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    while i < b.len() {
        let key = varint(&b, &mut i);
        let (field, wire) = (key >> 3, key & 7);
        match (field, wire) {
            (1, 0) => dims.push(varint(&b, &mut i) as usize),
            (_, 0) => {
                varint(&b, &mut i);
            }
            (_, 2) => {
                let len = varint(&b, &mut i) as usize;
                let body = &b[i..i + len];
                i += len;
                match field {
                    1 => {
                        let mut j = 0;
                        while j < body.len() {
                            dims.push(varint(body, &mut j) as usize);
                        }
                    }
                    4 | 9 => values.extend(floats(body)),
                    _ => {}
                }
            }
            (_, 5) => {
                if field == 4 {
                    values.extend(floats(&b[i..i + 4]));
                }
                i += 4;
            }
            (_, 1) => i += 8,
            other => panic!(
                "unexpected protobuf wire type {other:?} in {}",
                path.display()
            ),
        }
    }
    Proto { dims, values }
}

fn tensor2(values: Vec<f32>, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values, [rows, cols]), device)
}

/// Rows of an ONNX `[3H, X]` block matrix reordered z, r, h → r, −z, h, transposed to `[X, 3H]`.
fn paper_weight(onnx: &[f32], h: usize, cols: usize, device: &Device) -> Tensor<2> {
    let block = |g: usize, sign: f32| -> Vec<f32> {
        onnx[g * h * cols..(g + 1) * h * cols]
            .iter()
            .map(|v| sign * v)
            .collect()
    };
    let rows = [block(1, 1.0), block(0, -1.0), block(2, 1.0)].concat();
    tensor2(rows, 3 * h, cols, device).transpose()
}

fn paper_bias(onnx: &[f32], h: usize, device: &Device) -> Tensor<1> {
    let v = [
        &onnx[h..2 * h],
        &onnx[..h].iter().map(|x| -x).collect::<Vec<_>>()[..],
        &onnx[2 * h..3 * h],
    ]
    .concat();
    Tensor::from_data(TensorData::new(v, [3 * h]), device)
}

fn linear(weight: Tensor<2>, bias: Tensor<1>) -> Linear {
    Linear {
        weight: Param::from_tensor(weight),
        bias: Some(Param::from_tensor(bias)),
    }
}

fn case_dir(name: &str) -> Option<PathBuf> {
    let dir = Path::new(ONNX_NODE_TESTS)
        .join(name)
        .join("test_data_set_0");
    if dir.is_dir() {
        Some(dir)
    } else {
        common::missing_input(&format!(
            "{name}: {} not found (apt-get install libonnx-testdata)",
            dir.display()
        ));
        None
    }
}

/// Runs one ONNX GRU node test; `batch_first` is ONNX's `layout = 1`.
fn check(name: &str, hidden: usize, batch_first: bool) {
    let Some(dir) = case_dir(name) else { return };
    let device = backend::device(BackendKind::Flex);
    let x = read_proto(&dir.join("input_0.pb"));
    let w = read_proto(&dir.join("input_1.pb"));
    let r = read_proto(&dir.join("input_2.pb"));
    let b_path = dir.join("input_3.pb");
    let b = if b_path.exists() {
        read_proto(&b_path).values
    } else {
        vec![0.0; 6 * hidden]
    };
    let (d_in, h) = (x.dims[2], hidden);
    assert_eq!(w.dims, vec![1, 3 * h, d_in]);

    let gru = PaperGru {
        input: linear(
            paper_weight(&w.values, h, d_in, &device),
            paper_bias(&b[..3 * h], h, &device),
        ),
        hidden: linear(
            paper_weight(&r.values, h, h, &device),
            paper_bias(&b[3 * h..], h, &device),
        ),
        units: h,
        hard_sigmoid_gates: false,
    };
    let x3: Tensor<3> = Tensor::from_data(
        TensorData::new(x.values.clone(), [x.dims[0], x.dims[1], x.dims[2]]),
        &device,
    );
    // Our GRU is batch-first.
    let x3 = if batch_first { x3 } else { x3.swap_dims(0, 1) };
    let states = gru.forward(x3);
    let [batch, steps, _] = states.dims();
    let last: Vec<f32> = states
        .slice([0..batch, steps - 1..steps, 0..h])
        .into_data()
        .try_to_vec()
        .unwrap();

    // Y_h is the last output in either layout ([1, B, H] or [B, 1, H]).
    let y_h_file = if dir.join("output_1.pb").exists() {
        "output_1.pb"
    } else {
        "output_0.pb"
    };
    let y_h = read_proto(&dir.join(y_h_file));
    assert_eq!(y_h.values.len(), batch * h);
    let worst = last
        .iter()
        .zip(&y_h.values)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "{name}: last state off by {worst:e}");
}

#[test]
fn onnx_gru_defaults() {
    check("test_gru_defaults", 5, false);
}

#[test]
fn onnx_gru_with_initial_bias() {
    check("test_gru_with_initial_bias", 3, false);
}

#[test]
fn onnx_gru_random_weights_and_biases() {
    check("test_gru_seq_length", 5, false);
}

#[test]
fn onnx_gru_batchwise() {
    check("test_gru_batchwise", 6, true);
}

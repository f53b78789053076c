//! The graph runner against ONNX Runtime, on `testdata/segment/isnet_like.onnx` (written
//! by `tools/make_onnx_fixture.py`): ISNet's operators and export quirks on random
//! weights.

use std::path::{Path, PathBuf};

use skelgs_input::graph::Graph;
use skelgs_input::onnx::{decode_model, Tensor};

fn testdata(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../testdata")
        .join(rel)
}

fn read(tensors: &safetensors::SafeTensors, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = tensors.tensor(name).unwrap();
    let data = t
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    (t.shape().to_vec(), data)
}

#[test]
fn the_isnet_like_graph_matches_onnx_runtime() {
    let model_path = testdata("segment/isnet_like.onnx");
    let bytes =
        std::fs::read(&model_path).unwrap_or_else(|e| panic!("{}: {e}", model_path.display()));
    let io_path = testdata("segment/isnet_like_io.safetensors");
    let io = std::fs::read(&io_path).unwrap_or_else(|e| panic!("{}: {e}", io_path.display()));
    let io = safetensors::SafeTensors::deserialize(&io).unwrap();
    let graph = Graph::new(decode_model(&bytes).unwrap()).unwrap();
    let (shape, data) = read(&io, "input");
    let outputs = graph
        .run(vec![("input".into(), Tensor::F32 { shape, data })])
        .unwrap();
    assert_eq!(outputs.len(), 2);
    for (name, got) in outputs {
        let (want_shape, want) = read(&io, &name);
        let Tensor::F32 { shape, data } = got else {
            panic!("{name} is not float")
        };
        assert_eq!(shape, want_shape, "{name}");
        // ONNX Runtime computes the f16 part of the graph in f16 (11-bit mantissa); we
        // compute it in f32, so the outputs (sigmoids, in [0, 1]) agree to f16's
        // accumulated rounding (1.3e-4 at most here).
        let worst = data
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        eprintln!("{name}: largest difference {worst:e}");
        assert!(worst < 5e-4, "{name}: largest difference {worst}");
    }
}

//! model.safetensors into a small model: a bad file is an error, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let cfg = field::model::ModelConfig {
        width: 8,
        depth: 1,
        psi_width: 8,
        psi_depth: 1,
        features: 4,
        colour_width: 8,
        ..Default::default()
    };
    let grasp = field::model::GraspBuffer {
        x: [0.7, 0.0, 0.1],
        rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        // Not collinear with the tips: a collinear set is refused and nothing would be fuzzed.
        o_c: [0.0, 0.0, -0.04],
        o_l: [0.0, 0.04, 0.0],
        o_r: [0.0, -0.04, 0.0],
    };
    let mut m = field::model::Model::new(cfg, grasp, 0).expect("a valid model");
    let _ = m.load_safetensors(data, "fuzz.safetensors");
});

//! Link as the int8 image links (../build_link.rs), and embed the float
//! model (`HANDCOUNT_FIRMWARE_FLOAT_MODEL`, default the sphere model's
//! `model.bpk`) with its classes, Fourier weight and view side from the
//! `train.json` beside it, as `OUT_DIR/float_model.rs`.
use std::path::PathBuf;

#[path = "../build_link.rs"]
mod link;

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("../..");
    let model = link::model_file("HANDCOUNT_FIRMWARE_FLOAT_MODEL", root.join("models/sphere/model.bpk"));
    let model = model.canonicalize().unwrap_or_else(|e| panic!("{}: {e}", model.display()));
    let report = model.with_file_name("train.json");
    println!("cargo:rerun-if-changed={}", model.display());
    println!("cargo:rerun-if-changed={}", report.display());
    let text = std::fs::read_to_string(&report).unwrap_or_else(|e| panic!("{}: {e}", report.display()));
    let json: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", report.display()));
    let config = &json["config"];
    let get = |key: &str| config[key].as_f64().unwrap_or_else(|| panic!("{}: no config.{key}", report.display()));
    let (max_count, weight, side) = (get("max_count"), get("fourier_weight"), get("view_size"));
    assert_eq!(config["views"].as_str(), Some("tiled"), "{}: the float image runs tiled models", report.display());
    let code = format!(
        "/// The float model's burnpack, in flash, 64-byte aligned: Burn reads\n\
         /// its tensors in place (burnpack aligns them within the file).\n\
         static MODEL: &[u8] = {{\n\
             #[repr(C, align(64))]\n\
             struct Aligned<T: ?Sized>(T);\n\
             static BYTES: &Aligned<[u8]> = &Aligned(*include_bytes!({model:?}));\n\
             &BYTES.0\n\
         }};\n\
         /// Counts 0..CLASSES.\n\
         const CLASSES: usize = {classes};\n\
         /// w1 of z' = z + w1 F(z), as the model was trained.\n\
         const FOURIER_WEIGHT: f32 = {weight:?};\n\
         /// Side of each view the model reads.\n\
         const VIEW_SIDE: usize = {side};\n",
        model = model.display().to_string(),
        classes = max_count as usize + 1,
        weight = weight as f32,
        side = side as usize,
    );
    std::fs::write(PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("float_model.rs"), code).unwrap();
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if arch == "x86_64" && os == "linux" {
        link::freestanding_linux();
    }
}

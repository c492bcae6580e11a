use anyhow::Context;
use handcount::eval::inference;
use handcount::quantize;
use std::path::PathBuf;

/// Write an int8 blob as a standard ONNX graph (QDQ, opset 13) that ONNX
/// Runtime, tract or Netron open: input the four raw RGB8 views as `uint8
/// [4, side, side, 3]` (back, front, left, right), output the logits as
/// `float [1, classes]`; the count is the largest. Its logits follow the
/// core's closely but not bit for bit (float accumulation and rounding;
/// docs in `handcount::quantize::onnx`).
#[derive(clap::Args, Debug)]
pub struct Args {
    /// An int8 blob (`.hcm`), e.g. models/sphere.hcm.
    #[arg(long)]
    model: PathBuf,
    /// Where to write the graph (`.onnx`); an existing file is kept unless
    /// `--force`.
    #[arg(long)]
    out: PathBuf,
    /// Overwrite `--out`.
    #[arg(long)]
    force: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    inference::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    if a.out.exists() && !a.force {
        anyhow::bail!("{} exists (use --force to overwrite it)", a.out.display());
    }
    let onnx = quantize::onnx::export(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.model.display()))?;
    std::fs::write(&a.out, &onnx).with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "wrote {} ({} bytes, ONNX opset {}, input {:?}, output {:?})",
        a.out.display(),
        onnx.len(),
        quantize::onnx::OPSET,
        quantize::onnx::INPUT,
        quantize::onnx::OUTPUT
    );
    Ok(())
}

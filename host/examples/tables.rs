//! Rewrite the shipped models' tables in README.md, models/README.md and
//! the model cards from the committed measurements (`handcount::tables`):
//!
//!     cargo run -p handcount --example tables
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for (path, text, new) in handcount::tables::written(&root)? {
        if new != text {
            std::fs::write(&path, new)?;
            println!("wrote the tables into {}", path.display());
        }
    }
    Ok(())
}

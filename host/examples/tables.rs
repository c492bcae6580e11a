//! Rewrite the shipped-models table in README.md and models/README.md from
//! the committed measurements (`handcount::tables`):
//!
//!     cargo run -p handcount --example tables
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let table = handcount::tables::shipped_models(&root.join("models"))?;
    for file in handcount::tables::FILES {
        let path = root.join(file);
        let text = std::fs::read_to_string(&path)?;
        let Some(new) = handcount::tables::with_table(&text, &table) else {
            anyhow::bail!("{file}: no table markers ({})", handcount::tables::BEGIN);
        };
        std::fs::write(&path, new)?;
        println!("wrote the table into {file}");
    }
    Ok(())
}

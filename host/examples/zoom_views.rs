//! A measurement aid for docs/TRAINING.md ("Which part of the look costs the
//! points"): copy a capture folder with every view cut to its centred square
//! of 1 / ZOOM of its side (PNG), so a camera that sees ZOOM times wider than
//! the simulator's is brought back to the training views' framing before the
//! reader resizes it. Copies `labels.csv` and each capture's `tactile.csv`;
//! leaves out the simulator's object marks (their pixels would be wrong).
//!
//!     cargo run --release -p handcount --example zoom_views -- SRC DST ZOOM
//!     handcount eval --model models/sphere.hcm --data DST
use anyhow::{Context, bail};
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [src, dst, zoom] = args.as_slice() else { bail!("usage: zoom_views SRC DST ZOOM") };
    let (src, dst) = (Path::new(src), Path::new(dst));
    let zoom: f32 = zoom.parse().context("ZOOM is a number, for example 1.15")?;
    anyhow::ensure!((1.0..=4.0).contains(&zoom), "ZOOM is between 1 and 4");
    std::fs::create_dir_all(dst)?;
    std::fs::copy(src.join("labels.csv"), dst.join("labels.csv")).context("SRC has no labels.csv")?;
    let mut views = 0;
    for capture in std::fs::read_dir(src)? {
        let capture = capture?.path();
        if !capture.is_dir() {
            continue;
        }
        let out = dst.join(capture.file_name().expect("a folder entry has a name"));
        std::fs::create_dir_all(&out)?;
        for file in std::fs::read_dir(&capture)? {
            let path = file?.path();
            let name = path.file_name().expect("a folder entry has a name").to_string_lossy().into_owned();
            if name.ends_with(".png") || name.ends_with(".jpg") {
                let img = image::open(&path).with_context(|| format!("reading {}", path.display()))?.to_rgb8();
                let (w, h) = img.dimensions();
                let cut = ((w.min(h) as f32 / zoom).round() as u32).max(1);
                let img = image::imageops::crop_imm(&img, (w - cut) / 2, (h - cut) / 2, cut, cut).to_image();
                img.save(out.join(Path::new(&name).with_extension("png")))?;
                views += 1;
            } else if name == "tactile.csv" {
                std::fs::copy(&path, out.join(&name))?;
            }
        }
    }
    println!("wrote {views} views cut to 1/{zoom} of their side into {}", dst.display());
    Ok(())
}

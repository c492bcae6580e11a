//! Contact sheets: a grid of captures, each as its 2x2 tiled views with the
//! count and shape written under it, so a person can look at a dataset.

use crate::dataset::{DatasetError, read::decode_view, read::find_view, read_labels};
use crate::text::draw_text;
use handcount_core::View;
use image::{Rgb, RgbImage};
use std::collections::BTreeMap;
use std::path::Path;

/// How a contact sheet is laid out.
#[derive(Clone, Debug)]
pub struct SheetOptions {
    /// Most captures on the sheet.
    pub captures: usize,
    pub columns: u32,
    /// Side of each view on the sheet, in pixels.
    pub view_size: u32,
}

impl Default for SheetOptions {
    fn default() -> Self {
        SheetOptions { captures: 24, columns: 6, view_size: 96 }
    }
}

const CAPTION: u32 = 20;
const GAP: u32 = 4;

/// Pick up to `n` captures, taking them in turn from each count so that every
/// count on the sheet is seen.
fn pick(rows: &[crate::dataset::LabelRow], n: usize) -> Vec<usize> {
    let mut by_count: BTreeMap<Option<u32>, Vec<usize>> = BTreeMap::new();
    for (i, r) in rows.iter().enumerate() {
        by_count.entry(r.count).or_default().push(i);
    }
    let mut queues: Vec<std::collections::VecDeque<usize>> = by_count.into_values().map(Into::into).collect();
    let mut out = Vec::new();
    while out.len() < n && queues.iter().any(|q| !q.is_empty()) {
        for q in &mut queues {
            if out.len() < n
                && let Some(i) = q.pop_front()
            {
                out.push(i);
            }
        }
    }
    out.sort_by_key(|&i| (rows[i].count, i));
    out
}

/// Render the contact sheet of the dataset in `dir`.
pub fn contact_sheet(dir: &Path, options: &SheetOptions) -> Result<RgbImage, DatasetError> {
    let rows = read_labels(dir)?;
    let chosen = pick(&rows, options.captures);
    let v = options.view_size;
    let tile_w = 2 * v + GAP;
    let tile_h = 2 * v + CAPTION + GAP;
    let cols = options.columns.max(1).min(chosen.len().max(1) as u32);
    let lines = (chosen.len() as u32).div_ceil(cols).max(1);
    let mut sheet = RgbImage::from_pixel(cols * tile_w + GAP, lines * tile_h + GAP, Rgb([24, 24, 28]));
    // The views as the model sees them: the dataset's zoom applied.
    let framing = crate::dataset::crop::Framing::of_dataset(dir)?;
    for (slot, &i) in chosen.iter().enumerate() {
        let row = &rows[i];
        let (tx, ty) = (GAP + (slot as u32 % cols) * tile_w, GAP + (slot as u32 / cols) * tile_h);
        let capture_dir = dir.join(&row.capture);
        for view in View::ALL {
            let pixels = decode_view(&find_view(&capture_dir, view)?, v, framing.fit(view))?;
            let (c, r) = view.tile();
            let (ox, oy) = (tx + c as u32 * v, ty + r as u32 * v);
            for (k, px) in pixels.chunks_exact(3).enumerate() {
                let (x, y) = (k as u32 % v, k as u32 / v);
                sheet.put_pixel(ox + x, oy + y, Rgb([px[0], px[1], px[2]]));
            }
            draw_text(&mut sheet, ox + 2, oy + 2, &view.name()[..1].to_uppercase(), 1, Rgb([255, 255, 0]));
        }
        let count = row.count.map(|c| c.to_string()).unwrap_or_else(|| "?".into());
        let caption = format!("{count} {}", row.shape.as_deref().unwrap_or(""));
        // Large type where the caption fits the tile, small where it does not.
        let scale = if caption.len() as u32 * 16 + 4 <= 2 * v { 2 } else { 1 };
        draw_text(&mut sheet, tx + 2, ty + 2 * v + 2 + 4 * (2 - scale), &caption, scale, Rgb([255, 255, 255]));
    }
    Ok(sheet)
}

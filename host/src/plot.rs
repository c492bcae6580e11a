//! Small line plots drawn straight into an image (axes, series, labels with
//! the 8x8 font), for training curves: no font files or plotting runtime.

use crate::text::draw_text;
use image::{Rgb, RgbImage};

/// One line of a plot.
pub struct Series<'a> {
    pub label: &'a str,
    pub colour: Rgb<u8>,
    /// (x, y) points; non-finite y values are skipped.
    pub points: Vec<(f64, f64)>,
}

fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: Rgb<u8>) {
    let steps = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
    for k in 0..=steps {
        let t = k as f64 / steps as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
            let (px, py) = (x as i64 + dx, y as i64 + dy);
            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                img.put_pixel(px as u32, py as u32, c);
            }
        }
    }
}

/// A panel `w` x `h` with a title, axes from the data's range and a legend.
pub fn panel(title: &str, x_label: &str, series: &[Series], w: u32, h: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let (left, right, top, bottom) = (56.0, 12.0, 28.0, 30.0);
    let pts = || series.iter().flat_map(|s| s.points.iter().filter(|p| p.1.is_finite()));
    let (mut x_min, mut x_max, mut y_min, mut y_max) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts() {
        (x_min, x_max, y_min, y_max) = (x_min.min(x), x_max.max(x), y_min.min(y), y_max.max(y));
    }
    if x_min > x_max {
        (x_min, x_max, y_min, y_max) = (0.0, 1.0, 0.0, 1.0);
    }
    if y_max - y_min < 1e-9 {
        y_max = y_min + 1.0;
    }
    if x_max - x_min < 1e-9 {
        x_max = x_min + 1.0;
    }
    let (pw, ph) = (w as f64 - left - right, h as f64 - top - bottom);
    let to_px =
        |x: f64, y: f64| (left + (x - x_min) / (x_max - x_min) * pw, top + (1.0 - (y - y_min) / (y_max - y_min)) * ph);
    let axis = Rgb([90, 90, 90]);
    line(&mut img, (left, top), (left, top + ph), axis);
    line(&mut img, (left, top + ph), (left + pw, top + ph), axis);
    draw_text(&mut img, 6, 6, title, 2, Rgb([0, 0, 0]));
    draw_text(&mut img, 2, top as u32, &format!("{y_max:.3}"), 1, axis);
    draw_text(&mut img, 2, (top + ph) as u32 - 8, &format!("{y_min:.3}"), 1, axis);
    draw_text(&mut img, left as u32, h - 20, &format!("{x_min:.0}"), 1, axis);
    let xm = format!("{x_max:.0}");
    draw_text(&mut img, (left + pw) as u32 - 8 * xm.len() as u32, h - 20, &xm, 1, axis);
    draw_text(&mut img, (left + pw / 2.0) as u32 - 4 * x_label.len() as u32, h - 12, x_label, 1, axis);
    for (k, s) in series.iter().enumerate() {
        let mut prev = None;
        for &(x, y) in s.points.iter().filter(|p| p.1.is_finite()) {
            let p = to_px(x, y);
            if let Some(q) = prev {
                line(&mut img, q, p, s.colour);
            }
            prev = Some(p);
        }
        let ly = top as u32 + 4 + 12 * k as u32;
        let lx = (left + pw) as u32 - 8 * s.label.len() as u32 - 24;
        line(&mut img, (lx as f64, ly as f64 + 4.0), (lx as f64 + 14.0, ly as f64 + 4.0), s.colour);
        draw_text(&mut img, lx + 18, ly, s.label, 1, s.colour);
    }
    img
}

/// Panels side by side.
pub fn side_by_side(panels: &[RgbImage]) -> RgbImage {
    let w: u32 = panels.iter().map(|p| p.width()).sum();
    let h = panels.iter().map(|p| p.height()).max().unwrap_or(1);
    let mut out = RgbImage::from_pixel(w.max(1), h, Rgb([255, 255, 255]));
    let mut x = 0;
    for p in panels {
        image::imageops::replace(&mut out, p, x as i64, 0);
        x += p.width();
    }
    out
}

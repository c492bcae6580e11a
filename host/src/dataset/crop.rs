//! Each camera's crop to the hand: where in its view the gripper and the
//! grasp are, found from a recorded set's content (`handcount calibrate`),
//! kept in the set's `dataset.json` (`"view_crops"`) and applied by every
//! reader before the resize (docs/CAPTURE_FORMAT.md, "Crops").
//!
//! Why: a cell's cameras frame the hand their own way (further away, off
//! centre); the models count partly by how large an object is in the view,
//! so a hand a quarter of the frame reads as fewer, smaller objects than
//! training ever showed. A crop per camera undoes the framing, which no
//! amount of fine-tuning on a few hundred captures teaches as well.
//!
//! How the hand is found, with no labels: the gripper and its objects are
//! where the views have edges, capture after capture; a plain or blurred
//! backdrop has few. Per camera, the mean gradient magnitude over the set's
//! captures is smoothed, the cells well above its median kept, and the box
//! holding the middle 96 % of their mass, widened by a margin and made
//! square, is the crop.

use super::read::{DatasetError, Zoom, find_view, read_labels_with, read_metadata};
use handcount_core::View;
use std::path::Path;

/// The key of [`ViewCrops`] in a dataset's `dataset.json`.
pub const CROPS_KEY: &str = "view_crops";

/// A square window of a view, in fractions of the view so that any
/// resolution of the same camera reads it: its left edge `x` of the width,
/// its top `y` of the height, its `side` of the shorter side.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Window {
    pub x: f32,
    pub y: f32,
    pub side: f32,
}

impl Window {
    /// The smallest side a crop may have: a tenth of the shorter side.
    pub const MIN_SIDE: f32 = 0.1;

    /// The window, refused when any part lies outside `0..=1` or the side is
    /// below [`Self::MIN_SIDE`].
    pub fn new(x: f32, y: f32, side: f32) -> Result<Window, String> {
        let unit = |v: f32| v.is_finite() && (0.0..=1.0).contains(&v);
        if !(unit(x) && unit(y) && unit(side)) || side < Self::MIN_SIDE {
            return Err(format!(
                "a crop is [x, y, side] in fractions of the view, each 0..=1 and side >= {} (got [{x}, {y}, {side}])",
                Self::MIN_SIDE
            ));
        }
        Ok(Window { x, y, side })
    }

    /// `(x0, y0, side)` in the pixels of a `w` x `h` view: at least one
    /// pixel, moved inside the view where rounding or another aspect ratio
    /// would put it past an edge.
    pub fn pixels(self, w: u32, h: u32) -> (u32, u32, u32) {
        let side = ((self.side * w.min(h) as f32).round() as u32).clamp(1, w.min(h));
        let x0 = ((self.x * w as f32).round() as u32).min(w - side);
        let y0 = ((self.y * h as f32).round() as u32).min(h - side);
        (x0, y0, side)
    }
}

/// How a reader fits one view: the centred square with a zoom, or a crop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Fit {
    Centred(Zoom),
    Window(Window),
}

impl From<Zoom> for Fit {
    fn from(z: Zoom) -> Fit {
        Fit::Centred(z)
    }
}

impl Fit {
    /// `(x0, y0, side)` of the square kept of a `w` x `h` view.
    pub fn window(self, w: u32, h: u32) -> (u32, u32, u32) {
        match self {
            Fit::Centred(zoom) => {
                let side = zoom.keep(w.min(h));
                ((w - side) / 2, (h - side) / 2, side)
            }
            Fit::Window(window) => window.pixels(w, h),
        }
    }
}

/// Each camera's crop, in [`View::ALL`] order.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewCrops(pub [Window; 4]);

impl ViewCrops {
    /// As `dataset.json` holds it: `{"back": [x, y, side], ...}`.
    pub fn to_json(&self) -> serde_json::Value {
        let round = |v: f32| (v as f64 * 1e4).round() / 1e4;
        serde_json::Value::Object(
            View::ALL
                .iter()
                .map(|v| {
                    let w = self.0[v.index()];
                    (v.name().to_owned(), serde_json::json!([round(w.x), round(w.y), round(w.side)]))
                })
                .collect(),
        )
    }

    /// From `dataset.json`'s value; every view must have its crop.
    pub fn from_json(value: &serde_json::Value) -> Result<ViewCrops, String> {
        let map = value.as_object().ok_or_else(|| format!("not an object of views: {value}"))?;
        if let Some(other) = map.keys().find(|k| View::from_name(k).is_none()) {
            return Err(format!("`{other}` is not a view (back, front, left, right)"));
        }
        let mut crops = [Window { x: 0.0, y: 0.0, side: 1.0 }; 4];
        for v in View::ALL {
            let entry = map.get(v.name()).ok_or_else(|| format!("no crop for view `{}`", v.name()))?;
            let n: Vec<f32> = entry
                .as_array()
                .filter(|a| a.len() == 3)
                .and_then(|a| a.iter().map(|x| x.as_f64().map(|x| x as f32)).collect())
                .ok_or_else(|| format!("`{}`: expected [x, y, side], got {entry}", v.name()))?;
            crops[v.index()] = Window::new(n[0], n[1], n[2]).map_err(|e| format!("`{}`: {e}", v.name()))?;
        }
        Ok(ViewCrops(crops))
    }
}

/// How a dataset's views are fitted: its zoom, or its cameras' crops (a set
/// names at most one of the two).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Framing {
    pub zoom: Zoom,
    pub crops: Option<ViewCrops>,
}

impl Framing {
    /// The fit of view `v`.
    pub fn fit(&self, v: View) -> Fit {
        match self.crops {
            Some(c) => Fit::Window(c.0[v.index()]),
            None => Fit::Centred(self.zoom),
        }
    }

    /// The framing a dataset's `dataset.json` names (none when it has no
    /// such file or keys); a bad value, or both a zoom and crops, is refused.
    pub fn of_dataset(dir: &Path) -> Result<Framing, DatasetError> {
        let Some((path, value)) = read_metadata(dir)? else { return Ok(Framing::default()) };
        let zoom = Zoom::of_metadata(&path, &value)?;
        let bad = |message: String| DatasetError::BadMetadata { path: path.clone(), message };
        let crops = match value.get(CROPS_KEY) {
            None => None,
            Some(v) => Some(ViewCrops::from_json(v).map_err(|e| bad(format!("`{CROPS_KEY}`: {e}")))?),
        };
        if crops.is_some() && zoom != Zoom::NONE {
            return Err(bad(format!(
                "it names both `{}` and `{CROPS_KEY}`: a crop already sets each view's scale, keep one",
                super::read::ZOOM_KEY
            )));
        }
        Ok(Framing { zoom, crops })
    }
}

/// What `find_crops` reads and how wide it cuts.
#[derive(Clone, Copy, Debug)]
pub struct FindOptions {
    /// Captures read, spread evenly over the set.
    pub captures: usize,
    /// The found box's side is multiplied by this (room around the hand).
    pub margin: f32,
}

impl Default for FindOptions {
    fn default() -> Self {
        FindOptions { captures: 200, margin: 1.15 }
    }
}

/// Why the hand could not be found.
#[derive(Debug, thiserror::Error)]
pub enum FindError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{captures} captures are too few to find the hand from (at least {min})")]
    TooFew { captures: usize, min: usize },
    #[error("view `{view}`: its captures differ in size ({a}x{b} and {c}x{d}): one camera, one resolution")]
    Sizes { view: &'static str, a: u32, b: u32, c: u32, d: u32 },
    #[error("view `{view}`: no hand found (the views are flat: no edges stand out of the backdrop)")]
    Flat { view: &'static str },
    #[error(
        "the crops disagree: view `{small}` finds a hand {ratio:.1} times smaller than view `{large}` does; \
         check that camera (covered, out of focus, aimed elsewhere), or crop by hand"
    )]
    Inconsistent { small: &'static str, large: &'static str, ratio: f32 },
}

/// The least captures `find_crops` reads.
pub const MIN_CAPTURES: usize = 8;
/// Width of the edge map the hand is found on (the views are scaled to it).
const MAP_WIDTH: u32 = 96;

/// Each camera's crop to the hand in the dataset in `dir`, from its views'
/// content (no labels needed; the module's docs say how).
pub fn find_crops(dir: &Path, options: &FindOptions) -> Result<ViewCrops, FindError> {
    let rows = read_labels_with(dir, false)?;
    if rows.len() < MIN_CAPTURES {
        return Err(FindError::TooFew { captures: rows.len(), min: MIN_CAPTURES });
    }
    let n = options.captures.clamp(MIN_CAPTURES, rows.len());
    let picked: Vec<&str> = (0..n).map(|i| rows[i * rows.len() / n].capture.as_str()).collect();
    let mut crops = [Window { x: 0.0, y: 0.0, side: 1.0 }; 4];
    for v in View::ALL {
        crops[v.index()] = find_in_view(dir, &picked, v, options.margin)?;
    }
    let sides: Vec<f32> = crops.iter().map(|c| c.side).collect();
    let (small, large) = (0..4)
        .fold((0, 0), |(s, l), i| (if sides[i] < sides[s] { i } else { s }, if sides[i] > sides[l] { i } else { l }));
    let ratio = sides[large] / sides[small];
    if ratio > 2.5 {
        return Err(FindError::Inconsistent { small: View::ALL[small].name(), large: View::ALL[large].name(), ratio });
    }
    Ok(ViewCrops(crops))
}

/// The crop of view `v` over the captures `picked` of `dir`.
fn find_in_view(dir: &Path, picked: &[&str], v: View, margin: f32) -> Result<Window, FindError> {
    let mut size = None;
    let mut map: Vec<f32> = Vec::new();
    let (mut mw, mut mh) = (0usize, 0usize);
    for name in picked {
        let path = find_view(&dir.join(name), v)?;
        let img = image::open(&path)
            .map_err(|e| DatasetError::BadImage { path: path.clone(), message: e.to_string() })?
            .to_luma32f();
        let (w, h) = img.dimensions();
        match size {
            None => {
                size = Some((w, h));
                mw = MAP_WIDTH.min(w) as usize;
                mh = ((h as f32 * mw as f32 / w as f32).round() as usize).max(3);
                map = vec![0.0; mw * mh];
            }
            Some((a, b)) if (a, b) != (w, h) => {
                return Err(FindError::Sizes { view: v.name(), a, b, c: w, d: h });
            }
            _ => {}
        }
        let small = image::imageops::resize(&img, mw as u32, mh as u32, image::imageops::FilterType::Triangle);
        let g = |x: usize, y: usize| small.get_pixel(x as u32, y as u32).0[0];
        for y in 1..mh - 1 {
            for x in 1..mw - 1 {
                let dx = g(x + 1, y) - g(x - 1, y);
                let dy = g(x, y + 1) - g(x, y - 1);
                map[y * mw + x] += (dx * dx + dy * dy).sqrt();
            }
        }
    }
    let (w, h) = size.unwrap_or((1, 1));
    let map = box_blur(&map, mw, mh, 2);
    let mut sorted = map.clone();
    sorted.sort_by(f32::total_cmp);
    let (base, peak) = (sorted[sorted.len() / 2], sorted[sorted.len() - 1]);
    if peak <= base * 1.5 + 1e-6 {
        return Err(FindError::Flat { view: v.name() });
    }
    let threshold = base + 0.2 * (peak - base);
    let mass: Vec<f32> = map.iter().map(|&m| if m > threshold { m - threshold } else { 0.0 }).collect();
    let cols: Vec<f32> = (0..mw).map(|x| (0..mh).map(|y| mass[y * mw + x]).sum()).collect();
    let rows: Vec<f32> = (0..mh).map(|y| mass[y * mw..(y + 1) * mw].iter().sum()).collect();
    let (x0, x1) = middle(&cols, 0.02);
    let (y0, y1) = middle(&rows, 0.02);
    // Map cells to fractions of the view, then a square of the box's larger
    // side (times the margin) about its centre, inside the view.
    let (fx, fy) = (1.0 / mw as f32, 1.0 / mh as f32);
    let (cx, cy) = ((x0 + x1 + 1) as f32 * 0.5 * fx, (y0 + y1 + 1) as f32 * 0.5 * fy);
    let short = w.min(h) as f32;
    let side_px =
        (((x1 + 1 - x0) as f32 * fx * w as f32).max((y1 + 1 - y0) as f32 * fy * h as f32) * margin).min(short);
    let side = (side_px / short).max(Window::MIN_SIDE);
    let x = (cx - 0.5 * side_px / w as f32).clamp(0.0, 1.0 - side_px / w as f32);
    let y = (cy - 0.5 * side_px / h as f32).clamp(0.0, 1.0 - side_px / h as f32);
    // At the precision dataset.json keeps, so a set reads the crop it was given.
    let stored = |v: f32| (v * 1e4).round() / 1e4;
    Window::new(stored(x), stored(y), stored(side)).map_err(|_| FindError::Flat { view: v.name() })
}

/// The first and last index between which all but `tail` of `mass` lies at
/// each end.
fn middle(mass: &[f32], tail: f32) -> (usize, usize) {
    let total: f32 = mass.iter().sum();
    let mut acc = 0.0;
    let mut lo = 0;
    for (i, &m) in mass.iter().enumerate() {
        acc += m;
        if acc > tail * total {
            lo = i;
            break;
        }
    }
    acc = 0.0;
    let mut hi = mass.len() - 1;
    for (i, &m) in mass.iter().enumerate().rev() {
        acc += m;
        if acc > tail * total {
            hi = i;
            break;
        }
    }
    (lo, hi.max(lo))
}

/// `map` (`w` x `h`) averaged over a `2r+1` square around each cell.
fn box_blur(map: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut out = vec![0.0; map.len()];
    for y in 0..h {
        for x in 0..w {
            let (ya, yb, xa, xb) = (y.saturating_sub(r), (y + r).min(h - 1), x.saturating_sub(r), (x + r).min(w - 1));
            let mut s = 0.0;
            for yy in ya..=yb {
                s += map[yy * w + xa..=yy * w + xb].iter().sum::<f32>();
            }
            out[y * w + x] = s / ((yb - ya + 1) * (xb - xa + 1)) as f32;
        }
    }
    out
}

/// Write `crops` into the `dataset.json` of `dir` (made when absent; every
/// other key kept).
pub fn write_crops(dir: &Path, crops: &ViewCrops) -> Result<(), DatasetError> {
    let (path, mut value) = read_metadata(dir)?.unwrap_or_else(|| (dir.join(super::METADATA), serde_json::json!({})));
    let object = value
        .as_object_mut()
        .ok_or_else(|| DatasetError::BadMetadata { path: path.clone(), message: "not a JSON object".into() })?;
    object.insert(CROPS_KEY.into(), crops.to_json());
    let text = serde_json::to_string_pretty(&value).expect("a JSON value prints");
    std::fs::write(&path, text + "\n").map_err(|source| DatasetError::Io { path, source })
}

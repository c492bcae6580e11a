//! Loading a capture dataset: `labels.csv` checked line by line, every view
//! decoded once, in parallel, and kept in memory at the model's input size, so
//! training never decodes a PNG twice.

use super::crop::{Fit, Framing, ViewCrops};
use super::{IMAGE_EXTENSIONS, LABELS, valid_capture_name};
use handcount_core::View;
use image::imageops::FilterType;
use rayon::prelude::*;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// What can be wrong with a dataset. Each names the file, and the line of
/// `labels.csv` where there is one.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: cannot read: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: line {line}: malformed CSV: {message}")]
    Csv { path: PathBuf, line: u64, message: String },
    #[error("{path}: header has no `{column}` column (found: {found})")]
    MissingColumn { path: PathBuf, column: &'static str, found: String },
    #[error("{path}: line {line}: `{name}` is not a valid capture name (letters, digits, `-`, `_`, `.` only)")]
    BadCaptureName { path: PathBuf, line: u64, name: String },
    #[error("{path}: line {line}: capture `{name}` is listed twice (first on line {first})")]
    DuplicateCapture { path: PathBuf, line: u64, name: String, first: u64 },
    #[error("{path}: line {line}: count `{value}` is not a whole number >= 0")]
    BadCount { path: PathBuf, line: u64, value: String },
    #[error("{path}: line {line}: capture `{name}` has no count, but this use needs labelled captures")]
    MissingCount { path: PathBuf, line: u64, name: String },
    #[error("{labels}: line {line}: capture folder {path} does not exist")]
    MissingCapture { labels: PathBuf, line: u64, path: PathBuf },
    #[error("{dir}: no `{view}` view (looked for {view}.png, {view}.jpg, {view}.jpeg)")]
    MissingView { dir: PathBuf, view: &'static str },
    #[error("{path}: cannot decode image: {message}")]
    BadImage { path: PathBuf, message: String },
    #[error(
        "{path}: {message} (tactile.csv holds one line of {} comma-separated readings)",
        crate::sim::tactile::TAXELS
    )]
    BadTactile { path: PathBuf, message: String },
    #[error("{path}: line {line}: {message}")]
    BadObjects { path: PathBuf, line: usize, message: String },
    #[error("view side {size} px is out of range {:?} (--size)", super::VIEW_SIDES)]
    BadViewSide { size: u32 },
    #[error("{path}: header names the `{column}` column twice")]
    DuplicateColumn { path: PathBuf, column: &'static str },
    #[error("{dir}: two `{view}` views ({first} and {second}): keep one")]
    AmbiguousView { dir: PathBuf, view: &'static str, first: String, second: String },
    #[error("{path}: the `{view}` view is not a file")]
    ViewNotAFile { path: PathBuf, view: &'static str },
    #[error("{path}: {message}")]
    BadMetadata { path: PathBuf, message: String },
}

/// One line of `labels.csv`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LabelRow {
    /// Line number in `labels.csv` (the header is line 1).
    pub line: u64,
    pub capture: String,
    pub count: Option<u32>,
    pub shape: Option<String>,
}

/// Read and check `DIR/labels.csv` (which must have a `count` column).
pub fn read_labels(dir: &Path) -> Result<Vec<LabelRow>, DatasetError> {
    read_labels_with(dir, true)
}

/// The same; without `need_counts`, a file with no `count` column lists
/// unlabelled captures (the capture format allows it).
pub(crate) fn read_labels_with(dir: &Path, need_counts: bool) -> Result<Vec<LabelRow>, DatasetError> {
    let path = dir.join(LABELS);
    let text = std::fs::read(&path).map_err(|source| DatasetError::Io { path: path.clone(), source })?;
    parse_labels(&text, &path, need_counts)
}

/// Check the text of a `labels.csv` (`path` names it in errors). Without
/// `need_counts`, a file with no `count` column is accepted.
pub fn parse_labels(text: &[u8], path: &Path, need_counts: bool) -> Result<Vec<LabelRow>, DatasetError> {
    let path = path.to_owned();
    let mut reader = csv::ReaderBuilder::new().trim(csv::Trim::All).flexible(false).from_reader(text);
    let csv_err = |e: csv::Error, path: &Path| DatasetError::Csv {
        path: path.to_owned(),
        line: e.position().map(|p| p.line()).unwrap_or(1),
        message: e.to_string(),
    };
    let headers = reader.headers().map_err(|e| csv_err(e, &path))?.clone();
    let named = |h: &str, name: &str| h.trim_start_matches('\u{feff}') == name;
    for column in ["capture", "count", "shape"] {
        if headers.iter().filter(|h| named(h, column)).count() > 1 {
            return Err(DatasetError::DuplicateColumn { path, column });
        }
    }
    let col = |name: &'static str| headers.iter().position(|h| named(h, name));
    let found = || headers.iter().collect::<Vec<_>>().join(",");
    let capture_col = col("capture").ok_or_else(|| DatasetError::MissingColumn {
        path: path.clone(),
        column: "capture",
        found: found(),
    })?;
    let count_col = col("count");
    if count_col.is_none() && need_counts {
        return Err(DatasetError::MissingColumn { path, column: "count", found: found() });
    }
    let shape_col = col("shape");

    let mut rows = Vec::new();
    let mut seen: HashMap<String, u64> = HashMap::new();
    for record in reader.records() {
        let record = record.map_err(|e| csv_err(e, &path))?;
        let line = record.position().map(|p| p.line()).unwrap_or(0);
        let name = record.get(capture_col).unwrap_or("").to_string();
        if !valid_capture_name(&name) {
            return Err(DatasetError::BadCaptureName { path, line, name });
        }
        if let Some(&first) = seen.get(&name) {
            return Err(DatasetError::DuplicateCapture { path, line, name, first });
        }
        seen.insert(name.clone(), line);
        let raw = count_col.and_then(|c| record.get(c)).unwrap_or("");
        let count = if raw.is_empty() {
            None
        } else {
            // Digits only: Rust's parser would take `+2`.
            let digits = raw.len() <= 9 && raw.bytes().all(|b| b.is_ascii_digit());
            let bad = || DatasetError::BadCount { path: path.clone(), line, value: raw.to_string() };
            Some(if digits { raw.parse::<u32>().map_err(|_| bad())? } else { return Err(bad()) })
        };
        let shape = shape_col.and_then(|c| record.get(c)).filter(|s| !s.is_empty()).map(str::to_string);
        rows.push(LabelRow { line, capture: name, count, shape });
    }
    Ok(rows)
}

/// How to load a dataset.
#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// Side of the square each view is resized to.
    pub size: u32,
    /// Fail on captures without a count.
    pub require_counts: bool,
    /// Skip captures whose folder or views are missing or broken, and list
    /// them in [`Dataset::skipped`], instead of failing.
    pub skip_bad: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions { size: 64, require_counts: true, skip_bad: false }
    }
}

/// A dataset held in memory (`Default`: empty, for sets built in memory).
#[derive(Clone, Debug, Default)]
pub struct Dataset {
    pub root: PathBuf,
    pub size: u32,
    pub rows: Vec<LabelRow>,
    /// Per capture, the four views in [`View::ALL`] order, each `size * size * 3` RGB8 bytes.
    pub pixels: Vec<[Vec<u8>; 4]>,
    /// Per capture, per view, where each held object is: known for
    /// simulated captures (made in memory, or a folder's `objects.csv` in
    /// every capture), `None` otherwise.
    pub objects: Option<Vec<[Vec<super::ObjectMark>; 4]>>,
    /// Per capture, per object (in the order of [`Self::objects`]), its
    /// place in the scene ([`crate::sim::Capture::places`]): known only for
    /// captures simulated in memory (`objects.csv` does not say it).
    pub places: Option<Vec<Vec<[f32; 3]>>>,
    /// Per capture, its tactile readings ([`crate::sim::tactile::TAXELS`]):
    /// from the simulator, or a folder's `tactile.csv` when every capture
    /// has one; `None` otherwise.
    pub tactile: Option<Vec<Vec<f32>>>,
    /// The zoom its `dataset.json` names ([`Zoom`]), applied to every view.
    pub zoom: Zoom,
    /// Each camera's crop its `dataset.json` names ([`super::crop`]), applied instead of the zoom.
    pub crops: Option<ViewCrops>,
    /// Views cut to a smaller square: not square, or zoomed ([`ViewFit`]).
    pub cropped_views: usize,
    /// Views of another side than `size`, resized to it.
    pub resized_views: usize,
    /// Capture folders in the dataset that `labels.csv` does not list.
    pub unlisted_folders: usize,
    /// Captures left out under [`LoadOptions::skip_bad`], with why.
    pub skipped: Vec<(String, String)>,
    pub load_time: Duration,
}

impl Dataset {
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// What the dataset holds, as a short text: the number of captures and a
    /// CRC-32 over their names, counts and decoded pixels. A training run's
    /// checkpoint records it, so `--resume` on other captures is refused.
    pub fn fingerprint(&self) -> String {
        let mut h = crc32fast::Hasher::new();
        for (row, views) in self.rows.iter().zip(&self.pixels) {
            h.update(row.capture.as_bytes());
            h.update(&[0]);
            h.update(&row.count.map_or(u32::MAX, |c| c).to_le_bytes());
            for v in views {
                h.update(v);
            }
        }
        format!("{} captures at {} px, crc32 {:08x}", self.len(), self.size, h.finalize())
    }

    /// The object shape the captures name in their `shape` column (the first
    /// row that names a known one), if any.
    pub fn shape(&self) -> Option<crate::sim::ObjectShape> {
        self.rows.iter().find_map(|r| {
            r.shape.as_deref().and_then(|name| crate::sim::ObjectShape::ALL.into_iter().find(|s| s.name() == name))
        })
    }

    /// Bytes of image data held.
    pub fn bytes(&self) -> usize {
        self.pixels.len() * 4 * (self.size * self.size * 3) as usize
    }
}

/// The file holding view `view` of the capture in `dir`.
pub fn find_view(dir: &Path, view: View) -> Result<PathBuf, DatasetError> {
    let present: Vec<PathBuf> =
        IMAGE_EXTENSIONS.iter().map(|ext| dir.join(format!("{}.{ext}", view.name()))).filter(|p| p.exists()).collect();
    let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    match present.as_slice() {
        [] => Err(DatasetError::MissingView { dir: dir.to_owned(), view: view.name() }),
        [one] if one.is_file() => Ok(one.clone()),
        [one] => Err(DatasetError::ViewNotAFile { path: one.clone(), view: view.name() }),
        [first, second, ..] => Err(DatasetError::AmbiguousView {
            dir: dir.to_owned(),
            view: view.name(),
            first: name(first),
            second: name(second),
        }),
    }
}

/// How a decoded view became the model's `size` x `size` input, by the
/// capture format's policy (docs/CAPTURE_FORMAT.md): a view that is not
/// square is cut to its centred square (of which a set's [`Zoom`] keeps the
/// centred `1 / zoom`), then any view of another side is resized with a
/// triangle filter. Why a crop and not a letterbox: the
/// cameras aim at the grasp, so the hand and its objects stay whole, they
/// keep their proportions (a stretch would make a ball an ellipse), and a
/// camera with the training views' vertical field of view keeps their size in
/// pixels (bars would shrink them and frame them in something the model never
/// saw). Readers report what they did ([`Dataset::cropped_views`], the notes
/// of `handcount count`), so nothing is cropped silently.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ViewFit {
    /// The image's size as decoded, `(width, height)`.
    pub from: (u32, u32),
    /// The square kept, `(x0, y0, side)` in the decoded image's pixels.
    pub window: (u32, u32, u32),
    /// Whether it was cut: not square, or zoomed ([`Zoom`]).
    pub cropped: bool,
    /// Whether it was resized to the model's side.
    pub resized: bool,
}

impl ViewFit {
    /// Where a point of the decoded image lands in the fitted view of side
    /// `size` (the object marks of `objects.csv` move with their view).
    pub fn map(&self, size: u32, [x, y]: [f32; 2]) -> [f32; 2] {
        let (x0, y0, side) = self.window;
        let scale = size as f32 / side as f32;
        [(x - x0 as f32) * scale, (y - y0 as f32) * scale]
    }
}

/// How much of each view's centred square a reader keeps before it resizes:
/// `1 / zoom` of its side, so a zoom of 1.15 undoes cameras that see 15 %
/// wider than the simulator's (the models count partly by an object's size
/// in pixels; docs/lab/shifted-look.md, "Which part of the look costs the points").
/// One factor per recorded set: `"view_zoom"` in its `dataset.json`
/// ([`ZOOM_KEY`]), or `--zoom` for the commands that read one capture
/// folder. 1 (the default) keeps the whole square.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Zoom(f32);

/// The key of [`Zoom`] in a dataset's `dataset.json`.
pub const ZOOM_KEY: &str = "view_zoom";

impl Zoom {
    /// No zoom: the whole centred square.
    pub const NONE: Zoom = Zoom(1.0);
    /// The largest zoom a reader takes (a quarter of the side).
    pub const MAX: f32 = 4.0;

    /// A zoom of `factor`, refused outside `1..=MAX` (a zoom below 1 would
    /// need pixels the camera did not record).
    pub fn new(factor: f32) -> Result<Zoom, String> {
        if factor.is_finite() && (1.0..=Self::MAX).contains(&factor) {
            Ok(Zoom(factor))
        } else {
            Err(format!("a view zoom must be a number from 1 to {} (got {factor})", Self::MAX))
        }
    }

    pub fn factor(self) -> f32 {
        self.0
    }

    /// The side kept of a square of side `side`: at least one pixel.
    pub(crate) fn keep(self, side: u32) -> u32 {
        ((side as f32 / self.0).round() as u32).clamp(1, side)
    }

    /// The zoom a dataset's `dataset.json` names (`"view_zoom"`), or
    /// [`Zoom::NONE`] when it has no such file or key.
    pub fn of_dataset(dir: &Path) -> Result<Zoom, DatasetError> {
        match read_metadata(dir)? {
            Some((path, value)) => Zoom::of_metadata(&path, &value),
            None => Ok(Zoom::NONE),
        }
    }

    /// The zoom the metadata `value` (read from `path`) names.
    pub(crate) fn of_metadata(path: &Path, value: &serde_json::Value) -> Result<Zoom, DatasetError> {
        let bad = |message: String| DatasetError::BadMetadata { path: path.to_owned(), message };
        match value.get(ZOOM_KEY) {
            None => Ok(Zoom::NONE),
            Some(v) => {
                let factor = v.as_f64().ok_or_else(|| bad(format!("`{ZOOM_KEY}` is not a number: {v}")))?;
                Zoom::new(factor as f32).map_err(|e| bad(format!("`{ZOOM_KEY}`: {e}")))
            }
        }
    }
}

/// A dataset's `dataset.json`, parsed, and its path; `None` when it has none.
pub(crate) fn read_metadata(dir: &Path) -> Result<Option<(PathBuf, serde_json::Value)>, DatasetError> {
    let path = dir.join(super::METADATA);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(DatasetError::Io { path, source }),
    };
    match serde_json::from_str(&text) {
        Ok(value) => Ok(Some((path, value))),
        Err(e) => Err(DatasetError::BadMetadata { path, message: format!("not JSON: {e}") }),
    }
}

impl Default for Zoom {
    fn default() -> Self {
        Zoom::NONE
    }
}

impl std::fmt::Display for Zoom {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)
    }
}

impl std::str::FromStr for Zoom {
    type Err = String;
    fn from_str(s: &str) -> Result<Zoom, String> {
        Zoom::new(s.trim().parse::<f32>().map_err(|_| format!("`{s}` is not a number"))?)
    }
}

/// `img` fitted to `size` x `size` ([`ViewFit`]'s policy): its centred
/// square, of which `zoom` keeps the centred `1 / zoom`, resized.
pub fn fit_view(img: image::RgbImage, size: u32, fit: impl Into<Fit>) -> (image::RgbImage, ViewFit) {
    let (w, h) = img.dimensions();
    let window = fit.into().window(w, h);
    let side = window.2;
    let cropped = side != w || side != h;
    let img = if cropped { image::imageops::crop_imm(&img, window.0, window.1, side, side).to_image() } else { img };
    let resized = side != size;
    let img = if resized { image::imageops::resize(&img, size, size, FilterType::Triangle) } else { img };
    (img, ViewFit { from: (w, h), window, cropped, resized })
}

/// Decode one image file to RGB8 at `size` x `size` ([`ViewFit`]'s policy).
pub fn decode_view(path: &Path, size: u32, fit: impl Into<Fit>) -> Result<Vec<u8>, DatasetError> {
    Ok(decode_view_fitted(path, size, fit)?.0)
}

/// [`decode_view`], and how the view was fitted.
pub fn decode_view_fitted(path: &Path, size: u32, fit: impl Into<Fit>) -> Result<(Vec<u8>, ViewFit), DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io { path: path.to_owned(), source })?;
    decode_view_bytes_fitted(&bytes, path, size, fit.into())
}

/// Decode an image file's bytes (`path` names it in errors) to RGB8 at
/// `size` x `size` ([`ViewFit`]'s policy).
pub fn decode_view_bytes(bytes: &[u8], path: &Path, size: u32, fit: impl Into<Fit>) -> Result<Vec<u8>, DatasetError> {
    Ok(decode_view_bytes_fitted(bytes, path, size, fit.into())?.0)
}

fn decode_view_bytes_fitted(
    bytes: &[u8],
    path: &Path,
    size: u32,
    fit: Fit,
) -> Result<(Vec<u8>, ViewFit), DatasetError> {
    if !super::VIEW_SIDES.contains(&size) {
        return Err(DatasetError::BadViewSide { size });
    }
    let bad = |message: String| DatasetError::BadImage { path: path.to_owned(), message };
    let img = image::load_from_memory(bytes).map_err(|e| bad(e.to_string()))?.to_rgb8();
    let (img, fit) = fit_view(img, size, fit);
    Ok((img.into_raw(), fit))
}

/// A capture's four views, how each was fitted, its tactile readings and
/// its objects' marks if it has them.
type Decoded = ([Vec<u8>; 4], [Option<ViewFit>; 4], Option<Vec<f32>>, Option<[Vec<super::ObjectMark>; 4]>);

/// The object marks of a capture's `objects.csv` (the simulator's ground
/// truth, docs/CAPTURE_FORMAT.md), each view's moved as its view was fitted
/// (`fits`: cut to its centred square, zoomed, then scaled to `size`); `None` when
/// the capture has none.
pub fn read_objects(
    dir: &Path,
    fits: &[Option<ViewFit>; 4],
    size: u32,
) -> Result<Option<[Vec<super::ObjectMark>; 4]>, DatasetError> {
    let path = dir.join("objects.csv");
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(DatasetError::Io { path, source }),
    };
    let bad = |line: usize, message: String| DatasetError::BadObjects { path: path.clone(), line, message };
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').map(str::trim).collect();
    let column =
        |name: &str| header.iter().position(|h| *h == name).ok_or_else(|| bad(1, format!("no `{name}` column")));
    let [view, object, visible, cx, cy, x0, y0, x1, y1] =
        ["view", "object", "visible_fraction", "centre_x", "centre_y", "x0", "y0", "x1", "y1"].map(column);
    let (view, object, visible, cx, cy) = (view?, object?, visible?, cx?, cy?);
    let corners = [x0?, y0?, x1?, y1?];
    let mut marks: [Vec<(usize, super::ObjectMark)>; 4] = Default::default();
    for (k, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let n = k + 2;
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        let cell = |i: usize| cells.get(i).copied().unwrap_or("");
        let number = |i: usize| cell(i).parse::<f32>().map_err(|_| bad(n, format!("`{}` is not a number", cell(i))));
        let v = View::ALL
            .into_iter()
            .find(|v| v.name() == cell(view))
            .ok_or_else(|| bad(n, format!("`{}` is not a view", cell(view))))?;
        let index =
            cell(object).parse::<usize>().map_err(|_| bad(n, format!("`{}` is not an object index", cell(object))))?;
        let bbox = if corners.iter().all(|&i| cell(i).is_empty()) {
            None
        } else {
            let mut b = [0.0f32; 4];
            for (slot, &i) in b.iter_mut().zip(&corners) {
                *slot = number(i)?;
            }
            Some(b)
        };
        // Where the view was cut and how much it was scaled.
        let at = |x: f32, y: f32| fits[v.index()].map_or([x, y], |fit| fit.map(size, [x, y]));
        let [px, py] = at(number(cx)?, number(cy)?);
        let bbox = bbox.map(|[a, b, c, d]| {
            let ([a, b], [c, d]) = (at(a, b), at(c, d));
            [a, b, c, d]
        });
        marks[v.index()].push((index, super::ObjectMark { centre: [px, py], visible: number(visible)?, bbox }));
    }
    Ok(Some(marks.map(|mut view| {
        view.sort_by_key(|(k, _)| *k);
        view.into_iter().map(|(_, m)| m).collect()
    })))
}

/// The readings of a capture's `tactile.csv`, `None` when it has none.
pub fn read_tactile(dir: &Path) -> Result<Option<Vec<f32>>, DatasetError> {
    let path = dir.join("tactile.csv");
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => return Err(DatasetError::Io { path, source }),
    };
    let bad = |message: String| DatasetError::BadTactile { path: path.clone(), message };
    let values = text
        .trim()
        .split(',')
        .map(|v| {
            v.trim().parse::<f32>().ok().filter(|x| x.is_finite()).ok_or_else(|| bad(format!("`{v}` is not a number")))
        })
        .collect::<Result<Vec<f32>, _>>()?;
    if values.len() != crate::sim::tactile::TAXELS {
        return Err(bad(format!("{} readings", values.len())));
    }
    Ok(Some(values))
}

fn load_capture(
    root: &Path,
    labels: &Path,
    row: &LabelRow,
    size: u32,
    framing: &Framing,
) -> Result<Decoded, DatasetError> {
    let dir = root.join(&row.capture);
    if !dir.is_dir() {
        return Err(DatasetError::MissingCapture { labels: labels.to_owned(), line: row.line, path: dir });
    }
    let mut views: [Vec<u8>; 4] = Default::default();
    let mut fits = [None; 4];
    for v in View::ALL {
        let (pixels, fit) = decode_view_fitted(&find_view(&dir, v)?, size, framing.fit(v))?;
        (views[v.index()], fits[v.index()]) = (pixels, Some(fit));
    }
    let objects = read_objects(&dir, &fits, size)?;
    Ok((views, fits, read_tactile(&dir)?, objects))
}

/// Load the dataset in `dir`: check `labels.csv`, decode every listed capture.
pub fn load(dir: &Path, options: &LoadOptions) -> Result<Dataset, DatasetError> {
    if !super::VIEW_SIDES.contains(&options.size) {
        return Err(DatasetError::BadViewSide { size: options.size });
    }
    let start = Instant::now();
    let rows = read_labels_with(dir, options.require_counts)?;
    let labels = dir.join(LABELS);
    if let Some(r) = rows.iter().find(|r| options.require_counts && r.count.is_none()) {
        return Err(DatasetError::MissingCount { path: labels, line: r.line, name: r.capture.clone() });
    }
    let framing = Framing::of_dataset(dir)?;
    let decoded: Vec<Result<Decoded, DatasetError>> =
        rows.par_iter().map(|row| load_capture(dir, &labels, row, options.size, &framing)).collect();

    let mut kept_rows = Vec::with_capacity(rows.len());
    let mut pixels = Vec::with_capacity(rows.len());
    let mut tactile = Vec::with_capacity(rows.len());
    let mut objects = Vec::with_capacity(rows.len());
    let mut skipped = Vec::new();
    let (mut cropped_views, mut resized_views) = (0, 0);
    for (row, result) in rows.into_iter().zip(decoded) {
        match result {
            Ok((p, fits, t, o)) => {
                kept_rows.push(row);
                pixels.push(p);
                tactile.push(t);
                objects.push(o);
                cropped_views += fits.iter().flatten().filter(|f| f.cropped).count();
                resized_views += fits.iter().flatten().filter(|f| f.resized).count();
            }
            Err(e) if options.skip_bad => skipped.push((row.capture, e.to_string())),
            Err(e) => return Err(e),
        }
    }

    let listed: HashSet<&str> =
        kept_rows.iter().map(|r| r.capture.as_str()).chain(skipped.iter().map(|s| s.0.as_str())).collect();
    let entries = std::fs::read_dir(dir).map_err(|source| DatasetError::Io { path: dir.to_owned(), source })?;
    let unlisted_folders = entries
        .filter_map(Result::ok)
        .filter(|e| e.path().is_dir() && !listed.contains(e.file_name().to_string_lossy().as_ref()))
        .count();

    Ok(Dataset {
        root: dir.to_owned(),
        size: options.size,
        rows: kept_rows,
        pixels,
        objects: objects.into_iter().collect::<Option<Vec<_>>>().filter(|o| !o.is_empty()),
        // objects.csv says where each object shows in each view, not where it is.
        places: None,
        tactile: tactile.into_iter().collect::<Option<Vec<_>>>().filter(|t| !t.is_empty()),
        zoom: framing.zoom,
        crops: framing.crops,
        cropped_views,
        resized_views,
        unlisted_folders,
        skipped,
        load_time: start.elapsed(),
    })
}

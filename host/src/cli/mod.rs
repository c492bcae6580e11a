//! Subcommands, one file each: parse, call the library, print.

mod bench;
mod calibrate;
mod check;
mod count;
mod demo;
mod eval;
mod export;
mod export_onnx;
mod fine_tune;
mod frames;
mod preview;
mod second_look;
mod simulate;
mod train;
mod verify;

use clap::{Parser, Subcommand};

/// `--zoom`, for the commands that read one capture folder (a dataset names
/// its zoom in its `dataset.json`: `"view_zoom"`).
#[derive(clap::Args, Debug, Clone)]
pub struct ZoomArg {
    /// Keep the centred 1/ZOOM of each view's square before resizing (1 to
    /// 4): for cameras that see wider than the simulator's, whose objects
    /// come out smaller than any the model trained on and are under-counted
    /// (1.15 undoes 15 % wider; docs/CAPTURE_FORMAT.md, "Images").
    #[arg(long, default_value_t = handcount::dataset::Zoom::NONE, conflicts_with = "crops_from")]
    pub zoom: handcount::dataset::Zoom,
    /// Crop each view as this dataset's cameras are cropped (`"view_crops"`
    /// in its `dataset.json`, written by `handcount calibrate`): the set
    /// recorded in the same cell.
    #[arg(long)]
    pub crops_from: Option<std::path::PathBuf>,
}

impl ZoomArg {
    /// How each view is fitted: the zoom, or the named set's crops (refused
    /// when that set has none).
    pub fn framing(&self) -> anyhow::Result<handcount::dataset::crop::Framing> {
        use handcount::dataset::crop::Framing;
        let Some(dir) = &self.crops_from else {
            return Ok(Framing { zoom: self.zoom, crops: None });
        };
        let framing = Framing::of_dataset(dir)?;
        anyhow::ensure!(
            framing.crops.is_some(),
            "--crops-from {}: its dataset.json has no `{}`; run `handcount calibrate {}` first",
            dir.display(),
            handcount::dataset::crop::CROPS_KEY,
            dir.display()
        );
        Ok(framing)
    }
}

/// Count the objects a robot hand is holding, from four camera views.
///
/// The data path: `simulate` makes four-view grasp captures in the capture
/// format (docs/CAPTURE_FORMAT.md), `preview` draws a contact sheet of any
/// capture dataset, `check` loads one as training does and reports on it,
/// `train` and `eval` make and score a float model (`fine-tune`
/// adapts a shipped one to your cell's captures and exports it), `export` quantizes it to
/// the int8 blob the no_std core runs (`export-onnx` writes it as ONNX),
/// `count` and `verify` run it, `bench`
/// times it, `frames` feeds a capture to the firmware image, `demo` runs the
/// whole job on this machine.
#[derive(Parser, Debug)]
#[command(name = "handcount", version, about, long_about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    Demo(demo::Args),
    Simulate(simulate::Args),
    SecondLook(second_look::Args),
    Preview(preview::Args),
    Check(check::Args),
    Calibrate(calibrate::Args),
    Train(Box<train::Args>),
    FineTune(fine_tune::Args),
    Eval(eval::Args),
    Export(export::Args),
    ExportOnnx(export_onnx::Args),
    Count(count::Args),
    Verify(verify::Args),
    Bench(bench::Args),
    Frames(frames::Args),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::SecondLook(a) => second_look::run(a),
        Command::Preview(a) => preview::run(a),
        Command::Check(a) => check::run(a),
        Command::Calibrate(a) => calibrate::run(a),
        Command::Train(a) => train::run(*a),
        Command::FineTune(a) => fine_tune::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Export(a) => export::run(a),
        Command::ExportOnnx(a) => export_onnx::run(a),
        Command::Count(a) => count::run(a),
        Command::Verify(a) => verify::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Frames(a) => frames::run(a),
    }
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// An error and its causes on one line, `outer: cause: ...`, leaving out a
/// cause its outer message already ends with (many errors, ours and the
/// crates', print their source in their own text too; `{e:#}` said
/// "cannot read: No such file or directory (os error 2): No such file or
/// directory (os error 2)").
pub fn error_text(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !text.ends_with(&c) {
            text.push_str(": ");
            text.push_str(&c);
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::error_text;

    #[test]
    fn an_error_prints_each_cause_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = handcount::dataset::DatasetError::Io { path: "x/labels.csv".into(), source: io };
        let e = anyhow::Error::new(e).context("loading the calibration set");
        assert_eq!(error_text(&e), "loading the calibration set: x/labels.csv: cannot read: no such file");
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_text(&plain), "outer: inner");
    }
}

//! Would an ensemble count better? Each float model's accuracy on a capture
//! set, then that of their averaged softmax (docs/lab/ensemble.md).
//!
//! cargo run --release -p handcount --example ensemble -- SET PRIOR MODEL.bpk MODEL.bpk...
//! (PRIOR: `none`, or a count prior as `--counts` spells it, e.g. `paper`)
use burn::module::Module;
use handcount::dataset::{LoadOptions, load};
use handcount::sim::CountSpec;
use handcount::train::data::{Augment, batch};
use handcount::train::{Backend, load_with_prior, trained_run};
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 3, "usage: ensemble SET PRIOR MODEL.bpk MODEL.bpk...");
    let data = PathBuf::from(&args[0]);
    let prior: Option<CountSpec> =
        if args[1] == "none" { None } else { Some(args[1].parse().map_err(|e| anyhow::anyhow!("{e:?}"))?) };
    let device = Backend::Flex.device();
    let mut sum: Option<Vec<Vec<f32>>> = None;
    let mut truth = vec![];
    for m in &args[2..] {
        let path = PathBuf::from(m);
        let (config, _) = trained_run(&path)?;
        let set =
            load(&data, &LoadOptions { size: config.view_size(), require_counts: true, ..LoadOptions::default() })?;
        let model = load_with_prior(&path, &config, prior.as_ref(), set.shape(), &device)?;
        let valid = model.valid();
        let inner = device.clone().inner();
        let mut rng = handcount::sim::capture_rng(0, 0);
        let idx: Vec<usize> = (0..set.rows.len()).collect();
        truth = idx.iter().map(|&i| set.rows[i].count.unwrap_or(0)).collect();
        let mut probs = vec![];
        for chunk in idx.chunks(64) {
            let x = batch(&set, config.views, chunk, Augment::NONE, &mut rng, &inner);
            let p = burn::tensor::activation::softmax(valid.forward(x), 1);
            let flat: Vec<f32> = p.into_data().iter::<f32>().collect();
            probs.extend(flat.chunks(config.max_count() + 1).map(|r| r.to_vec()));
        }
        let acc = probs.iter().zip(&truth).filter(|(p, t)| argmax(p) == **t).count() as f64 / truth.len() as f64;
        println!("{m}: {:.2} %", acc * 100.0);
        sum = Some(match sum {
            None => probs,
            Some(s) => s.iter().zip(&probs).map(|(a, b)| a.iter().zip(b).map(|(x, y)| x + y).collect()).collect(),
        });
    }
    let s = sum.unwrap_or_default();
    let pred: Vec<u32> = s.iter().map(|p| argmax(p)).collect();
    let right = pred.iter().zip(&truth).filter(|(p, t)| p == t).count();
    let over = pred.iter().zip(&truth).filter(|(p, t)| p > t).count();
    println!(
        "ensemble: {:.2} %  over {:.2} %",
        right as f64 * 100.0 / truth.len() as f64,
        over as f64 * 100.0 / truth.len() as f64
    );
    Ok(())
}

fn argmax(p: &[f32]) -> u32 {
    let mut best = 0;
    for (i, &v) in p.iter().enumerate() {
        if v > p[best] {
            best = i;
        }
    }
    best as u32
}

//! `tune.csv`: one row per trial — its settings, validation MSE per horizon, the device
//! figures (when a profile is set), the status and the seconds it took.

use super::trial::{Phase, Status, Trial};
use crate::fit::config::Stage1Method;

/// The CSV of `trials` (horizons 1..`k`), the chosen trial marked.
pub fn tune_csv(trials: &[Trial], k: usize, chosen: usize) -> Result<Vec<u8>, csv::Error> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut header: Vec<String> = [
        "trial",
        "bracket",
        "phase",
        "epochs",
        "p",
        "lambda",
        "lambda_filter",
        "num_freqs",
        "past",
        "bandwidth_percentile",
        "method",
        "increments",
        "history_linear",
        "linear",
        "orthogonal_features",
        "recursive",
        "filter",
        "learning_rate",
        "weight_decay",
        "batch",
        "refine_scope",
        "status",
        "val_mse_mean",
    ]
    .map(String::from)
    .to_vec();
    header.extend((1..=k).map(|h| format!("val_mse_h{h}")));
    header.extend(
        [
            "flash_bytes",
            "ram_bytes",
            "step_us",
            "seconds",
            "chosen",
            "note",
        ]
        .map(String::from),
    );
    w.write_record(&header)?;
    for t in trials {
        let c = &t.config;
        let r = c.refine.as_ref();
        let opt = |x: Option<String>| x.unwrap_or_default();
        let mut row = vec![
            t.id.to_string(),
            t.bracket.to_string(),
            match t.phase {
                Phase::Screen => "screen".into(),
                Phase::Rung(i) => format!("rung{}", i + 1),
            },
            r.map_or(0, |r| r.iterations).to_string(),
            c.p.to_string(),
            c.lambda.to_string(),
            c.lambda_filter.to_string(),
            c.num_freqs.to_string(),
            c.past.to_string(),
            c.bandwidth_percentile.to_string(),
            match c.method {
                Stage1Method::Joint => "joint".into(),
                Stage1Method::Conditional => "conditional".into(),
            },
            c.increments.to_string(),
            c.history_linear.to_string(),
            c.linear.as_ref().map_or(0, |l| l.lags).to_string(),
            c.orthogonal_features.to_string(),
            c.linear
                .as_ref()
                .and_then(|l| l.recursive.as_ref())
                .map_or(0, |r| r.features)
                .to_string(),
            c.bilinear
                .as_ref()
                .map_or("kbr".into(), |b| format!("bilinear:{}", b.rank)),
            opt(r.map(|r| r.learning_rate.to_string())),
            opt(r.map(|r| r.weight_decay.to_string())),
            opt(r.map(|r| r.batch.to_string())),
            opt(r.map(|r| format!("{:?}", r.scope).to_lowercase())),
            t.status.word().into(),
            if t.val_mean.is_finite() {
                format!("{:e}", t.val_mean)
            } else {
                String::new()
            },
        ];
        row.extend((0..k).map(|h| t.val_mse.get(h).map_or(String::new(), |v| format!("{v:e}"))));
        let d = t.device.as_ref();
        row.extend([
            opt(d.map(|d| d.flash.to_string())),
            opt(d.map(|d| d.ram.to_string())),
            opt(d.map(|d| format!("{:.1}", d.step_us))),
            format!("{:.3}", t.seconds),
            (t.id == chosen).to_string(),
            match &t.status {
                Status::DoesNotFit(why) | Status::Failed(why) => why.clone(),
                _ => String::new(),
            },
        ]);
        w.write_record(&row)?;
    }
    w.into_inner().map_err(|e| csv::Error::from(e.into_error()))
}

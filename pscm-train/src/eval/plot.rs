//! Plots people look at: the learning curve of a refinement (SVG), the benchmark's MSE against
//! horizon, forecast-vs-truth traces and control returns against iteration (PNG, text in the
//! embedded DejaVu Sans so that no system font is needed). Loss and MSE axes are log10,
//! labelled in loss units.

use crate::refine::CurvePoint;
use plotters::prelude::*;

/// The learning curve (training and validation loss per epoch, log scale) as SVG text.
pub fn learning_curve_svg(curve: &[CurvePoint], title: &str) -> Result<String, String> {
    ensure_font()?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (800, 480)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let values: Vec<f64> = curve
            .iter()
            .flat_map(|c| std::iter::once(c.train_loss).chain(c.val_loss))
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        let lo = values
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .max(1e-12);
        let hi = values.iter().copied().fold(0.0f64, f64::max).max(lo * 1.01);
        let last = curve.last().map(|c| c.iteration).unwrap_or(1).max(1);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(0usize..last, (lo * 0.9).log10()..(hi * 1.1).log10())
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .y_labels(10)
            .y_label_formatter(&|v| format!("{:.4}", 10f64.powf(*v)))
            .x_desc("epoch")
            .y_desc("loss (MSE summed over horizons)")
            .draw()
            .map_err(|e| e.to_string())?;
        let train: Vec<(usize, f64)> = curve
            .iter()
            .filter(|c| c.train_loss.is_finite() && c.train_loss > 0.0)
            .map(|c| (c.iteration, c.train_loss.log10()))
            .collect();
        chart
            .draw_series(LineSeries::new(train, &BLUE))
            .map_err(|e| e.to_string())?
            .label("train")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
        let val: Vec<(usize, f64)> = curve
            .iter()
            .filter_map(|c| {
                c.val_loss
                    .filter(|v| v.is_finite() && *v > 0.0)
                    .map(|v| (c.iteration, v.log10()))
            })
            .collect();
        if !val.is_empty() {
            chart
                .draw_series(LineSeries::new(val, &RED))
                .map_err(|e| e.to_string())?
                .label("validation")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// The learning curve as CSV: `iteration,train_loss,val_loss,learning_rate`.
pub fn learning_curve_csv(curve: &[CurvePoint]) -> String {
    let mut s = String::from("iteration,train_loss,val_loss,learning_rate\n");
    for c in curve {
        let val = c.val_loss.map(|v| format!("{v:?}")).unwrap_or_default();
        s.push_str(&format!(
            "{},{:?},{val},{:?}\n",
            c.iteration, c.train_loss, c.learning_rate
        ));
    }
    s
}

/// A series of (x, y) points with its label.
pub type Series = (String, Vec<(f64, f64)>);

/// One panel of forecast-vs-truth traces: the truth of one coordinate of one test trajectory
/// and each model's forecast of it made `horizon` steps earlier.
#[derive(Clone, Debug)]
pub struct TracePanel {
    /// Title (trajectory, coordinate, horizon).
    pub title: String,
    /// The observed coordinate, (t, o_t).
    pub truth: Vec<(f64, f64)>,
    /// Per model, (t, ô_t) of the forecast made at t − horizon + 1.
    pub models: Vec<Series>,
}

/// Registers the embedded DejaVu Sans for the bitmap backend (once; SVG output needs no font
/// file but shares the text layout).
fn ensure_font() -> Result<(), String> {
    static FONT: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    FONT.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .map_err(|_| "embedded DejaVu Sans is not a valid font".to_string())
    })
    .clone()
}

/// Distinct colours for up to ten models, then repeating.
fn palette(i: usize) -> RGBColor {
    const C: [RGBColor; 10] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    C[i % C.len()]
}

/// Encodes an RGB buffer as PNG bytes.
fn encode_png(rgb: &[u8], (w, h): (u32, u32)) -> Result<Vec<u8>, String> {
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        // Plots are large flat areas: per-row filter choice and strong deflate shrink them
        // several-fold.
        enc.set_compression(png::Compression::Best);
        enc.set_adaptive_filter(png::AdaptiveFilterType::Adaptive);
        let mut writer = enc.write_header().map_err(|e| e.to_string())?;
        writer.write_image_data(rgb).map_err(|e| e.to_string())?;
    }
    Ok(bytes)
}

/// MSE against horizon for every model, log axis, with the min–max band over seeds drawn as
/// error bars when given (the paper's Figure 1a layout), as PNG bytes.
pub fn mse_vs_horizon_png(
    report: &crate::eval::report::Report,
    title: &str,
) -> Result<Vec<u8>, String> {
    ensure_font()?;
    let size = (960u32, 600u32);
    let mut rgb = vec![0u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let values: Vec<f64> = report
            .models
            .iter()
            .flat_map(|m| {
                m.mse
                    .iter()
                    .chain(m.mse_min.iter().flatten())
                    .chain(m.mse_max.iter().flatten())
            })
            .copied()
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        let lo = values
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .max(1e-12);
        let hi = values.iter().copied().fold(0.0f64, f64::max).max(lo * 1.01);
        let k = report.horizons.last().copied().unwrap_or(1) as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(80)
            .build_cartesian_2d(0.5f64..k + 0.5, (lo * 0.8).log10()..(hi * 1.25).log10())
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_labels(report.horizons.len().min(20))
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_labels(10)
            .y_label_formatter(&|v| format!("{:.2e}", 10f64.powf(*v)))
            .x_desc("forecast horizon")
            .y_desc("MSE (log scale)")
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(|e| e.to_string())?;
        for (i, m) in report.models.iter().enumerate() {
            let color = palette(i);
            let pts: Vec<(f64, f64)> = report
                .horizons
                .iter()
                .zip(&m.mse)
                .filter(|(_, v)| v.is_finite() && **v > 0.0)
                .map(|(h, v)| (*h as f64, v.log10()))
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|e| e.to_string())?
                .label(m.name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(|e| e.to_string())?;
            if let (Some(lo), Some(hi)) = (&m.mse_min, &m.mse_max) {
                let positive = |v: &f64| v.is_finite() && *v > 0.0;
                let bars = report
                    .horizons
                    .iter()
                    .zip(lo.iter().zip(hi))
                    // Deterministic models have min = max: no bar.
                    .filter(|(_, (a, b))| positive(a) && positive(b) && a != b)
                    .map(|(h, (a, b))| {
                        // Offset each model a little so the bars do not overlap.
                        let x = *h as f64 + (i as f64 - 4.0) * 0.025;
                        let (a, b) = (a.log10(), b.log10());
                        ErrorBar::new_vertical(x, a, (a + b) / 2.0, b, color, 6)
                    });
                chart.draw_series(bars).map_err(|e| e.to_string())?;
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    encode_png(&rgb, size)
}

/// Forecast-vs-truth panels in a grid (`columns` wide), as PNG bytes.
pub fn traces_png(panels: &[TracePanel], columns: usize) -> Result<Vec<u8>, String> {
    ensure_font()?;
    let columns = columns.max(1);
    let rows = panels.len().div_ceil(columns).max(1);
    let size = (720 * columns as u32, 420 * rows as u32);
    let mut rgb = vec![0u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let areas = root.split_evenly((rows, columns));
        for (panel, area) in panels.iter().zip(areas) {
            let all = panel
                .truth
                .iter()
                .chain(panel.models.iter().flat_map(|(_, s)| s.iter()));
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for &(x, y) in all.filter(|(x, y)| x.is_finite() && y.is_finite()) {
                (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
            }
            if x0 > x1 {
                (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
            }
            let pad = ((y1 - y0) * 0.05).max(1e-9);
            let mut chart = ChartBuilder::on(&area)
                .caption(&panel.title, ("sans-serif", 17))
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(55)
                .build_cartesian_2d(x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad))
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .x_desc("step t")
                .x_label_formatter(&|v| format!("{v:.0}"))
                .label_style(("sans-serif", 13))
                .draw()
                .map_err(|e| e.to_string())?;
            chart
                .draw_series(LineSeries::new(panel.truth.clone(), BLACK.stroke_width(3)))
                .map_err(|e| e.to_string())?
                .label("observed")
                .legend(|(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(3))
                });
            for (i, (name, series)) in panel.models.iter().enumerate() {
                let color = palette(i);
                chart
                    .draw_series(LineSeries::new(series.clone(), color.stroke_width(1)))
                    .map_err(|e| e.to_string())?
                    .label(name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .label_font(("sans-serif", 12))
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    encode_png(&rgb, size)
}

/// MSE per model and horizon as CSV: `model,horizon,mse,mse_min,mse_max`.
pub fn mse_csv(report: &crate::eval::report::Report) -> String {
    let mut s = String::from("model,horizon,mse,mse_min,mse_max\n");
    for m in &report.models {
        for (j, h) in report.horizons.iter().enumerate() {
            let opt = |v: &Option<Vec<f64>>| {
                v.as_ref()
                    .map(|v| format!("{:?}", v[j]))
                    .unwrap_or_default()
            };
            s.push_str(&format!(
                "{},{h},{:?},{},{}\n",
                m.name,
                m.mse[j],
                opt(&m.mse_min),
                opt(&m.mse_max)
            ));
        }
    }
    s
}

/// Reads back the panels [`traces_csv`] wrote (panels and series in their written order).
pub fn traces_from_csv(text: &str) -> Result<Vec<TracePanel>, String> {
    let mut reader = csv::ReaderBuilder::new().from_reader(text.as_bytes());
    let mut panels: Vec<TracePanel> = Vec::new();
    for (i, row) in reader.records().enumerate() {
        let line = i + 2;
        let row = row.map_err(|e| format!("line {line}: {e}"))?;
        let field = |j: usize| row.get(j).ok_or(format!("line {line}: expected 4 fields"));
        let (title, series) = (field(0)?, field(1)?);
        let number = |j: usize| -> Result<f64, String> {
            let v = field(j)?;
            v.parse()
                .map_err(|_| format!("line {line}: `{v}` is not a number"))
        };
        let point = (number(2)?, number(3)?);
        if panels.last().is_none_or(|p| p.title != title) {
            panels.push(TracePanel {
                title: title.to_string(),
                truth: Vec::new(),
                models: Vec::new(),
            });
        }
        let panel = panels.last_mut().expect("pushed above");
        if series == "observed" {
            panel.truth.push(point);
        } else {
            match panel.models.iter_mut().find(|(n, _)| n == series) {
                Some((_, s)) => s.push(point),
                None => panel.models.push((series.to_string(), vec![point])),
            }
        }
    }
    Ok(panels)
}

/// The trace panels as CSV: `panel,series,t,value` (series `observed` or a model name).
pub fn traces_csv(panels: &[TracePanel]) -> String {
    let mut s = String::from("panel,series,t,value\n");
    for p in panels {
        let rows = std::iter::once(("observed", &p.truth))
            .chain(p.models.iter().map(|(n, v)| (n.as_str(), v)));
        for (name, series) in rows {
            for (t, v) in series {
                s.push_str(&format!("\"{}\",{name},{t},{v:?}\n", p.title));
            }
        }
    }
    s
}

/// One method's return per iteration with the band of its seeds.
pub struct ReturnCurve {
    /// Legend label.
    pub name: String,
    /// Mean over seeds (None: no episode ended).
    pub mean: Vec<Option<f64>>,
    /// Lowest seed.
    pub lo: Vec<Option<f64>>,
    /// Highest seed.
    pub hi: Vec<Option<f64>>,
}

/// Return against iteration for each method, the min–max band over seeds shaded, as PNG.
pub fn returns_png(curves: &[ReturnCurve], title: &str) -> Result<Vec<u8>, String> {
    ensure_font()?;
    let size = (960u32, 600u32);
    let mut rgb = vec![0u8; (size.0 * size.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let values: Vec<f64> = curves
            .iter()
            .flat_map(|c| c.lo.iter().chain(&c.hi).chain(&c.mean).flatten())
            .copied()
            .filter(|v| v.is_finite())
            .collect();
        let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi) = if lo.is_finite() && hi > lo {
            (lo, hi)
        } else {
            (lo.min(0.0) - 1.0, hi.max(0.0) + 1.0)
        };
        let pad = 0.05 * (hi - lo);
        let n = curves
            .iter()
            .map(|c| c.mean.len())
            .max()
            .unwrap_or(1)
            .max(2);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(80)
            .build_cartesian_2d(0f64..(n - 1) as f64, (lo - pad)..(hi + pad))
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("iteration")
            .y_desc("mean return of the episodes finished")
            .label_style(("sans-serif", 15))
            .draw()
            .map_err(|e| e.to_string())?;
        for (i, c) in curves.iter().enumerate() {
            let color = palette(i);
            let band: Vec<(f64, f64, f64)> =
                c.lo.iter()
                    .zip(&c.hi)
                    .enumerate()
                    .filter_map(|(t, (a, b))| Some((t as f64, (*a)?, (*b)?)))
                    .collect();
            if band.len() > 1 {
                let poly: Vec<(f64, f64)> = band
                    .iter()
                    .map(|&(t, a, _)| (t, a))
                    .chain(band.iter().rev().map(|&(t, _, b)| (t, b)))
                    .collect();
                chart
                    .draw_series(std::iter::once(Polygon::new(
                        poly,
                        color.mix(0.18).filled(),
                    )))
                    .map_err(|e| e.to_string())?;
            }
            let pts: Vec<(f64, f64)> = c
                .mean
                .iter()
                .enumerate()
                .filter_map(|(t, v)| Some((t as f64, (*v)?)))
                .collect();
            chart
                .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                .map_err(|e| e.to_string())?
                .label(c.name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    encode_png(&rgb, size)
}

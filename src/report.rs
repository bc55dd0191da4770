//! Reading `progress.csv` files back, aggregating seeds, and drawing the
//! two-panel figures (per-episode reward and safety violations, mean over
//! seeds with a +-1 std band) with plotters, as PNG and SVG.

use std::collections::BTreeMap;
use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{NlbacError, Result};

/// One CSV as columns of numbers (non-numeric cells become NaN).
pub fn read_csv_columns(path: &Path) -> Result<BTreeMap<String, Vec<f64>>> {
    let records = crate::record::read_records(path)?;
    let mut records = records.iter();
    let header: Vec<String> =
        records.next().ok_or_else(|| NlbacError::InvalidArgument(format!("{} is empty", path.display())))?.iter().map(str::to_string).collect();
    let mut cols: BTreeMap<String, Vec<f64>> = header.iter().map(|h| (h.clone(), Vec::new())).collect();
    for (i, cells) in records.enumerate() {
        if cells.len() != header.len() {
            return Err(NlbacError::InvalidArgument(format!("{} row {}: {} cells for {} columns", path.display(), i + 1, cells.len(), header.len())));
        }
        for (h, c) in header.iter().zip(cells) {
            if let Some(col) = cols.get_mut(h) {
                col.push(c.trim().parse().unwrap_or(f64::NAN));
            }
        }
    }
    Ok(cols)
}

/// Per-episode mean and population standard deviation over the seeds that
/// have that episode; `episodes` caps the length.
pub fn mean_std(per_seed: &[Vec<f64>], episodes: usize) -> (Vec<f64>, Vec<f64>) {
    let len = per_seed.iter().map(Vec::len).max().unwrap_or(0).min(episodes);
    (0..len)
        .map(|e| {
            let vals: Vec<f64> = per_seed.iter().filter_map(|s| s.get(e).copied()).filter(|v| v.is_finite()).collect();
            let n = vals.len().max(1) as f64;
            let m = vals.iter().sum::<f64>() / n;
            let var = vals.iter().map(|v| (v - m).powi(2)).sum::<f64>() / n;
            (m, var.sqrt())
        })
        .unzip()
}

/// Means over consecutive windows of `w` values.
pub fn window_means(values: &[f64], w: usize) -> Vec<f64> {
    values.chunks(w.max(1)).map(|c| c.iter().sum::<f64>() / c.len() as f64).collect()
}

/// `values[i]` replaced by the mean of `values[i + 1 - w ..= i]` (fewer at
/// the start).
pub fn trailing_means(values: &[f64], w: usize) -> Vec<f64> {
    let w = w.max(1);
    (0..values.len()).map(|i| values[i.saturating_sub(w - 1)..=i].iter().sum::<f64>() / (i + 1).min(w) as f64).collect()
}

/// Episodes over which [`plot_learning_curves`] averages the goal flag.
pub const GOAL_RATE_WINDOW: usize = 10;

/// One method (or source) in a figure: a label, a colour, and per-seed
/// curves of the metrics.
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Line and band colour.
    pub color: RGBColor,
    /// Per-seed per-episode reward.
    pub reward: Vec<Vec<f64>>,
    /// Per-seed per-episode safety violations.
    pub violations: Vec<Vec<f64>>,
    /// Per-seed per-episode goal flag: 1 when the episode reached the goal
    /// (`reached > 0` in `progress.csv`), else 0; empty when not recorded.
    pub goal: Vec<Vec<f64>>,
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    series: &[Series],
    pick: fn(&Series) -> Vec<Vec<f64>>,
    ylabel: &str,
    episodes: usize,
) -> Result<()> {
    let err = |e: String| NlbacError::InvalidArgument(format!("plot: {e}"));
    let stats: Vec<(Vec<f64>, Vec<f64>)> = series.iter().map(|s| mean_std(&pick(s), episodes)).collect();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (m, s) in &stats {
        for (a, b) in m.iter().zip(s) {
            lo = lo.min(a - b);
            hi = hi.max(a + b);
        }
    }
    if !lo.is_finite() || !hi.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-6);
    let n = stats.iter().map(|(m, _)| m.len()).max().unwrap_or(1).max(2);
    let mut chart = ChartBuilder::on(area)
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(0f64..(n - 1) as f64, (lo - pad)..(hi + pad))
        .map_err(|e| err(e.to_string()))?;
    chart.configure_mesh().x_desc("episode").y_desc(ylabel).draw().map_err(|e| err(e.to_string()))?;
    for (s, (m, sd)) in series.iter().zip(&stats) {
        let band: Vec<(f64, f64)> = m
            .iter()
            .zip(sd)
            .enumerate()
            .map(|(i, (a, b))| (i as f64, a + b))
            .chain(m.iter().zip(sd).enumerate().rev().map(|(i, (a, b))| (i as f64, a - b)))
            .collect();
        chart.draw_series(std::iter::once(Polygon::new(band, s.color.mix(0.18)))).map_err(|e| err(e.to_string()))?;
        let color = s.color;
        chart
            .draw_series(LineSeries::new(m.iter().enumerate().map(|(i, v)| (i as f64, *v)), color.stroke_width(2)))
            .map_err(|e| err(e.to_string()))?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw().map_err(|e| err(e.to_string()))?;
    Ok(())
}

fn draw_figure<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, title: &str, series: &[Series], episodes: usize, goal_rate: bool) -> Result<()> {
    let err = |e: String| NlbacError::InvalidArgument(format!("plot: {e}"));
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(|e| err(e.to_string()))?;
    let panels = root.split_evenly((1, if goal_rate { 3 } else { 2 }));
    draw_panel(&panels[0], series, |s| s.reward.clone(), "cumulative reward per episode", episodes)?;
    draw_panel(&panels[1], series, |s| s.violations.clone(), "safety violations per episode", episodes)?;
    if goal_rate {
        let smoothed = |s: &Series| s.goal.iter().map(|g| trailing_means(g, GOAL_RATE_WINDOW)).collect();
        draw_panel(&panels[2], series, smoothed, "goal rate (last 10 episodes)", episodes)?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

/// Draw the learning-curve figure to `<stem>.png` and `<stem>.svg`: reward
/// and violations per episode, and with `goal_rate` (tasks whose episodes
/// end at a goal) the share of the last [`GOAL_RATE_WINDOW`] episodes that
/// reached it; each panel the mean over seeds with a band of +- 1 std.
pub fn plot_learning_curves(stem: &Path, title: &str, series: &[Series], episodes: usize, goal_rate: bool) -> Result<()> {
    if let Some(dir) = stem.parent() {
        std::fs::create_dir_all(dir).map_err(|e| NlbacError::io(dir, e))?;
    }
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    let width = if goal_rate { 2000 } else { 1400 };
    draw_figure(BitMapBackend::new(&png, (width, 520)).into_drawing_area(), title, series, episodes, goal_rate)?;
    draw_figure(SVGBackend::new(&svg, (width, 520)).into_drawing_area(), title, series, episodes, goal_rate)?;
    Ok(())
}

/// The paper's colours: NLBAC in blue, the baselines in distinct hues.
pub fn method_color(method: &str) -> RGBColor {
    match method {
        "nlbac" => RGBColor(31, 119, 180),
        "sac-rcbf" => RGBColor(255, 127, 14),
        "mbppo-lag" => RGBColor(44, 160, 44),
        "lac" => RGBColor(214, 39, 40),
        "cpo" => RGBColor(148, 103, 189),
        "ppo-lag" => RGBColor(140, 86, 75),
        "trpo-lag" => RGBColor(227, 119, 194),
        "nlbac+learned_barrier" => RGBColor(188, 189, 34),
        _ => RGBColor(127, 127, 127),
    }
}

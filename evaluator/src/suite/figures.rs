//! Figures as PNG and SVG from one drawing function (`Figure` + `save`, with an embedded font so
//! no system fonts are needed), and the study report's figures: learning curves, the Pareto plot
//! (in-distribution against severe out-of-distribution return), the sweep and push-recovery
//! curves of every model with their confidence intervals over seeds, and the latent-factor
//! heatmap.

use std::collections::BTreeMap;
use std::path::Path;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use crate::report::{PushSummaryRow, SeedStats, SweepReport};
use crate::suite::Correlation;

/// Per model: one curve per seed of (env steps, mean episode return) from `metrics.jsonl`.
pub type Curves = BTreeMap<String, Vec<Vec<(f64, f64)>>>;

/// Registers the embedded font with the plotting backend (once).
fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");
        if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_err() {
            tracing::warn!("the embedded font could not be loaded: plots will have no text");
        }
    });
}

/// A figure that can draw itself on any plotters backend.
pub(super) trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static;
}

/// Writes `fig` to `<stem>.png` and `<stem>.svg`.
pub(super) fn save(fig: &impl Figure, stem: &Path, size: (u32, u32)) -> anyhow::Result<()> {
    register_font();
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        root.fill(&WHITE)?;
        fig.draw(&root)?;
        root.present()?;
    }
    let root = SVGBackend::new(&svg, size).into_drawing_area();
    root.fill(&WHITE)?;
    fig.draw(&root)?;
    root.present()?;
    Ok(())
}

/// One colour per model name (its place in the study's model list), the same in every figure.
fn color(model: &str) -> RGBColor {
    const COLORS: [RGBColor; 12] = [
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
        RGBColor(0, 0, 128),
        RGBColor(128, 0, 0),
    ];
    let i = (spec::MAIN_MODELS.iter().chain(&spec::ABLATIONS))
        .position(|m| *m == model)
        .unwrap_or(model.len());
    COLORS[i % COLORS.len()]
}

/// The range of `values` with a 5 % margin (a unit range around a single value).
fn padded(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::MAX, f64::MIN), |a, v| (a.0.min(v), a.1.max(v)));
    if lo > hi {
        return 0.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(0.5 * f64::EPSILON.max((hi.abs() + 1.0) * 1e-3));
    lo - pad..hi + pad
}

/// A chart with f64 axes.
type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// One model's mean curve `(x, mean, lo, hi)` with its interval bars, in the model's colour and
/// with a legend entry; `markers` also marks each mean.
fn draw_mean_with_ci<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    model: &str,
    pts: &[(f64, f64, f64, f64)],
    markers: bool,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let c = color(model);
    chart
        .draw_series(LineSeries::new(pts.iter().map(|q| (q.0, q.1)), c.stroke_width(2)))?
        .label(model)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
    chart.draw_series(
        pts.iter()
            .map(|q| PathElement::new(vec![(q.0, q.2), (q.0, q.3)], c.stroke_width(2))),
    )?;
    if markers {
        chart.draw_series(pts.iter().map(|q| Circle::new((q.0, q.1), 3, c.filled())))?;
    }
    Ok(())
}

/// The legend of a panel of model curves.
fn draw_legend<'a, DB: DrawingBackend + 'a>(chart: &mut Chart<'a, DB>) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .label_font(("sans-serif", 12))
        .draw()?;
    Ok(())
}

struct LearningCurves<'a>(&'a Curves);

impl Figure for LearningCurves<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let all = self.0.values().flatten().flatten();
        let xs = padded(all.clone().map(|p| p.0 / 1e6));
        let ys = padded(all.map(|p| p.1));
        let mut chart = ChartBuilder::on(root)
            .caption("Learning curves: mean episode return per iteration", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(xs, ys)?;
        chart
            .configure_mesh()
            .x_desc("env steps (M)")
            .y_desc("mean episode return")
            .label_style(("sans-serif", 14))
            .draw()?;
        for (model, seeds) in self.0 {
            let c = color(model);
            for (k, seed) in seeds.iter().enumerate() {
                let series = chart.draw_series(LineSeries::new(
                    seed.iter().map(|p| (p.0 / 1e6, p.1)),
                    c.stroke_width(2),
                ))?;
                if k == 0 {
                    series
                        .label(format!("{model} ({} seeds)", seeds.len()))
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3)));
                }
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
        Ok(())
    }
}

/// Learning curves, one line per seed, one colour per model.
pub fn learning_curves(curves: &Curves, stem: &Path) -> anyhow::Result<()> {
    save(&LearningCurves(curves), stem, (1000, 600))
}

struct Pareto<'a>(&'a [(String, f64, f64)]);

impl Figure for Pareto<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let xs = padded(self.0.iter().map(|p| p.1));
        let ys = padded(self.0.iter().map(|p| p.2));
        let mut chart = ChartBuilder::on(root)
            .caption(
                "In-distribution vs severe out-of-distribution return",
                ("sans-serif", 22),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(xs, ys)?;
        chart
            .configure_mesh()
            .x_desc("in-distribution mean return")
            .y_desc("severe-OOD mean return (mean over sweeps)")
            .label_style(("sans-serif", 14))
            .draw()?;
        let mut models: Vec<&str> = Vec::new();
        for (m, _, _) in self.0 {
            if !models.contains(&m.as_str()) {
                models.push(m);
            }
        }
        for model in &models {
            let c = color(model);
            chart
                .draw_series(
                    self.0
                        .iter()
                        .filter(|p| p.0 == *model)
                        .map(|p| Circle::new((p.1, p.2), 6, c.filled())),
                )?
                .label(*model)
                .legend(move |(x, y)| Circle::new((x + 9, y), 6, c.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
        Ok(())
    }
}

/// The Pareto plot: one point per (model, seed) at (ID return, severe-OOD return).
pub fn pareto(points: &[(String, f64, f64)], stem: &Path) -> anyhow::Result<()> {
    save(&Pareto(points), stem, (900, 650))
}

struct SweepCurves<'a>(&'a SweepReport);

impl Figure for SweepCurves<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let models = &self.0.models;
        let rows = &self.0.rows;
        let mut sweeps: Vec<&str> = Vec::new();
        for r in rows {
            if !sweeps.contains(&r.sweep.as_str()) {
                sweeps.push(&r.sweep);
            }
        }
        let panels = root.split_evenly((2, sweeps.len().div_ceil(2).max(1)));
        for (panel, sweep) in panels.iter().zip(&sweeps) {
            // (level, mean, lo, hi) per model
            let pts = |m: &str| -> Vec<(f64, f64, f64, f64)> {
                rows.iter()
                    .filter(|r| r.sweep == *sweep)
                    .filter_map(|r| {
                        let c = r.models.get(m)?;
                        let mean = c.mean?;
                        let [lo, hi] = c.ci95.unwrap_or([mean, mean]);
                        Some((r.level as f64, mean, lo, hi))
                    })
                    .collect()
            };
            let all: Vec<(f64, f64, f64, f64)> = models.iter().flat_map(|m| pts(m)).collect();
            let xs = padded(all.iter().map(|p| p.0));
            let ys = padded(all.iter().flat_map(|p| [p.2, p.3]));
            let mut chart = ChartBuilder::on(panel)
                .caption(*sweep, ("sans-serif", 20))
                .margin(8)
                .x_label_area_size(35)
                .y_label_area_size(55)
                .build_cartesian_2d(xs, ys)?;
            chart
                .configure_mesh()
                .x_desc("level")
                .y_desc("mean return")
                .label_style(("sans-serif", 13))
                .draw()?;
            for m in models {
                draw_mean_with_ci(&mut chart, m, &pts(m), false)?;
            }
            draw_legend(&mut chart)?;
        }
        Ok(())
    }
}

/// Sweep curves of a `report::aggregate` result: per sweep, each model's mean return per level
/// with its 95 % t-interval over seeds.
pub fn sweep_curves(report: &SweepReport, stem: &Path) -> anyhow::Result<()> {
    save(&SweepCurves(report), stem, (1500, 900))
}

/// Per model, its push summary rows.
type PushSummary = BTreeMap<String, Vec<PushSummaryRow>>;

struct PushCurves<'a>(&'a PushSummary);

/// One outcome of a push summary row.
type Outcome = fn(&PushSummaryRow) -> &SeedStats;

/// (magnitude, mean, CI low, CI high) of one outcome over seeds, per magnitude of one model's
/// rows with a mean.
fn push_points(rows: &[PushSummaryRow], outcome: Outcome) -> Vec<(f64, f64, f64, f64)> {
    rows.iter()
        .filter_map(|r| {
            let v = outcome(r);
            let mean = v.mean?;
            let [lo, hi] = v.ci95.unwrap_or([mean, mean]);
            Some((r.magnitude, mean, lo, hi))
        })
        .collect()
}

impl Figure for PushCurves<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let models: Vec<(&String, &Vec<PushSummaryRow>)> = self.0.iter().collect();
        let panels = root.split_evenly((1, 2));
        let outcomes: [(Outcome, bool, &str); 2] = [
            (|r| &r.recovery_rate, true, "recovered (fraction of pushed episodes)"),
            (|r| &r.mean_recovery_s, false, "recovery time of the recovered (s)"),
        ];
        for (panel, (outcome, is_rate, label)) in panels.iter().zip(outcomes) {
            // A rate's t-interval can leave [0, 1]; its bars are drawn inside.
            let points = |rows: &[PushSummaryRow]| -> Vec<(f64, f64, f64, f64)> {
                let p = push_points(rows, outcome);
                if !is_rate {
                    return p;
                }
                p.into_iter()
                    .map(|(x, m, lo, hi)| (x, m, lo.max(0.0), hi.min(1.0)))
                    .collect()
            };
            let all: Vec<(f64, f64, f64, f64)> = models.iter().flat_map(|(_, rows)| points(rows)).collect();
            let xs = padded(all.iter().map(|p| p.0));
            let ys = padded(all.iter().flat_map(|p| [p.2, p.3]));
            let mut chart = ChartBuilder::on(panel)
                .caption(label, ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(xs, ys)?;
            chart
                .configure_mesh()
                .x_desc("push magnitude (m/s)")
                .label_style(("sans-serif", 13))
                .draw()?;
            for (model, rows) in &models {
                draw_mean_with_ci(&mut chart, model, &points(rows), true)?;
            }
            draw_legend(&mut chart)?;
        }
        Ok(())
    }
}

/// Push-recovery curves of a study's push summary (per model, rows of `magnitude` with
/// `recovery_rate` and `mean_recovery_s` as mean + 95 % t-interval over seeds): the recovered
/// fraction and the recovery time against push magnitude, one colour per model.
pub fn push_curves(summary: &PushSummary, stem: &Path) -> anyhow::Result<()> {
    save(&PushCurves(summary), stem, (1400, 560))
}

struct Heatmap<'a> {
    targets: Vec<String>,
    matrix: &'a [Vec<f64>],
}

impl Figure for Heatmap<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let rows = self.targets.len();
        let dims = self.matrix.first().map_or(0, Vec::len);
        let (main, scale_area) = root.split_horizontally(root.dim_in_pixel().0.saturating_sub(90));
        let mut chart = ChartBuilder::on(&main)
            .caption(
                "Correlation of each latent dimension with each factor",
                ("sans-serif", 20),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(150)
            .build_cartesian_2d(
                (0..dims.saturating_sub(1)).into_segmented(),
                (0..rows.saturating_sub(1)).into_segmented(),
            )?; // a segmented a..b has b - a + 1 cells
        let names = self.targets.clone();
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("latent dimension")
            .x_labels(dims.min(24))
            .y_labels(rows.max(1))
            .x_label_formatter(&|j| match j {
                SegmentValue::CenterOf(j) => j.to_string(),
                _ => String::new(),
            })
            .y_label_formatter(&|r| match r {
                SegmentValue::CenterOf(r) => names.get(*r).cloned().unwrap_or_default(),
                _ => String::new(),
            })
            .label_style(("sans-serif", 13))
            .draw()?;
        let cell = |c: f64| -> RGBColor {
            // Blue for -1, white for 0, red for +1.
            let t = c.clamp(-1.0, 1.0);
            let fade = |v: f64| (255.0 * (1.0 - v.abs())) as u8;
            if t >= 0.0 {
                RGBColor(255, fade(t), fade(t))
            } else {
                RGBColor(fade(t), fade(t), 255)
            }
        };
        chart.draw_series(self.matrix.iter().enumerate().flat_map(|(r, row)| {
            row.iter().enumerate().map(move |(j, &c)| {
                let corner = |j: usize, r: usize| (SegmentValue::Exact(j), SegmentValue::Exact(r));
                Rectangle::new([corner(j, r), corner(j + 1, r + 1)], cell(c).filled())
            })
        }))?;
        // Colour scale.
        let mut scale = ChartBuilder::on(&scale_area)
            .margin_top(40)
            .margin_bottom(35)
            .margin_right(10)
            .y_label_area_size(40)
            .build_cartesian_2d(0..1, -1.0..1.0)?;
        scale
            .configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .label_style(("sans-serif", 12))
            .draw()?;
        scale.draw_series((0..40).map(|i| {
            let lo = -1.0 + i as f64 * 0.05;
            Rectangle::new([(0, lo), (1, lo + 0.05)], cell(lo + 0.025).filled())
        }))?;
        Ok(())
    }
}

/// The latent-factor correlation heatmap of a representation result's
/// `latent_target_correlation` (rows: factor targets, columns: latent dimensions).
pub fn latent_heatmap(corr: &Correlation, stem: &Path) -> anyhow::Result<()> {
    save(
        &Heatmap {
            targets: corr.targets.clone(),
            matrix: &corr.matrix,
        },
        stem,
        (1100, 520),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_are_written_as_png_and_svg() {
        let dir = std::env::temp_dir().join(format!("dynamite-figures-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let mut curves = Curves::new();
        curves.insert(
            "mlp".into(),
            vec![vec![(0.0, -1.0), (1e5, 2.0)], vec![(0.0, -0.5), (1e5, 1.0)]],
        );
        learning_curves(&curves, &dir.join("lc")).expect("learning curves");
        pareto(
            &[("mlp".into(), 1.0, 0.5), ("dynamite".into(), 2.0, 1.5)],
            &dir.join("pareto"),
        )
        .expect("pareto");
        let stats = |n: usize, mean: f64, ci95: Option<[f64; 2]>| crate::report::LevelStats {
            n,
            mean: Some(mean),
            sd: None,
            ci95,
        };
        let row = |level: usize, a: crate::report::LevelStats, b: crate::report::LevelStats| crate::report::SweepRow {
            sweep: "friction".into(),
            level,
            label: format!("L{level}"),
            models: [("a".to_string(), a), ("b".to_string(), b)].into(),
        };
        let report = SweepReport {
            models: vec!["a".into(), "b".into()],
            rows: vec![
                row(0, stats(3, 1.0, Some([0.5, 1.5])), stats(1, 2.0, None)),
                row(1, stats(3, 0.5, Some([0.0, 1.0])), stats(1, 1.0, None)),
            ],
            tests: Vec::new(),
            family_size: 0,
            factorial_2x2: None,
        };
        sweep_curves(&report, &dir.join("sweeps")).expect("sweeps");
        let seeds = |mean: f64, ci95: Option<[f64; 2]>| SeedStats {
            mean: Some(mean),
            ci95,
            bootstrap95: None,
            n: 3,
        };
        let push_row = |magnitude: f64, rate: SeedStats, time: SeedStats| PushSummaryRow {
            magnitude,
            pushed: 18,
            episodes: 18,
            recovery_rate: rate,
            fall_rate: seeds(0.1, None),
            mean_recovery_s: time,
            mean_peak_error: seeds(0.5, None),
        };
        let push: PushSummary = [(
            "mlp".to_string(),
            vec![
                push_row(0.5, seeds(0.9, Some([0.8, 1.0])), seeds(0.4, None)),
                push_row(1.5, seeds(0.3, Some([0.1, 0.5])), seeds(1.2, None)),
            ],
        )]
        .into();
        push_curves(&push, &dir.join("push")).expect("push");
        let corr = Correlation {
            targets: vec!["friction".into(), "mass".into()],
            matrix: vec![vec![0.9, -0.2, 0.0], vec![0.1, -0.8, 0.4]],
        };
        latent_heatmap(&corr, &dir.join("heat")).expect("heatmap");
        for name in ["lc", "pareto", "sweeps", "push", "heat"] {
            for ext in ["png", "svg"] {
                let len = std::fs::metadata(dir.join(name).with_extension(ext))
                    .map(|m| m.len())
                    .unwrap_or(0);
                assert!(len > 1000, "{name}.{ext} is {len} bytes");
            }
            let svg = std::fs::read_to_string(dir.join(name).with_extension("svg")).expect("svg");
            assert!(svg.starts_with("<svg") && svg.contains("</svg>"));
        }
    }
}

//! The figures of one checkpoint's suite (PNG and SVG through `figures::save`): every sweep's
//! return and fall rate per level, and push recovery against push magnitude.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::figures::{Figure, save};
use super::{PushRecovery, SweepResult};

struct Sweeps<'a>(&'a [SweepResult]);

/// (x, mean return, CI low, CI high, fall rate) of each level of one sweep with a mean return
/// and its interval.
fn sweep_points(sweep: &SweepResult) -> Vec<(f64, f64, f64, f64, f64)> {
    sweep
        .levels
        .iter()
        .filter_map(|l| {
            let [lo, hi] = l.ci95_return?;
            Some((l.x, l.mean_return?, lo, hi, l.fall_rate))
        })
        .collect()
}

impl Figure for Sweeps<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let panels = root.split_evenly((2, 3));
        for (panel, sw) in panels.iter().zip(self.0) {
            let pts = sweep_points(sw);
            if pts.is_empty() {
                continue;
            }
            let (xmin, xmax) = pts
                .iter()
                .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
            let (ymin, ymax) = pts
                .iter()
                .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.2), a.1.max(p.3)));
            let pad = ((ymax - ymin) * 0.1).max(1e-3);
            let xpad = 0.05 * (xmax - xmin + 1e-9);
            let mut chart = ChartBuilder::on(panel)
                .caption(&sw.name, ("sans-serif", 22))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .right_y_label_area_size(45)
                .build_cartesian_2d(xmin - xpad..xmax + xpad, ymin - pad..ymax + pad)?
                .set_secondary_coord(xmin - xpad..xmax + xpad, 0.0..1.0);
            chart
                .configure_mesh()
                .x_desc(&sw.x_label)
                .y_desc("mean return (blue)")
                .label_style(("sans-serif", 14))
                .draw()?;
            chart
                .configure_secondary_axes()
                .y_desc("fall rate (red)")
                .label_style(("sans-serif", 14))
                .draw()?;
            chart.draw_series(LineSeries::new(pts.iter().map(|p| (p.0, p.1)), BLUE.stroke_width(2)))?;
            chart.draw_series(
                pts.iter()
                    .map(|p| PathElement::new(vec![(p.0, p.2), (p.0, p.3)], BLUE.stroke_width(2))),
            )?;
            chart.draw_series(pts.iter().map(|p| Circle::new((p.0, p.1), 4, BLUE.filled())))?;
            chart.draw_secondary_series(LineSeries::new(pts.iter().map(|p| (p.0, p.4)), RED.stroke_width(2)))?;
        }
        Ok(())
    }
}

/// Every sweep's mean return (95 % CI bars over episodes) and fall rate per level, one panel
/// each, as `<stem>.png` and `<stem>.svg`.
pub fn plot_sweeps(sweeps: &[SweepResult], stem: &Path) -> anyhow::Result<()> {
    save(&Sweeps(sweeps), stem, (1500, 900))
}

struct Push(Vec<(f64, f64, f64)>);

impl Figure for Push {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> anyhow::Result<()>
    where
        DB::ErrorType: 'static,
    {
        let xmax = self.0.iter().map(|p| p.0).fold(0.0, f64::max);
        let mut chart = ChartBuilder::on(root)
            .caption("push recovery", ("sans-serif", 24))
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..xmax * 1.05 + 1e-9, 0.0..1.05)?;
        chart
            .configure_mesh()
            .x_desc("push magnitude (m/s)")
            .y_desc("fraction of pushed episodes")
            .label_style(("sans-serif", 15))
            .draw()?;
        chart
            .draw_series(LineSeries::new(self.0.iter().map(|p| (p.0, p.2)), BLUE.stroke_width(3)))?
            .label("recovered")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(3)));
        chart
            .draw_series(LineSeries::new(self.0.iter().map(|p| (p.0, p.1)), RED.stroke_width(3)))?
            .label("fell (failure)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(3)));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 15))
            .draw()?;
        Ok(())
    }
}

/// Push recovery: fall rate and recovery rate against push magnitude, as `<stem>.png` and
/// `<stem>.svg` (nothing when no magnitude had a pushed episode).
pub fn plot_push(push: &PushRecovery, stem: &Path) -> anyhow::Result<()> {
    let pts: Vec<(f64, f64, f64)> = push
        .magnitudes
        .iter()
        .filter_map(|m| Some((m.magnitude, m.fall_rate?, m.recovery_rate?)))
        .collect();
    if pts.is_empty() {
        return Ok(());
    }
    save(&Push(pts), stem, (800, 500))
}

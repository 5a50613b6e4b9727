//! Plots of suite results (PNG, with an embedded font so no system fonts are needed).

use std::path::Path;

use plotters::prelude::*;

/// Registers the embedded font with the plotting backend (once).
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
        if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_err() {
            tracing::warn!("the embedded font could not be loaded: plots will have no text");
        }
    });
}

/// Plots every sweep's mean return (95 % CI bars) and fall rate per level, one panel each.
pub fn plot_sweeps(report: &serde_json::Value, path: &Path) -> anyhow::Result<()> {
    register_font();
    let sweeps = report["sweeps"].as_array().cloned().unwrap_or_default();
    let root = BitMapBackend::new(path, (1500, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 3));
    for (panel, sw) in panels.iter().zip(&sweeps) {
        let levels = sw["levels"].as_array().cloned().unwrap_or_default();
        let pts: Vec<(f64, f64, f64, f64, f64)> = levels
            .iter()
            .filter_map(|l| {
                Some((
                    l["x"].as_f64()?,
                    l["mean_return"].as_f64()?,
                    l["ci95_return"][0].as_f64()?,
                    l["ci95_return"][1].as_f64()?,
                    l["fall_rate"].as_f64()?,
                ))
            })
            .collect();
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
        let mut chart = ChartBuilder::on(panel)
            .caption(sw["name"].as_str().unwrap_or("?"), ("sans-serif", 22))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .right_y_label_area_size(45)
            .build_cartesian_2d(
                xmin - 0.05 * (xmax - xmin + 1e-9)..xmax + 0.05 * (xmax - xmin + 1e-9),
                ymin - pad..ymax + pad,
            )?
            .set_secondary_coord(xmin..xmax, 0.0..1.0);
        chart
            .configure_mesh()
            .x_desc(sw["x_label"].as_str().unwrap_or(""))
            .y_desc("mean return")
            .label_style(("sans-serif", 14))
            .draw()?;
        chart
            .configure_secondary_axes()
            .y_desc("fall rate")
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
    root.present()?;
    Ok(())
}

/// Plots push recovery: fall rate and recovery rate against push magnitude.
pub fn plot_push(report: &serde_json::Value, path: &Path) -> anyhow::Result<()> {
    register_font();
    let rows = report["push_recovery"]["magnitudes"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let pts: Vec<(f64, f64, f64)> = rows
        .iter()
        .filter_map(|m| {
            Some((
                m["magnitude"].as_f64()?,
                m["fall_rate"].as_f64()?,
                m["recovery_rate"].as_f64()?,
            ))
        })
        .collect();
    if pts.is_empty() {
        return Ok(());
    }
    let root = BitMapBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let xmax = pts.iter().map(|p| p.0).fold(0.0, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption("push recovery", ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..xmax * 1.05, 0.0..1.05)?;
    chart
        .configure_mesh()
        .x_desc("push magnitude (m/s)")
        .y_desc("fraction of pushed episodes")
        .label_style(("sans-serif", 15))
        .draw()?;
    chart
        .draw_series(LineSeries::new(pts.iter().map(|p| (p.0, p.2)), BLUE.stroke_width(3)))?
        .label("recovered")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(3)));
    chart
        .draw_series(LineSeries::new(pts.iter().map(|p| (p.0, p.1)), RED.stroke_width(3)))?
        .label("fell (failure)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(3)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()?;
    root.present()?;
    Ok(())
}

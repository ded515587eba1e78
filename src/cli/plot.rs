//! `replay --plot FILE`: the estimated trajectory beside the ground truth,
//! as an SVG (plotters' SVG backend; no fonts or system libraries needed).
//!
//! The estimate is first mapped into the ground truth's frame by the same
//! 7-DoF similarity (Umeyama) that the ATE uses, so the picture shows the
//! error the numbers report. Two panels: top view (x, z) and side view
//! (z, y), in the ground truth's world frame (camera convention: y down).

use std::path::Path;

use nalgebra::Vector3;
use plotters::prelude::*;

use crate::pipeline::eval::umeyama;
use crate::pipeline::ReplayReport;

/// The matched (estimated, true) positions; the estimate aligned when
/// there is ground truth.
fn aligned(report: &ReplayReport) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
    let mut est = Vec::new();
    let mut gt = Vec::new();
    let mut j = 0;
    for e in &report.estimated {
        while j < report.ground_truth.len() && report.ground_truth[j].sequence < e.sequence {
            j += 1;
        }
        if j < report.ground_truth.len() && report.ground_truth[j].sequence == e.sequence {
            est.push(e.t_world_rig.translation.vector);
            gt.push(report.ground_truth[j].t_world_rig.translation.vector);
        }
    }
    if gt.len() >= 3 {
        if let Some(s) = umeyama(&est, &gt) {
            let est = est.iter().map(|p| s.apply(p)).collect();
            return (est, gt);
        }
    }
    let est = report
        .estimated
        .iter()
        .map(|e| e.t_world_rig.translation.vector)
        .collect();
    (est, Vec::new())
}

fn range(points: &[&[Vector3<f64>]], a: usize) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in points.iter().flat_map(|s| s.iter()) {
        if p[a].is_finite() {
            lo = lo.min(p[a]);
            hi = hi.max(p[a]);
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return -1.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(0.1);
    (lo - pad)..(hi + pad)
}

/// Writes the plot of `report`'s trajectories to `path` (SVG).
pub fn write_svg(path: &Path, report: &ReplayReport) -> Result<(), Box<dyn std::error::Error>> {
    let (est, gt) = aligned(report);
    let root = SVGBackend::new(path, (1200, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 2));
    for (panel, (ax, ay, name)) in panels
        .iter()
        .zip([(0, 2, "top view (x, z)"), (2, 1, "side view (z, y)")])
    {
        let all: [&[Vector3<f64>]; 2] = [&est, &gt];
        let mut chart = ChartBuilder::on(panel)
            .caption(name, ("sans-serif", 20))
            .margin(16)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(range(&all, ax), range(&all, ay))?;
        chart.configure_mesh().x_desc("m").y_desc("m").draw()?;
        if !gt.is_empty() {
            chart
                .draw_series(LineSeries::new(gt.iter().map(|p| (p[ax], p[ay])), &BLACK))?
                .label("ground truth")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK));
        }
        chart
            .draw_series(LineSeries::new(
                est.iter()
                    .filter(|p| p.iter().all(|v| v.is_finite()))
                    .map(|p| (p[ax], p[ay])),
                &RED,
            ))?
            .label("spherevo (aligned)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], RED));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

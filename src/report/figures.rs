//! PNG figures of a run (plotters): orthogonal slices through the tumor with the kidney,
//! tumor and margins, the overall risk against the growth iteration, and each margin's
//! thickness by direction.

use std::path::Path;

use plotters::prelude::*;

use crate::error::OutputError;
use crate::margin::grow::{GrowResult, Method};
use crate::math::{Point3, Vector3};
use crate::plot::{fonts_available, perr, png_figure};
use crate::report::OutputVolumes;

const PANEL: u32 = 420;

/// Axial, coronal and sagittal slices through `centre`: kidney grey, tumor red, variable
/// margin outlined green, uniform margin outlined blue. Radiological display (patient right
/// on the left of the image, anterior up on axial, superior up on coronal/sagittal).
pub fn slices_png(path: &Path, vols: &OutputVolumes, centre: &Point3, tumor_radius_mm: f64) -> Result<(), OutputError> {
    let text = fonts_available();
    let w = PANEL * 3;
    let h = PANEL + if text { 60 } else { 0 };
    png_figure(path, (w, h), |root| {
        let g = &vols.geometry;
        // Field of view: the tumor with 10 mm around it, so a millimetre margin is visible.
        let fov_mm = (2.0 * (tumor_radius_mm + 10.0)).clamp(20.0, 200.0);
        let mm_per_px = fov_mm / PANEL as f64;
        // (title, horizontal axis, vertical axis (downwards on screen))
        let views: [(&str, Vector3, Vector3); 3] = [
            ("axial", Vector3::x(), Vector3::y()),
            ("coronal", Vector3::x(), -Vector3::z()),
            ("sagittal", Vector3::y(), -Vector3::z()),
        ];
        let find = |m: Method| vols.margins.iter().find(|(mm, _)| *mm == m).map(|(_, d)| d);
        let var = find(Method::Variable);
        let uni = find(Method::Uniform);
        for (vi, (title, hx, vy)) in views.iter().enumerate() {
            let x0 = vi as u32 * PANEL;
            let y0 = if text { 30 } else { 0 };
            let sample = |px: i64, py: i64| -> Option<usize> {
                let u = (px as f64 - PANEL as f64 / 2.0) * mm_per_px;
                let v = (py as f64 - PANEL as f64 / 2.0) * mm_per_px;
                g.nearest_voxel(&(centre + hx * u + vy * v))
            };
            let at = |d: Option<&Vec<u8>>, idx: Option<usize>| -> bool { matches!((d, idx), (Some(d), Some(i)) if d[i] != 0) };
            for py in 0..PANEL as i64 {
                for px in 0..PANEL as i64 {
                    let idx = sample(px, py);
                    let mut c = RGBColor(20, 20, 24);
                    if at(Some(&vols.kidney), idx) {
                        c = RGBColor(150, 130, 120);
                    }
                    if at(var, idx) {
                        c = RGBColor(70, 140, 80);
                    }
                    for (_, st) in &vols.structures {
                        if at(Some(st), idx) {
                            c = RGBColor(235, 205, 60);
                        }
                    }
                    for (_, cf) in &vols.conflicts {
                        if at(Some(cf), idx) {
                            c = RGBColor(200, 40, 220);
                        }
                    }
                    if at(Some(&vols.tumor), idx) {
                        c = RGBColor(210, 50, 50);
                    }
                    // Outlines: a pixel whose right or lower neighbour differs.
                    let edge = |d: Option<&Vec<u8>>| {
                        let here = at(d, idx);
                        here != at(d, sample(px + 1, py)) || here != at(d, sample(px, py + 1))
                    };
                    if edge(uni) {
                        c = RGBColor(60, 120, 255);
                    }
                    if edge(var) {
                        c = RGBColor(60, 230, 90);
                    }
                    root.draw_pixel((x0 as i32 + px as i32, y0 + py as i32), &c).map_err(|e| perr(path, e))?;
                }
            }
            if text {
                let style = ("sans-serif", 18).into_font().color(&BLACK);
                root.draw_text(&format!("{title} ({fov_mm:.0} mm field)"), &style, (x0 as i32 + 10, 6)).map_err(|e| perr(path, e))?;
            }
        }
        if text {
            let style = ("sans-serif", 15).into_font().color(&BLACK);
            let legend = if vols.structures.is_empty() {
                "grey: kidney   red: tumor   green fill/outline: variable margin   blue outline: uniform margin"
            } else {
                "grey: kidney   red: tumor   green: variable margin   blue outline: uniform   yellow: structure   magenta: conflict"
            };
            root.draw_text(
                legend,
                &style,
                (10, h as i32 - 24),
            )
            .map_err(|e| perr(path, e))?;
        }
    Ok(())
    })
}

/// Overall positive-margin risk against the growth iteration, both methods, log scale.
pub fn risk_png(path: &Path, margins: &[GrowResult], alpha: f64) -> Result<(), OutputError> {
    let text = fonts_available();
    png_figure(path, (800, 500), |root| {
        let n_members = margins.iter().map(|m| m.n_members).max().unwrap_or(1).max(1);
        let floor = 0.5 / n_members as f64;
        let max_it = margins.iter().map(|m| m.log.len()).max().unwrap_or(1).max(2) as f64 - 1.0;
        let mut chart = ChartBuilder::on(root);
        chart.margin(15);
        if text {
            chart.caption("overall positive-margin risk during growth", ("sans-serif", 20)).x_label_area_size(40).y_label_area_size(60);
        }
        let mut chart = chart.build_cartesian_2d(0f64..max_it.max(1.0), (floor * 0.8..1.2f64).log_scale()).map_err(|e| perr(path, e))?;
        if text {
            chart.configure_mesh().x_desc("iteration").y_desc("risk (fraction of ensemble)").draw().map_err(|e| perr(path, e))?;
        }
        let colour = |m: Method| if m == Method::Variable { RGBColor(30, 160, 60) } else { RGBColor(40, 90, 230) };
        for m in margins {
            let c = colour(m.method);
            let pts: Vec<(f64, f64)> = m.log.iter().map(|l| (l.iteration as f64, l.risk.max(floor))).collect();
            let series = chart.draw_series(LineSeries::new(pts.clone(), c.stroke_width(3))).map_err(|e| perr(path, e))?;
            if text {
                series.label(format!("{} margin", m.method)).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3)));
            }
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled()))).map_err(|e| perr(path, e))?;
        }
        let a = chart
            .draw_series(LineSeries::new(vec![(0.0, alpha), (max_it.max(1.0), alpha)], RGBColor(200, 40, 40).stroke_width(2)))
            .map_err(|e| perr(path, e))?;
        if text {
            a.label(format!("tolerance α = {alpha}")).legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(200, 40, 40).stroke_width(2)));
            // Upper right: the curves fall from the upper left and end at α on the right, where
            // the default (middle right) legend covered the variable margin's last iterations.
            chart.configure_series_labels().position(SeriesLabelPosition::UpperRight).background_style(WHITE.mix(0.9)).border_style(BLACK).draw().map_err(|e| perr(path, e))?;
        }
    Ok(())
    })
}

/// Thickness map of each margin: its thickness by direction from the tumor centre
/// (longitude, latitude; LPS, latitude towards superior; [`crate::report::ThicknessMap`]).
pub fn thickness_png(path: &Path, maps: &[(Method, crate::report::ThicknessMap)]) -> Result<(), OutputError> {
    let text = fonts_available();
    let n = maps.len().max(1) as u32;
    let (w, ph) = (900u32, 470u32);
    png_figure(path, (w, ph * n + 50), |root| {
        let tmax = maps.iter().flat_map(|(_, m)| m.thickness_mm.iter().copied()).filter(|t| t.is_finite()).fold(0.0, f64::max).max(0.1);
        // Viridis (perceptually uniform, readable without colour vision), 0 mm to the thickest;
        // only finite values reach it (its interpolation cannot take NaN).
        let colour = |t: f64| ColorMap::<RGBColor, f64>::get_color(&ViridisRGB, (t / tmax).clamp(0.0, 1.0));
        let (top, bar) = root.split_vertically(ph * n);
        let panels = top.split_evenly((n as usize, 1));
        for ((method, map), area) in maps.iter().zip(panels) {
            let mut chart = ChartBuilder::on(&area);
            chart.margin(10);
            if text {
                chart.caption(format!("{method} margin: thickness by direction from the tumor centre (max {tmax:.1} mm)"), ("sans-serif", 17)).x_label_area_size(35).y_label_area_size(45);
            }
            let mut chart = chart.build_cartesian_2d(-180f64..180f64, -90f64..90f64).map_err(|e| perr(path, e))?;
            if text {
                chart.configure_mesh().disable_mesh().x_desc("longitude (deg, from L towards P)").y_desc("latitude (deg, S up)").draw().map_err(|e| perr(path, e))?;
            }
            let b = map.cell_deg;
            let cells = map.thickness_mm.iter().enumerate().filter(|(_, t)| t.is_finite()).map(|(c, &t)| {
                let (x0, y0) = ((c % map.nx) as f64 * b - 180.0, (c / map.nx) as f64 * b - 90.0);
                Rectangle::new([(x0, y0), (x0 + b, y0 + b)], colour(t).filled())
            });
            chart.draw_series(cells).map_err(|e| perr(path, e))?;
        }
        // Colour bar.
        let bw = w - 200;
        for i in 0..bw {
            let t = tmax * i as f64 / bw as f64;
            bar.draw(&Rectangle::new([(100 + i as i32, 10), (101 + i as i32, 30)], colour(t).filled())).map_err(|e| perr(path, e))?;
        }
        if text {
            bar.draw(&Text::new("0 mm", (55, 12), ("sans-serif", 14))).map_err(|e| perr(path, e))?;
            bar.draw(&Text::new(format!("{tmax:.1} mm"), (105 + bw as i32, 12), ("sans-serif", 14))).map_err(|e| perr(path, e))?;
        }
    Ok(())
    })
}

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

/// Where to swab next: the kidney surface seen from the swabbed side (left) and from the far
/// side (right), orthographic, each vertex coloured by the gain of one more swab point there
/// (viridis, 0 to the largest), the swab's points black, the tumor centre a red cross.
pub fn guidance_png(path: &Path, surface: &crate::mesh::TriMesh, g: &crate::pipeline::Guidance, tumor_centre: &Point3) -> Result<(), OutputError> {
    let text = fonts_available();
    let (w, h) = (PANEL * 2 + 40, PANEL + if text { 90 } else { 0 });
    let n = surface.vertices.len().max(1) as f64;
    let c = Point3::from(surface.vertices.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n);
    let s = Point3::from(g.swab_image.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / g.swab_image.len().max(1) as f64);
    let view = (s - c).try_normalize(1e-9).unwrap_or_else(Vector3::z);
    let e1 = Vector3::z().cross(&view).try_normalize(1e-6).unwrap_or_else(|| Vector3::x().cross(&view).normalize());
    let e2 = view.cross(&e1);
    let extent = surface.vertices.iter().map(|p| (p - c).norm()).fold(1.0, f64::max) * 1.05;
    let scale = (PANEL as f64 / 2.0) / extent;
    let gmax = g.gain_mm2.iter().copied().filter(|x| x.is_finite()).fold(0.0, f64::max).max(1e-12);
    let colour = |x: f64| ColorMap::<RGBColor, f64>::get_color(&ViridisRGB, (x / gmax).clamp(0.0, 1.0));
    png_figure(path, (w, h), |root| {
        let y0 = if text { 30 } else { 0 };
        for (k, side) in [1.0, -1.0].into_iter().enumerate() {
            let x0 = 10 + k as i32 * (PANEL as i32 + 20);
            let v = view * side;
            // Mirror the horizontal axis from behind, so the two panels read as one turned.
            let (a, b) = (e1 * side, e2);
            let at = |p: &Point3| (x0 + (PANEL as f64 / 2.0 + (p - c).dot(&a) * scale) as i32, y0 + (PANEL as f64 / 2.0 - (p - c).dot(&b) * scale) as i32);
            // Every triangle, rasterised with a depth buffer (the nearest surface wins), its gain
            // interpolated between its vertices.
            let n = PANEL as usize;
            let mut depth = vec![f64::NEG_INFINITY; n * n];
            let mut gain = vec![f64::NAN; n * n];
            let proj = |p: &Point3| (n as f64 / 2.0 + (p - c).dot(&a) * scale, n as f64 / 2.0 - (p - c).dot(&b) * scale, (p - c).dot(&v));
            for t in &surface.triangles {
                let [i, j, k] = t.map(|x| x as usize);
                let vals = [i, j, k].map(|x| g.gain_mm2.get(x).copied().unwrap_or(f64::NAN));
                let [p, q, r] = [i, j, k].map(|x| proj(&surface.vertices[x]));
                let area = (q.0 - p.0) * (r.1 - p.1) - (q.1 - p.1) * (r.0 - p.0);
                if area.abs() < 1e-12 || !vals.iter().all(|x| x.is_finite()) {
                    continue;
                }
                let (xl, xh) = (p.0.min(q.0).min(r.0).floor().max(0.0) as usize, (p.0.max(q.0).max(r.0).ceil() as usize).min(n - 1));
                let (yl, yh) = (p.1.min(q.1).min(r.1).floor().max(0.0) as usize, (p.1.max(q.1).max(r.1).ceil() as usize).min(n - 1));
                for y in yl..=yh {
                    for x in xl..=xh {
                        let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                        let w0 = ((q.0 - px) * (r.1 - py) - (q.1 - py) * (r.0 - px)) / area;
                        let w1 = ((r.0 - px) * (p.1 - py) - (r.1 - py) * (p.0 - px)) / area;
                        let w2 = 1.0 - w0 - w1;
                        if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                            continue;
                        }
                        let z = w0 * p.2 + w1 * q.2 + w2 * r.2;
                        let cell = y * n + x;
                        if z > depth[cell] {
                            depth[cell] = z;
                            gain[cell] = w0 * vals[0] + w1 * vals[1] + w2 * vals[2];
                        }
                    }
                }
            }
            for y in 0..n {
                for x in 0..n {
                    let px = gain[y * n + x];
                    let col = if px.is_finite() { colour(px) } else { RGBColor(20, 20, 24) };
                    root.draw_pixel((x0 + x as i32, y0 + y as i32), &col).map_err(|e| perr(path, e))?;
                }
            }
            if side > 0.0 {
                for p in &g.swab_image {
                    let (x, y) = at(p);
                    root.draw(&Rectangle::new([(x, y), (x + 1, y + 1)], BLACK.filled())).map_err(|e| perr(path, e))?;
                }
            }
            let (tx, ty) = at(tumor_centre);
            for d in [(-6, 0, 6, 0), (0, -6, 0, 6)] {
                root.draw(&PathElement::new(vec![(tx + d.0, ty + d.1), (tx + d.2, ty + d.3)], RGBColor(230, 40, 40).stroke_width(3))).map_err(|e| perr(path, e))?;
            }
            if text {
                let title = if side > 0.0 { "the swabbed side (swab points black)" } else { "the far side" };
                root.draw(&Text::new(title, (x0, 6), ("sans-serif", 17))).map_err(|e| perr(path, e))?;
            }
        }
        if text {
            let bw = (w - 260) as i32;
            let yb = y0 + PANEL as i32 + 14;
            for i in 0..bw {
                root.draw(&Rectangle::new([(130 + i, yb), (131 + i, yb + 16)], colour(gmax * i as f64 / bw as f64).filled())).map_err(|e| perr(path, e))?;
            }
            root.draw(&Text::new("0", (110, yb), ("sans-serif", 14))).map_err(|e| perr(path, e))?;
            root.draw(&Text::new(format!("{gmax:.3} mm²"), (136 + bw, yb), ("sans-serif", 14))).map_err(|e| perr(path, e))?;
            root.draw(&Text::new(
                format!("how much one more swab point there lowers the expected squared registration error at the tumor (red cross; now {:.2} mm RMS)", g.error_rms_mm),
                (10, yb + 24),
                ("sans-serif", 14),
            ))
            .map_err(|e| perr(path, e))?;
        }
        Ok(())
    })
}

/// The live preview converging (`safemargin preview`): left, the RMS registration error at the
/// tumor against the swab points (the ensemble's where a margin was grown, the linearised one
/// at every step, the limit below which a margin is grown) and each preview margin's volume;
/// right, an axial slice through `centre` with the kidney, the tumor, the structure at risk and
/// every preview margin's outline, light (few points) to dark (the whole swab).
#[allow(clippy::too_many_arguments)]
pub fn preview_png(path: &Path, steps: &[crate::report::PreviewStep], limit_mm: f64, geometry: &crate::volume::Geometry, kidney: &[u8], tumor: &[u8], structure: Option<&crate::volume::Mask>, margins: &[(usize, Vec<u8>)], centre: &Point3) -> Result<(), OutputError> {
    let text = fonts_available();
    let (w, h) = (PANEL * 2 + 60, PANEL + if text { 80 } else { 0 });
    let shade = |k: usize| {
        let u = if margins.len() > 1 { k as f64 / (margins.len() - 1) as f64 } else { 1.0 };
        RGBColor((200.0 - 170.0 * u) as u8, (240.0 - 90.0 * u) as u8, (120.0 - 60.0 * u) as u8)
    };
    png_figure(path, (w, h), |root| {
        let y0 = if text { 30 } else { 0 };
        let (body, _) = root.split_vertically(PANEL + y0 as u32 + 20);
        let (left, right) = body.split_horizontally(PANEL + 40);
        let (top, bottom) = left.margin(y0 as u32, 0, 0, 0).split_vertically(PANEL * 3 / 5);
        let xmax = steps.iter().map(|s| s.swab_points).max().unwrap_or(1) as f64 * 1.05;
        let ymax = steps.iter().map(|s| s.stopped_at_error_rms_mm.unwrap_or(0.0).max(s.error_rms_at_tumor_mm.unwrap_or(0.0))).filter(|e| e.is_finite()).fold(limit_mm, f64::max) * 1.5;
        let mut c = ChartBuilder::on(&top)
            .margin(8)
            .x_label_area_size(if text { 20 } else { 0 })
            .y_label_area_size(if text { 50 } else { 0 })
            .build_cartesian_2d(0.0..xmax, (0.1..ymax).log_scale())
            .map_err(|e| perr(path, e))?;
        if text {
            c.configure_mesh().y_desc("error at the tumor, mm RMS").label_style(("sans-serif", 12)).draw().map_err(|e| perr(path, e))?;
        }
        c.draw_series(LineSeries::new([(0.0, limit_mm), (xmax, limit_mm)], RGBColor(150, 150, 150).stroke_width(1))).map_err(|e| perr(path, e))?;
        c.draw_series(LineSeries::new(steps.iter().filter(|s| s.margin).map(|s| (s.swab_points as f64, s.predicted_error_rms_mm)), RGBColor(60, 120, 255).stroke_width(2))).map_err(|e| perr(path, e))?;
        c.draw_series(steps.iter().filter_map(|s| s.error_rms_at_tumor_mm.map(|e| Circle::new((s.swab_points as f64, e), 4, RGBColor(40, 150, 60).filled())))).map_err(|e| perr(path, e))?;
        // No margin yet: the error that stopped it (red), or the registration refused (at the top).
        c.draw_series(steps.iter().filter(|s| !s.margin).map(|s| {
            let y = s.stopped_at_error_rms_mm.filter(|e| e.is_finite()).map_or(ymax / 1.3, |e| e.min(ymax / 1.3));
            Cross::new((s.swab_points as f64, y), 5, RGBColor(220, 50, 50).stroke_width(2))
        }))
        .map_err(|e| perr(path, e))?;
        let vmax = steps.iter().filter_map(|s| s.margin_volume_cm3).fold(1.0, f64::max) * 1.2;
        let mut v = ChartBuilder::on(&bottom)
            .margin(8)
            .x_label_area_size(if text { 30 } else { 0 })
            .y_label_area_size(if text { 50 } else { 0 })
            .build_cartesian_2d(0.0..xmax, 0.0..vmax)
            .map_err(|e| perr(path, e))?;
        if text {
            v.configure_mesh().x_desc("swab points").y_desc("margin, cm³").label_style(("sans-serif", 12)).draw().map_err(|e| perr(path, e))?;
        }
        let grown: Vec<(f64, f64)> = steps.iter().filter_map(|s| s.margin_volume_cm3.map(|x| (s.swab_points as f64, x))).collect();
        v.draw_series(LineSeries::new(grown.iter().copied(), RGBColor(40, 150, 60).stroke_width(2))).map_err(|e| perr(path, e))?;
        v.draw_series(grown.iter().enumerate().map(|(k, &p)| Circle::new(p, 4, shade(k).filled()))).map_err(|e| perr(path, e))?;
        // The slice: radiological axial view, 45 mm field.
        let fov_mm = 45.0;
        let mm_per_px = fov_mm / PANEL as f64;
        let (x0, sy0) = (PANEL as i32 + 50, y0);
        let point = |px: i64, py: i64| centre + Vector3::x() * ((px as f64 - PANEL as f64 / 2.0) * mm_per_px) + Vector3::y() * ((py as f64 - PANEL as f64 / 2.0) * mm_per_px);
        let on = |d: &[u8], px: i64, py: i64| geometry.nearest_voxel(&point(px, py)).is_some_and(|i| d[i] != 0);
        let in_structure = |px: i64, py: i64| structure.is_some_and(|m| m.geometry.nearest_voxel(&point(px, py)).is_some_and(|i| m.data[i] != 0));
        for py in 0..PANEL as i64 {
            for px in 0..PANEL as i64 {
                let mut col = RGBColor(20, 20, 24);
                if on(kidney, px, py) {
                    col = RGBColor(150, 130, 120);
                }
                if in_structure(px, py) {
                    col = RGBColor(235, 205, 60);
                }
                if on(tumor, px, py) {
                    col = RGBColor(210, 50, 50);
                }
                for (k, (_, m)) in margins.iter().enumerate() {
                    let here = on(m, px, py);
                    if here != on(m, px + 1, py) || here != on(m, px, py + 1) {
                        col = shade(k);
                    }
                }
                right.draw_pixel((x0 - (PANEL as i32 + 40) + px as i32, sy0 + py as i32), &col).map_err(|e| perr(path, e))?;
            }
        }
        if text {
            let style = ("sans-serif", 16).into_font().color(&BLACK);
            root.draw_text("live preview: error at the tumor (green: ensemble, blue: linearised; red x: no margin yet; grey: limit)", &style, (10, 6)).map_err(|e| perr(path, e))?;
            let legend = format!("axial, {fov_mm:.0} mm: red tumor, yellow collecting system, outlines: preview margins at {} points", margins.iter().map(|(n, _)| n.to_string()).collect::<Vec<_>>().join(", "));
            root.draw_text(&legend, &("sans-serif", 14).into_font().color(&BLACK), (10, h as i32 - 24)).map_err(|e| perr(path, e))?;
        }
        Ok(())
    })
}

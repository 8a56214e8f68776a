//! PNG figures like the paper's, drawn with plotters and the bundled DejaVu Sans.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::experiment::MethodKind;
use crate::fit::eval::ErrorStats;
use crate::integrate::trajectory::Trajectories;

static FONT: Once = Once::new();
const FONT_BYTES: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers the bundled font for the figures of other report modules.
pub(crate) fn register_font() {
    font();
}

fn font() {
    FONT.call_once(|| {
        // The font is bundled and valid; a failure here leaves text undrawn, not a panic.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT_BYTES);
    });
}

pub(crate) fn plot_err<E: std::fmt::Display>(path: &Path) -> impl FnOnce(E) -> Error + '_ {
    move |e| Error::Plot(format!("{}: {e}", path.display()))
}

/// Method colours, in report order.
pub fn method_color(kind: MethodKind) -> RGBColor {
    match kind {
        MethodKind::Pretrain => RGBColor(44, 160, 44),
        MethodKind::Kde => RGBColor(255, 127, 14),
        MethodKind::Bkde => RGBColor(214, 39, 40),
        MethodKind::Edmd => RGBColor(31, 119, 180),
    }
}

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { 0.5 };
    (lo - pad, hi + pad)
}

/// Fig. 1: 2-D histogram (50x50 bins) of the first two state variables of the samples.
pub fn sample_histogram(path: &Path, states: &[f64], d: usize, names: &[String]) -> Result<()> {
    font();
    let root = BitMapBackend::new(path, (720, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(path))?;
    let (j0, j1) = (0, 1.min(d - 1));
    let xs = || states.chunks_exact(d).map(|s| s[j0]);
    let ys = || states.chunks_exact(d).map(|s| s[j1]);
    let (x0, x1) = range(xs());
    let (y0, y1) = range(ys());
    const BINS: usize = 50;
    let mut counts = vec![0u32; BINS * BINS];
    for s in states.chunks_exact(d) {
        let i = (((s[j0] - x0) / (x1 - x0)) * BINS as f64).clamp(0.0, BINS as f64 - 1.0) as usize;
        let j = (((s[j1] - y0) / (y1 - y0)) * BINS as f64).clamp(0.0, BINS as f64 - 1.0) as usize;
        counts[i * BINS + j] += 1;
    }
    let max = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    let (plot, bar) = root.split_horizontally(610);
    let mut chart = ChartBuilder::on(&plot)
        .caption(
            format!("QMC samples (N = {}, {BINS}x{BINS} bins)", states.len() / d),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(plot_err(path))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(&names[j0])
        .y_desc(&names[j1])
        .draw()
        .map_err(plot_err(path))?;
    let (dx, dy) = ((x1 - x0) / BINS as f64, (y1 - y0) / BINS as f64);
    chart
        .draw_series((0..BINS * BINS).filter(|k| counts[*k] > 0).map(|k| {
            let (i, j) = (k / BINS, k % BINS);
            let c = ViridisRGB.get_color_normalized(counts[k] as f64, 0.0, max);
            Rectangle::new(
                [
                    (x0 + i as f64 * dx, y0 + j as f64 * dy),
                    (x0 + (i + 1) as f64 * dx, y0 + (j + 1) as f64 * dy),
                ],
                c.filled(),
            )
        }))
        .map_err(plot_err(path))?;
    // Colour bar.
    let mut cb = ChartBuilder::on(&bar)
        .margin_top(45)
        .margin_bottom(52)
        .margin_right(8)
        .margin_left(4)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..1.0, 0.0..max)
        .map_err(plot_err(path))?;
    cb.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_labels(6)
        .y_label_style(("sans-serif", 13))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .draw()
        .map_err(plot_err(path))?;
    cb.draw_series((0..100).map(|k| {
        let (a, b) = (k as f64 / 100.0 * max, (k + 1) as f64 / 100.0 * max);
        Rectangle::new(
            [(0.0, a), (1.0, b)],
            ViridisRGB.get_color_normalized(a, 0.0, max).filled(),
        )
    }))
    .map_err(plot_err(path))?;
    root.present().map_err(plot_err(path))?;
    Ok(())
}

/// One curve of an epoch plot.
pub struct Curve<'a> {
    pub label: &'a str,
    pub color: RGBColor,
    pub points: Vec<(f64, f64)>,
}

/// Fig. 3: state MSE over epochs (log scale), the swap and the recomputes marked.
pub fn mse_history(
    path: &Path,
    curves: &[Curve],
    swap_epoch: Option<f64>,
    rekde_epochs: &[f64],
) -> Result<()> {
    font();
    let root = BitMapBackend::new(path, (960, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(path))?;
    let pos = || {
        curves
            .iter()
            .flat_map(|c| c.points.iter().map(|p| p.1))
            .filter(|v| v.is_finite() && *v > 0.0)
    };
    let lo = pos().fold(f64::INFINITY, f64::min);
    let hi = pos().fold(0.0, f64::max);
    let (lo, hi) = if lo.is_finite() && hi > 0.0 {
        (lo / 2.0, hi * 2.0)
    } else {
        (1e-10, 1.0)
    };
    let x_max = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption("State MSE during training", ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(42)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..x_max, (lo..hi).log_scale())
        .map_err(plot_err(path))?;
    chart
        .configure_mesh()
        .light_line_style(WHITE)
        .x_desc("epoch")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_desc("state MSE")
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()
        .map_err(plot_err(path))?;
    for c in curves {
        let color = c.color;
        chart
            .draw_series(LineSeries::new(
                c.points
                    .iter()
                    .copied()
                    .filter(|p| p.1.is_finite() && p.1 > 0.0),
                color.stroke_width(2),
            ))
            .map_err(plot_err(path))?
            .label(c.label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    if let Some(s) = swap_epoch {
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(s, lo), (s, hi)],
                BLACK.stroke_width(1),
            )))
            .map_err(plot_err(path))?
            .label("KDE swap")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
    }
    if !rekde_epochs.is_empty() {
        let grey = RGBColor(150, 150, 150);
        // Many recomputes (one per step) become ticks along the bottom instead of lines.
        let top = if rekde_epochs.len() > 20 {
            lo * 2.0
        } else {
            hi
        };
        chart
            .draw_series(
                rekde_epochs
                    .iter()
                    .map(|&e| PathElement::new(vec![(e, lo), (e, top)], grey.stroke_width(1))),
            )
            .map_err(plot_err(path))?
            .label("A_KDE recomputed")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], grey));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(plot_err(path))?;
    root.present().map_err(plot_err(path))?;
    Ok(())
}

/// Figs. 4 and 9: trajectory `k` of the truth (black) and of each method's re-encoded
/// prediction, one panel per state variable.
pub fn trajectories(
    path: &Path,
    truth: &Trajectories,
    methods: &[(MethodKind, &Trajectories)],
    k: usize,
    names: &[String],
    dt: f64,
) -> Result<()> {
    font();
    let d = truth.dim();
    let cols = if d > 2 { 3 } else { d };
    let rows = d.div_ceil(cols);
    let root =
        BitMapBackend::new(path, (440 * cols as u32, 330 * rows as u32 + 40)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(path))?;
    let (title, body) = root.split_vertically(40);
    title
        .titled(
            &format!("Trajectory {k}: truth (black) and re-encoded predictions"),
            ("sans-serif", 22),
        )
        .map_err(plot_err(path))?;
    let steps = truth.n_states();
    for (i, area) in body.split_evenly((rows, cols)).iter().enumerate().take(d) {
        let series = |t: &Trajectories| -> Vec<(f64, f64)> {
            (0..steps)
                .map(|s| (s as f64 * dt, t.state(k, s)[i]))
                .collect()
        };
        let truth_pts = series(truth);
        let (y0, y1) = range(
            truth_pts.iter().map(|p| p.1).chain(
                methods
                    .iter()
                    .flat_map(|(_, t)| series(t).into_iter().map(|p| p.1)),
            ),
        );
        let mut chart = ChartBuilder::on(area)
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..(steps - 1) as f64 * dt, y0..y1)
            .map_err(plot_err(path))?;
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .x_desc("t [s]")
            .y_desc(&names[i])
            .draw()
            .map_err(plot_err(path))?;
        for (name, t) in methods {
            let color = method_color(*name);
            chart
                .draw_series(LineSeries::new(series(t), color.stroke_width(2)))
                .map_err(plot_err(path))?
                .label(name.key())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        chart
            .draw_series(LineSeries::new(truth_pts, BLACK.stroke_width(1)))
            .map_err(plot_err(path))?
            .label("truth")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
        if i == 0 {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(plot_err(path))?;
        }
    }
    root.present().map_err(plot_err(path))?;
    Ok(())
}

/// Figs. 5 and 8: phase planes `(names[a], names[b])` for each pair; the truth of the
/// first `count` trajectories in black and each method's prediction in its colour.
pub fn phase_planes(
    path: &Path,
    truth: &Trajectories,
    methods: &[(MethodKind, &Trajectories)],
    pairs: &[(usize, usize)],
    count: usize,
    names: &[String],
) -> Result<()> {
    font();
    let panels = 1 + methods.len();
    let root = BitMapBackend::new(path, (380 * panels as u32, 340 * pairs.len() as u32 + 40))
        .into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(path))?;
    let (title, body) = root.split_vertically(40);
    title
        .titled(
            &format!(
                "Phase planes of {} validation trajectories: truth, then each method (re-encoded)",
                count.min(truth.n_traj())
            ),
            ("sans-serif", 20),
        )
        .map_err(plot_err(path))?;
    let areas = body.split_evenly((pairs.len(), panels));
    let n = count.min(truth.n_traj());
    for (r, &(a, b)) in pairs.iter().enumerate() {
        let all = std::iter::once(truth).chain(methods.iter().map(|m| m.1));
        // The truth's range (a diverging prediction would otherwise flatten the plot).
        let truth_pts = (0..n).flat_map(|k| (0..truth.n_states()).map(move |s| (k, s)));
        let (x0, x1) = range(truth_pts.clone().map(|(k, s)| truth.state(k, s)[a]));
        let (y0, y1) = range(truth_pts.map(|(k, s)| truth.state(k, s)[b]));
        for (c, t) in all.enumerate() {
            let (label, color) = if c == 0 {
                ("truth", BLACK)
            } else {
                (methods[c - 1].0.key(), method_color(methods[c - 1].0))
            };
            let mut chart = ChartBuilder::on(&areas[r * panels + c])
                .caption(label, ("sans-serif", 17))
                .margin(8)
                .x_label_area_size(34)
                .y_label_area_size(52)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(plot_err(path))?;
            chart
                .configure_mesh()
                .light_line_style(WHITE)
                .x_desc(&names[a])
                .y_desc(&names[b])
                .draw()
                .map_err(plot_err(path))?;
            for k in 0..n {
                let line: Vec<(f64, f64)> = (0..t.n_states())
                    .map(|s| (t.state(k, s)[a], t.state(k, s)[b]))
                    .filter(|p| {
                        p.0.is_finite()
                            && p.1.is_finite()
                            && (x0..=x1).contains(&p.0)
                            && (y0..=y1).contains(&p.1)
                    })
                    .collect();
                chart
                    .draw_series(LineSeries::new(line, color.mix(0.7).stroke_width(1)))
                    .map_err(plot_err(path))?;
            }
        }
    }
    root.present().map_err(plot_err(path))?;
    Ok(())
}

/// Figs. 6 and 10: MAE per step with a ±1σ band, one row per method, one column per
/// state variable.
/// `ranges[i]`: the spread (max - min) of variable `i` in the truth.
pub fn mae_bands(
    path: &Path,
    methods: &[(MethodKind, &ErrorStats)],
    names: &[String],
    ranges: &[f64],
) -> Result<()> {
    font();
    let d = names.len();
    let root = BitMapBackend::new(path, (360 * d as u32, 250 * methods.len() as u32 + 40))
        .into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(path))?;
    let (title, body) = root.split_vertically(40);
    title
        .titled(
            "MAE per step (re-encoded rollout), band: ±1σ over trajectories",
            ("sans-serif", 20),
        )
        .map_err(plot_err(path))?;
    let areas = body.split_evenly((methods.len(), d));
    for (r, &(kind, stats)) in methods.iter().enumerate() {
        let (name, color) = (kind.key(), method_color(kind));
        for i in 0..d {
            let steps = stats.mean.len();
            let mean: Vec<f64> = stats.mean.iter().map(|m| m[i]).collect();
            let std: Vec<f64> = stats.std.iter().map(|s| s[i]).collect();
            let tops: Vec<f64> = mean.iter().zip(&std).map(|(m, s)| m + s).collect();
            let max = tops
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold(0.0, f64::max);
            // A diverging rollout would flatten the axis: cap it at twice the variable's
            // range in the truth (an error beyond that says nothing more) and say so.
            let cap = 2.0 * ranges[i];
            let capped = cap > 0.0 && (max > cap || tops.iter().any(|v| !v.is_finite()));
            let hi = if capped { cap } else { max };
            let hi = if hi > 0.0 { hi * 1.05 } else { 1.0 };
            let caption = if capped {
                format!("{name}: {} (diverges, axis capped)", names[i])
            } else {
                format!("{name}: {}", names[i])
            };
            let mut chart = ChartBuilder::on(&areas[r * d + i])
                .caption(caption, ("sans-serif", 16))
                .margin(8)
                .x_label_area_size(32)
                .y_label_area_size(62)
                .build_cartesian_2d(0.0..(steps - 1).max(1) as f64, 0.0..hi)
                .map_err(plot_err(path))?;
            chart
                .configure_mesh()
                .light_line_style(WHITE)
                .x_desc("step")
                .x_label_formatter(&|v| format!("{v:.0}"))
                .y_label_formatter(&|v| format!("{v:.1e}"))
                .draw()
                .map_err(plot_err(path))?;
            let upper: Vec<(f64, f64)> = (0..steps)
                .map(|t| (t as f64, (mean[t] + std[t]).min(hi)))
                .filter(|p| p.1.is_finite())
                .collect();
            let lower: Vec<(f64, f64)> = (0..steps)
                .rev()
                .map(|t| (t as f64, (mean[t] - std[t]).max(0.0).min(hi)))
                .collect();
            let band: Vec<(f64, f64)> = upper
                .into_iter()
                .chain(lower)
                .filter(|p| p.1.is_finite())
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(
                    band,
                    color.mix(0.25).filled(),
                )))
                .map_err(plot_err(path))?;
            chart
                .draw_series(LineSeries::new(
                    (0..steps)
                        .map(|t| (t as f64, mean[t]))
                        .take_while(|p| p.1.is_finite() && p.1 <= hi),
                    color.stroke_width(2),
                ))
                .map_err(plot_err(path))?;
        }
    }
    root.present().map_err(plot_err(path))?;
    Ok(())
}

/// The replicates' MAE per step (`bkde edmd --replicates R`), one column per state: above,
/// the mean over the replicates with a band of ±2 standard errors (about 95 % of the mean's
/// sampling error); below, that standard error relative to the mean, the sampling error a
/// larger N would shrink (the band is often too thin to see beside the model's own error).
pub fn mae_replicates(
    path: &Path,
    title: &str,
    curve: &crate::experiment::replicates::MaeCurveSe,
    names: &[String],
) -> Result<()> {
    font();
    let d = names.len().max(1);
    let cols = d.min(3);
    let rows = d.div_ceil(cols);
    let root = BitMapBackend::new(path, (480 * cols as u32, 2 * 300 * rows as u32 + 40))
        .into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(path))?;
    let (head, body) = root.split_vertically(40);
    head.titled(title, ("sans-serif", 20))
        .map_err(plot_err(path))?;
    let areas = body.split_evenly((2 * rows, cols));
    let color = method_color(MethodKind::Edmd);
    let steps = curve.mean.len();
    let finite = |v: f64| v.is_finite() && v > 0.0;
    // Step 0 (the initial states, no error) is left out of the log axes.
    let log_range = |values: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) = values
            .filter(|&v| finite(v))
            .fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            });
        if lo.is_finite() && hi > lo {
            (lo / 2.0, hi * 2.0)
        } else {
            (1e-10, 1.0)
        }
    };
    for i in 0..names.len() {
        let mean: Vec<f64> = curve.mean.iter().map(|m| m[i]).collect();
        let se: Vec<f64> = curve.se.iter().map(|s| s[i]).collect();
        let upper: Vec<f64> = mean.iter().zip(&se).map(|(m, s)| m + 2.0 * s).collect();
        // A lower edge at or below zero (a wide band on a log axis) is drawn at a tenth of
        // the mean.
        let lower: Vec<f64> = mean
            .iter()
            .zip(&se)
            .map(|(m, s)| {
                if m - 2.0 * s > 0.0 {
                    m - 2.0 * s
                } else {
                    m / 10.0
                }
            })
            .collect();
        let (lo, hi) = log_range(&mut lower[1..].iter().chain(&upper[1..]).copied());
        let x_max = (steps.max(2) - 1) as f64;
        let area = &areas[(i / cols) * cols + i % cols];
        let mut chart = step_log_panel(path, area, &format!("{}: MAE", names[i]), x_max, lo, hi)?;
        let band: Vec<(f64, f64)> = (1..steps)
            .map(|t| (t as f64, upper[t]))
            .chain((1..steps).rev().map(|t| (t as f64, lower[t])))
            .filter(|p| finite(p.1))
            .map(|(t, v)| (t, v.clamp(lo, hi)))
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(
                band,
                color.mix(0.25).filled(),
            )))
            .map_err(plot_err(path))?;
        chart
            .draw_series(LineSeries::new(
                (1..steps)
                    .map(|t| (t as f64, mean[t]))
                    .filter(|p| finite(p.1))
                    .map(|(t, v)| (t, v.min(hi))),
                color.stroke_width(2),
            ))
            .map_err(plot_err(path))?;
        let relative: Vec<(f64, f64)> = (1..steps)
            .map(|t| (t as f64, se[t] / mean[t]))
            .filter(|p| finite(p.1))
            .collect();
        let (lo, hi) = log_range(&mut relative.iter().map(|p| p.1));
        let area = &areas[(rows + i / cols) * cols + i % cols];
        let caption = format!("{}: standard error / mean", names[i]);
        let mut chart = step_log_panel(path, area, &caption, x_max, lo, hi)?;
        chart
            .draw_series(LineSeries::new(relative, color.stroke_width(2)))
            .map_err(plot_err(path))?;
    }
    root.present().map_err(plot_err(path))?;
    Ok(())
}

/// A panel of values against the step `0..x_max` on a log axis `lo..hi`, its mesh drawn.
fn step_log_panel<'a, 'b>(
    path: &Path,
    area: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    caption: &str,
    x_max: f64,
    lo: f64,
    hi: f64,
) -> Result<
    ChartContext<
        'a,
        BitMapBackend<'b>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, LogCoord<f64>>,
    >,
> {
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(62)
        .build_cartesian_2d(0.0..x_max, (lo..hi).log_scale())
        .map_err(plot_err(path))?;
    chart
        .configure_mesh()
        .light_line_style(WHITE)
        .x_desc("step")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()
        .map_err(plot_err(path))?;
    Ok(chart)
}

/// One line of [`mae_curves`]: a label, a colour, whether it is dashed, and its MAE.
pub struct MaeCurve<'a> {
    pub label: String,
    pub color: RGBColor,
    pub dashed: bool,
    pub stats: &'a ErrorStats,
}

/// MAE per step on a log axis, one panel per state variable, one line per curve (the
/// linear rollouts before and after stabilisation). Values beyond `cap` (a diverging
/// rollout) are clipped to it, so one curve does not flatten the others.
pub fn mae_curves(
    path: &Path,
    title: &str,
    curves: &[MaeCurve],
    names: &[String],
    cap: f64,
) -> Result<()> {
    font();
    let d = names.len();
    let cols = d.min(3);
    let rows = d.div_ceil(cols);
    let root =
        BitMapBackend::new(path, (480 * cols as u32, 340 * rows as u32 + 40)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(path))?;
    let (head, body) = root.split_vertically(40);
    head.titled(title, ("sans-serif", 20))
        .map_err(plot_err(path))?;
    let areas = body.split_evenly((rows, cols));
    for i in 0..d {
        let values = || {
            curves
                .iter()
                .flat_map(move |c| c.stats.mean.iter().map(move |m| m[i]))
                .filter(|v| v.is_finite() && *v > 0.0)
                .map(|v| v.min(cap))
        };
        let lo = values().fold(f64::INFINITY, f64::min);
        let hi = values().fold(0.0, f64::max);
        let (lo, hi) = if lo.is_finite() && hi > lo {
            (lo / 2.0, hi * 2.0)
        } else {
            (1e-10, 1.0)
        };
        let steps = curves.iter().map(|c| c.stats.mean.len()).max().unwrap_or(1);
        let mut chart = ChartBuilder::on(&areas[i])
            .caption(&names[i], ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(62)
            .build_cartesian_2d(0.0..(steps - 1).max(1) as f64, (lo..hi).log_scale())
            .map_err(plot_err(path))?;
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .x_desc("step")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()
            .map_err(plot_err(path))?;
        for c in curves {
            let points: Vec<(f64, f64)> = c
                .stats
                .mean
                .iter()
                .enumerate()
                .map(|(t, m)| (t as f64, m[i]))
                .filter(|p| p.1 > 0.0 && !p.1.is_nan())
                .map(|(t, v)| (t, v.min(cap)))
                .collect();
            let color = c.color;
            let style = color.stroke_width(2);
            let series = if c.dashed {
                chart.draw_series(DashedLineSeries::new(points, 6, 4, style))
            } else {
                chart.draw_series(LineSeries::new(points, style))
            }
            .map_err(plot_err(path))?;
            if i == 0 {
                let dashed = c.dashed;
                series.label(c.label.clone()).legend(move |(x, y)| {
                    if dashed {
                        PathElement::new(vec![(x, y), (x + 8, y)], color.stroke_width(2))
                    } else {
                        PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                    }
                });
            }
        }
        if i == 0 {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::LowerRight)
                .draw()
                .map_err(plot_err(path))?;
        }
    }
    root.present().map_err(plot_err(path))?;
    Ok(())
}

/// Closed-loop runs (`bkde control`): one panel per state with the target dashed, one per
/// Panel `i` of a closed loop over time: state `i`, or input `i − d` (one fewer point).
fn loop_series(r: &crate::control::closed_loop::ClosedLoop, i: usize, dt: f64) -> Vec<(f64, f64)> {
    if i < r.d {
        (0..=r.steps())
            .map(|t| (t as f64 * dt, r.state(t)[i]))
            .collect()
    } else {
        (0..r.steps())
            .map(|t| (t as f64 * dt, r.inputs[t * r.p + i - r.d]))
            .collect()
    }
}

/// The target of state `i` over `steps`: one value held, or a reference, row `t` at step
/// `t` (the last held).
fn reference_line(target: &[f64], d: usize, i: usize, steps: usize, dt: f64) -> Vec<(f64, f64)> {
    let rows = (target.len() / d.max(1)).max(1);
    (0..=steps)
        .map(|t| (t as f64 * dt, target[t.min(rows - 1) * d + i]))
        .collect()
}

/// input with the box dashed; one colour per controller.
pub fn closed_loop(
    path: &Path,
    runs: &[(&str, &crate::control::closed_loop::ClosedLoop)],
    names: &[String],
    input_names: &[String],
    target: &[f64],
    bounds: &[crate::system::Interval],
    dt: f64,
) -> Result<()> {
    const COLORS: [RGBColor; 4] = [
        RGBColor(214, 39, 40),
        RGBColor(31, 119, 180),
        RGBColor(44, 160, 44),
        RGBColor(255, 127, 14),
    ];
    font();
    let (d, p) = (names.len(), input_names.len());
    let panels = d + p;
    let cols = panels.min(3);
    let rows = panels.div_ceil(cols);
    let root =
        BitMapBackend::new(path, (460 * cols as u32, 320 * rows as u32 + 40)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(path))?;
    let (head, body) = root.split_vertically(40);
    head.titled(
        "Closed loop on the true system (dashed: target / input box)",
        ("sans-serif", 20),
    )
    .map_err(plot_err(path))?;
    let areas = body.split_evenly((rows, cols));
    let steps = runs
        .iter()
        .map(|(_, r)| r.steps())
        .max()
        .unwrap_or(1)
        .max(1);
    let t_end = steps as f64 * dt;
    for i in 0..panels {
        let is_state = i < d;
        let series = |r: &crate::control::closed_loop::ClosedLoop| loop_series(r, i, dt);
        let reference = if is_state {
            reference_line(target, d, i, steps, dt)
        } else {
            Vec::new()
        };
        let guide: Vec<f64> = if is_state {
            reference.iter().map(|p| p.1).collect()
        } else {
            vec![bounds[i - d].lo, bounds[i - d].hi]
        };
        let (y0, y1) = range(
            runs.iter()
                .flat_map(|(_, r)| series(r).into_iter().map(|p| p.1))
                .chain(guide.iter().copied()),
        );
        let label = if is_state {
            &names[i]
        } else {
            &input_names[i - d]
        };
        let mut chart = ChartBuilder::on(&areas[i])
            .margin(10)
            .x_label_area_size(34)
            .y_label_area_size(62)
            .build_cartesian_2d(0.0..t_end, y0..y1)
            .map_err(plot_err(path))?;
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .x_desc("t [s]")
            .y_desc(label)
            .draw()
            .map_err(plot_err(path))?;
        let dashed: Vec<Vec<(f64, f64)>> = if is_state {
            vec![reference]
        } else {
            guide.iter().map(|g| vec![(0.0, *g), (t_end, *g)]).collect()
        };
        for line in dashed {
            chart
                .draw_series(DashedLineSeries::new(line, 6, 4, BLACK.stroke_width(1)))
                .map_err(plot_err(path))?;
        }
        for (k, (name, r)) in runs.iter().enumerate() {
            let color = COLORS[k % COLORS.len()];
            let s = chart
                .draw_series(LineSeries::new(series(r), color.stroke_width(2)))
                .map_err(plot_err(path))?;
            if i == 0 {
                s.label(*name).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            }
        }
        if i == 0 {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::LowerRight)
                .draw()
                .map_err(plot_err(path))?;
        }
    }
    root.present().map_err(plot_err(path))?;
    Ok(())
}

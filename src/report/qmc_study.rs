//! The outputs of `bkde qmc-study`: `metrics.json` (the settings, references, every point
//! and the fitted rates), `study.csv` (one row per case, sampler and N), `study.png` (the
//! log-log figure, one panel per case with `N^-1/2` and `N^-1` guides) and the summary.

use std::fmt::{self, Display, Formatter};
use std::io::Write;

use plotters::prelude::*;

use super::output::{Committed, OutputDir, RunStatus};
use super::plots::plot_err;
use super::write_json;
use crate::error::{Error, Result};
use crate::experiment::qmc_study::Study;
use crate::sampling::SamplerKind;
use crate::util::choice::Choice;

/// The colour of a sampler in the figure.
fn color(kind: SamplerKind) -> RGBColor {
    match kind {
        SamplerKind::Random => RGBColor(127, 127, 127),
        SamplerKind::Halton => RGBColor(31, 119, 180),
        SamplerKind::ScrambledHalton => RGBColor(44, 160, 44),
        SamplerKind::Sobol => RGBColor(214, 39, 40),
    }
}

/// The cases in the order they were measured.
fn cases(study: &Study) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for p in &study.points {
        if !out.contains(&p.case) {
            out.push(p.case.clone());
        }
    }
    out
}

/// Writes the study's directory and commits it.
pub fn write_study(study: &Study, out: OutputDir) -> Result<Committed> {
    write_json(&out.file("metrics.json"), study)?;
    let path = out.file("study.csv");
    let mut f = super::output::AtomicFile::create(&path)?;
    {
        let w = f.writer();
        let io = |e| Error::io(&path, e);
        writeln!(w, "case,sampler,n,error,mean").map_err(io)?;
        for p in &study.points {
            writeln!(
                w,
                "\"{}\",{},{},{:e},{:e}",
                p.case,
                p.sampler.key(),
                p.n,
                p.error,
                p.mean
            )
            .map_err(|e| Error::io(&path, e))?;
        }
    }
    f.commit()?;
    figure(study, &out.file("study.png"))?;
    out.commit(RunStatus::Complete)
}

/// The log-log figure: error against N per case, a line per sampler.
pub fn figure(study: &Study, path: &std::path::Path) -> Result<()> {
    super::plots::register_font();
    let cases = cases(study);
    let cols = 4usize;
    let rows = cases.len().div_ceil(cols).max(1);
    let root =
        BitMapBackend::new(path, (400 * cols as u32, 300 * rows as u32 + 40)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(path))?;
    let (head, body) = root.split_vertically(40);
    head.titled(
        "error against N (dashed: N^-1/2 and N^-1 through the first point)",
        ("sans-serif", 20),
    )
    .map_err(plot_err(path))?;
    let areas = body.split_evenly((rows, cols));
    for (case, area) in cases.iter().zip(areas.iter()) {
        let pts: Vec<_> = study
            .points
            .iter()
            .filter(|p| &p.case == case && p.error > 0.0 && p.error.is_finite())
            .collect();
        let (nlo, nhi) = pts.iter().fold((f64::INFINITY, 0.0f64), |(a, b), p| {
            (a.min(p.n as f64), b.max(p.n as f64))
        });
        let (elo, ehi) = pts.iter().fold((f64::INFINITY, 0.0f64), |(a, b), p| {
            (a.min(p.error), b.max(p.error))
        });
        if pts.is_empty() || nhi <= nlo {
            continue;
        }
        let mut chart = ChartBuilder::on(area)
            .caption(case, ("sans-serif", 14))
            .margin(6)
            .x_label_area_size(28)
            .y_label_area_size(56)
            .build_cartesian_2d(
                (nlo / 1.5..nhi * 1.5).log_scale(),
                (elo / 3.0..ehi * 3.0).log_scale(),
            )
            .map_err(plot_err(path))?;
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .x_label_formatter(&|v| format!("{v:.0e}"))
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()
            .map_err(plot_err(path))?;
        if let Some(first) = pts.first() {
            for power in [0.5, 1.0] {
                let guide: Vec<(f64, f64)> = [nlo, nhi]
                    .iter()
                    .map(|&n| (n, first.error * (n / first.n as f64).powf(-power)))
                    .collect();
                chart
                    .draw_series(DashedLineSeries::new(
                        guide,
                        4,
                        4,
                        BLACK.mix(0.4).stroke_width(1),
                    ))
                    .map_err(plot_err(path))?;
            }
        }
        for kind in SamplerKind::ALL.iter().copied() {
            let line: Vec<(f64, f64)> = pts
                .iter()
                .filter(|p| p.sampler == kind)
                .map(|p| (p.n as f64, p.error))
                .collect();
            if line.is_empty() {
                continue;
            }
            let c = color(kind);
            let series = chart
                .draw_series(LineSeries::new(line.clone(), c.stroke_width(2)))
                .map_err(plot_err(path))?;
            series.label(kind.key()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
            });
            chart
                .draw_series(line.iter().map(|&p| Circle::new(p, 3, c.filled())))
                .map_err(plot_err(path))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::LowerLeft)
            .label_font(("sans-serif", 11))
            .draw()
            .map_err(plot_err(path))?;
    }
    root.present().map_err(plot_err(path))?;
    Ok(())
}

/// The summary `bkde qmc-study` prints: each case's rate per sampler.
pub struct StudySummary<'a>(pub &'a Study);

impl Display for StudySummary<'_> {
    fn fmt(&self, f: &mut Formatter<'_>) -> fmt::Result {
        let s = self.0;
        let sizes = s.config.sizes();
        writeln!(
            f,
            "bkde qmc-study: N = {}..{}, {} replicates per randomised sampler, {:.1} s",
            sizes.first().copied().unwrap_or(0),
            sizes.last().copied().unwrap_or(0),
            s.config.replicates,
            s.seconds
        )?;
        writeln!(
            f,
            "rate of the error, slope of log error on log N (95 % interval):"
        )?;
        write!(f, "{:<40}", "case")?;
        for k in &s.config.samplers {
            write!(f, " {:>18}", k.key())?;
        }
        writeln!(f)?;
        for case in cases(s) {
            write!(f, "{case:<40}")?;
            for k in &s.config.samplers {
                match s.rates.iter().find(|r| r.case == case && r.sampler == *k) {
                    Some(r) if r.slope.is_finite() => {
                        write!(f, " {:>18}", format!("{:.2} ± {:.2}", r.slope, r.ci95))?
                    }
                    _ => write!(f, " {:>18}", "-")?,
                }
            }
            writeln!(f)?;
        }
        for r in s.references.iter().filter(|r| r.se > 0.0) {
            writeln!(
                f,
                "reference of {}: {:.10e} ± {:.1e} ({})",
                r.case, r.value, r.se, r.how
            )?;
        }
        Ok(())
    }
}

//! Figures (plotters), each written as SVG and PNG: line charts with optional log axes, heatmaps
//! and grouped bars, shared by `cotbus bench` and `cotbus report`. Text is laid out with DejaVu
//! Sans (fonts-dejavu-core, installed by setup.sh); without that file no figure is drawn and a
//! warning says so (the tables and data files are written all the same).

use anyhow::{anyhow, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// One named line (or, for bars, one bar per group: x is the group's index).
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// Axes of a chart.
pub struct Axes<'a> {
    pub title: &'a str,
    pub x: &'a str,
    pub y: &'a str,
    pub log_x: bool,
    pub log_y: bool,
}

const COLOURS: [RGBColor; 12] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(23, 190, 207),
    RGBColor(188, 189, 34),
    RGBColor(0, 0, 0),
    RGBColor(255, 187, 120),
];

const FONT_FILE: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

/// Registers DejaVu Sans as plotters' "sans-serif" for bitmaps, once; false when it is missing.
pub(crate) fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| match std::fs::read(FONT_FILE) {
        Ok(bytes) => {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
        }
        Err(_) => false,
    })
}

/// Something drawable on any backend.
trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static;
}

/// Writes `fig` to `path` (an .svg) and beside it as .png.
fn render(fig: &impl Figure, path: &Path) -> Result<()> {
    // Both backends measure text with the registered font while laying a chart out.
    if !font_ready() {
        eprintln!("warning: {FONT_FILE} is missing (apt-get install fonts-dejavu-core); {} not drawn", path.display());
        return Ok(());
    }
    let size = fig.size();
    {
        let root = SVGBackend::new(path, size).into_drawing_area();
        fig.draw(&root)?;
        root.present().map_err(|e| anyhow!("writing {}: {e}", path.display()))?;
    }
    let png = path.with_extension("png");
    let root = BitMapBackend::new(&png, size).into_drawing_area();
    fig.draw(&root)?;
    root.present().map_err(|e| anyhow!("writing {}: {e}", png.display()))?;
    Ok(())
}

fn e<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("drawing a figure: {e}")
}

fn range(values: impl Iterator<Item = f64>, log: bool) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite() && (!log || *v > 0.0))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return if log { (1.0, 10.0) } else { (0.0, 1.0) };
    }
    if log {
        (lo / 1.5, hi * 1.5)
    } else {
        let pad = ((hi - lo) * 0.05).max(1e-9);
        (lo - pad, hi + pad)
    }
}

struct LineChart<'a> {
    axes: &'a Axes<'a>,
    series: &'a [Series],
    /// Points only, no line through them (a scatter).
    points_only: bool,
    /// Named x positions, each drawn as a faint vertical line with its name (a scatter's
    /// subjects); the names step down the plot so near positions stay readable.
    marks: &'a [(f64, String)],
}

impl Figure for LineChart<'_> {
    fn size(&self) -> (u32, u32) {
        (900, 560)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let axes = self.axes;
        root.fill(&WHITE).map_err(e)?;
        let xs = self.series.iter().flat_map(|s| s.points.iter().map(|p| p.0));
        let (x0, x1) = range(xs.chain(self.marks.iter().map(|m| m.0)), axes.log_x);
        let (y0, mut y1) = range(self.series.iter().flat_map(|s| s.points.iter().map(|p| p.1)), axes.log_y);
        let (mut x1, mut legend_at) = (x1, SeriesLabelPosition::UpperLeft);
        if !self.marks.is_empty() && !axes.log_x && !axes.log_y {
            // A band above the points for the marks' names, a strip right of every point and
            // mark for the legend (so neither ever covers a point).
            (x1, y1) = (x1 + (x1 - x0) * 0.3, y1 + (y1 - y0) * 0.3);
            legend_at = SeriesLabelPosition::LowerRight;
        }
        let mut builder = ChartBuilder::on(root);
        builder.caption(axes.title, ("sans-serif", 20)).margin(16).x_label_area_size(44).y_label_area_size(70);
        macro_rules! draw {
            ($chart:expr) => {{
                let mut chart = $chart;
                chart.configure_mesh().x_desc(axes.x).y_desc(axes.y).draw().map_err(e)?;
                for (k, (x, name)) in self.marks.iter().enumerate() {
                    let grey = RGBColor(170, 170, 170);
                    chart.draw_series(LineSeries::new([(*x, y0), (*x, y1)], grey.stroke_width(1))).map_err(e)?;
                    let y = y1 - (y1 - y0) * (0.02 + 0.045 * (k % 5) as f64);
                    chart
                        .draw_series(std::iter::once(Text::new(name.clone(), (*x, y), ("sans-serif", 12))))
                        .map_err(e)?;
                }
                for (k, s) in self.series.iter().enumerate() {
                    let colour = COLOURS[k % COLOURS.len()];
                    let pts: Vec<(f64, f64)> = s
                        .points
                        .iter()
                        .copied()
                        .filter(|p| {
                            p.0.is_finite()
                                && p.1.is_finite()
                                && (!axes.log_x || p.0 > 0.0)
                                && (!axes.log_y || p.1 > 0.0)
                        })
                        .collect();
                    let dots = chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, colour.filled()))).map_err(e)?;
                    if self.points_only {
                        dots.label(s.name.clone()).legend(move |(x, y)| Circle::new((x + 9, y), 4, colour.filled()));
                    } else {
                        chart
                            .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
                            .map_err(e)?
                            .label(s.name.clone())
                            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2)));
                    }
                }
                chart
                    .configure_series_labels()
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .position(legend_at.clone())
                    .draw()
                    .map_err(e)?;
            }};
        }
        match (axes.log_x, axes.log_y) {
            (true, true) => draw!(builder.build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale()).map_err(e)?),
            (true, false) => draw!(builder.build_cartesian_2d((x0..x1).log_scale(), y0..y1).map_err(e)?),
            (false, true) => draw!(builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale()).map_err(e)?),
            (false, false) => draw!(builder.build_cartesian_2d(x0..x1, y0..y1).map_err(e)?),
        }
        Ok(())
    }
}

/// A line chart of `series` at `path` (.svg, and .png beside it).
pub fn line_chart(path: &Path, axes: &Axes<'_>, series: &[Series]) -> Result<()> {
    render(&LineChart { axes, series, points_only: false, marks: &[] }, path)
}

/// A scatter of `series` (points, one colour a series) with each of `marks` drawn as a named
/// vertical line at its x, at `path` (.svg, and .png beside it).
pub fn scatter(path: &Path, axes: &Axes<'_>, series: &[Series], marks: &[(f64, String)]) -> Result<()> {
    render(&LineChart { axes, series, points_only: true, marks }, path)
}

struct Heatmap<'a> {
    title: &'a str,
    rows: &'a [String],
    cols: &'a [String],
    values: &'a [Vec<f64>],
    scale: f64,
}

impl Figure for Heatmap<'_> {
    fn size(&self) -> (u32, u32) {
        (220 + 110 * self.cols.len() as u32, 120 + 34 * self.rows.len() as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE).map_err(e)?;
        let root = root.titled(self.title, ("sans-serif", 20)).map_err(e)?;
        let (label_w, top) = (200i32, 40i32);
        for (j, c) in self.cols.iter().enumerate() {
            root.draw(&Text::new(c.clone(), (label_w + 110 * j as i32 + 20, top - 24), ("sans-serif", 14)))
                .map_err(e)?;
        }
        for (i, r) in self.rows.iter().enumerate() {
            let y = top + 34 * i as i32;
            root.draw(&Text::new(r.clone(), (6, y + 10), ("sans-serif", 13))).map_err(e)?;
            for (j, v) in self.values[i].iter().enumerate() {
                let x = label_w + 110 * j as i32;
                let colour = if v.is_nan() {
                    RGBColor(235, 235, 235)
                } else {
                    let s = (v / self.scale).clamp(-1.0, 1.0);
                    let fade = |c: u8| (255.0 - (255.0 - c as f64) * s.abs()) as u8;
                    if s < 0.0 {
                        RGBColor(fade(202), fade(0), fade(32))
                    } else {
                        RGBColor(fade(5), fade(113), fade(176))
                    }
                };
                root.draw(&Rectangle::new([(x, y), (x + 106, y + 30)], colour.filled())).map_err(e)?;
                let text = if v.is_nan() { "-".to_string() } else { format!("{v:+.1}") };
                root.draw(&Text::new(text, (x + 34, y + 9), ("sans-serif", 13))).map_err(e)?;
            }
        }
        Ok(())
    }
}

/// A heatmap of `values[row][col]` (NaN: empty cell), diverging around 0 over +-`scale`, with
/// the value written in each cell.
pub fn heatmap(
    path: &Path,
    title: &str,
    rows: &[String],
    cols: &[String],
    values: &[Vec<f64>],
    scale: f64,
) -> Result<()> {
    render(&Heatmap { title, rows, cols, values, scale }, path)
}

struct Bars<'a> {
    axes: &'a Axes<'a>,
    groups: &'a [String],
    series: &'a [Series],
}

impl Figure for Bars<'_> {
    fn size(&self) -> (u32, u32) {
        (900, 520)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE).map_err(e)?;
        let values = self.series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).filter(|v| v.is_finite());
        let (lo, hi) = values.fold((0.0f64, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
        let pad = ((hi - lo) * 0.1).max(1.0);
        let mut chart = ChartBuilder::on(root)
            .caption(self.axes.title, ("sans-serif", 20))
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..self.groups.len() as f64, (lo - pad)..(hi + pad))
            .map_err(e)?;
        let names = self.groups.to_vec();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(self.groups.len() * 2 + 1)
            .x_label_formatter(&|x| {
                let k = x.floor() as usize;
                if (x - k as f64 - 0.5).abs() < 0.26 {
                    names.get(k).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc(self.axes.y)
            .draw()
            .map_err(e)?;
        let width = 0.8 / self.series.len().max(1) as f64;
        for (k, s) in self.series.iter().enumerate() {
            let colour = COLOURS[k % COLOURS.len()];
            chart
                .draw_series(s.points.iter().filter(|p| p.1.is_finite()).map(|&(g, v)| {
                    let x0 = g + 0.1 + width * k as f64;
                    Rectangle::new([(x0, 0.0), (x0 + width * 0.95, v)], colour.filled())
                }))
                .map_err(e)?
                .label(s.name.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled()));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::LowerLeft)
            .draw()
            .map_err(e)?;
        Ok(())
    }
}

/// Grouped bars: for each group (x), one bar per series, from 0.
pub fn bars(path: &Path, axes: &Axes<'_>, groups: &[String], series: &[Series]) -> Result<()> {
    render(&Bars { axes, groups, series }, path)
}

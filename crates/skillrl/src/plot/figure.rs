//! The two kinds of figure, [`Scatter`] and [`LineChart`], and the [`Layout`] they share: where
//! the plot area is, how data coordinates map to pixels, and where the legend goes.

use std::path::Path;

use super::raster::{Canvas, HAlign, VAlign, text_width};
use super::{Color, Tick, axis_ticks};
use crate::error::{Error, Result};
use crate::fsio;

/// Default figure size in pixels (width, height).
const DEFAULT_SIZE: (u32, u32) = (900, 700);
/// Below this the margins leave no room to plot; above it the canvas would take gigabytes.
const MIN_SIZE: (u32, u32) = (240, 180);
const MAX_SIDE: u32 = 16_384;

// Text sizes in pixels (ascent to descent), for a figure about 900 pixels wide.
const TITLE_SIZE: f32 = 22.0;
const LABEL_SIZE: f32 = 18.0;
const TICK_SIZE: f32 = 15.0;
const LEGEND_SIZE: f32 = 16.0;
/// Space between the canvas edge and anything drawn.
const MARGIN: f64 = 14.0;
const TICK_LENGTH: f64 = 5.0;
/// Share of the data's span left empty beyond each end of an automatic range, so that extreme
/// points do not sit on the frame.
const RANGE_PAD: f64 = 0.05;

const TEXT: Color = Color::rgb(0x22, 0x22, 0x22);
const FRAME: Color = Color::rgb(0x44, 0x44, 0x44);
const GRID: Color = Color::rgb(0xE6, 0xE6, 0xE6);
const LEGEND_BORDER: Color = Color::rgb(0xBB, 0xBB, 0xBB);

/// A rectangle in pixel coordinates: `x` grows to the right and `y` downwards from the image's
/// top-left corner, and pixel `(i, j)` covers `[i, i + 1) × [j, j + 1)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// Left edge.
    pub left: f64,
    /// Top edge.
    pub top: f64,
    /// Right edge.
    pub right: f64,
    /// Bottom edge.
    pub bottom: f64,
}

impl Rect {
    /// Width in pixels.
    pub fn width(&self) -> f64 {
        self.right - self.left
    }

    /// Height in pixels.
    pub fn height(&self) -> f64 {
        self.bottom - self.top
    }

    /// Whether `(x, y)` lies inside (left and top edges included, right and bottom excluded).
    pub fn contains(&self, x: f64, y: f64) -> bool {
        (self.left..self.right).contains(&x) && (self.top..self.bottom).contains(&y)
    }
}

/// One axis of a laid-out figure.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    /// Data value at the left (x) or bottom (y) edge of the plot area.
    pub min: f64,
    /// Data value at the right (x) or top (y) edge of the plot area.
    pub max: f64,
    /// Whether the axis is logarithmic.
    pub log: bool,
    /// The labelled ticks, in increasing order.
    pub ticks: Vec<Tick>,
}

impl Axis {
    /// Where `v` falls between `min` (0) and `max` (1), on a log scale for a log axis.
    pub fn fraction(&self, v: f64) -> f64 {
        if self.log {
            (v.log10() - self.min.log10()) / (self.max.log10() - self.min.log10())
        } else {
            (v - self.min) / (self.max - self.min)
        }
    }
}

/// Where everything of a figure goes, before any pixel is drawn: [`Scatter::layout`] and
/// [`LineChart::layout`] return what their `render` uses, so callers (and tests) can find a data
/// point's pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// The plot area, inside the frame; its edges are whole pixels.
    pub plot: Rect,
    /// The horizontal axis.
    pub x: Axis,
    /// The vertical axis.
    pub y: Axis,
    /// The legend box, inside the plot area; `None` when no series has a name.
    pub legend: Option<Rect>,
}

impl Layout {
    /// The pixel position of data point `(x, y)` (continuous: the pixel is its floor).
    pub fn to_pixel(&self, x: f64, y: f64) -> (f64, f64) {
        (
            self.plot.left + self.x.fraction(x) * self.plot.width(),
            self.plot.bottom - self.y.fraction(y) * self.plot.height(),
        )
    }
}

/// A named set of points drawn as translucent discs.
#[derive(Debug, Clone, PartialEq)]
pub struct ScatterSeries {
    /// Legend text; a series with an empty name has no legend entry.
    pub name: String,
    /// Points in data coordinates; non-finite ones are skipped.
    pub points: Vec<(f64, f64)>,
    /// Disc colour.
    pub color: Color,
    /// Disc radius in pixels.
    pub radius: f64,
    /// Opacity of one disc, in `[0, 1]`. Overlapping discs compound, so a dense cloud shows its
    /// density instead of a solid blot.
    pub alpha: f32,
}

impl ScatterSeries {
    /// A series with a radius of 3 pixels and an opacity of 0.35, which suits clouds of a few
    /// hundred to a few thousand points.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>, color: Color) -> ScatterSeries {
        ScatterSeries {
            name: name.into(),
            points,
            color,
            radius: 3.0,
            alpha: 0.35,
        }
    }

    /// A series of the first two columns of a row-major matrix with `cols` columns, such as the
    /// output of [`Pca::project`](super::Pca::project).
    ///
    /// # Panics
    /// If `cols < 2` or `rows.len()` is not a multiple of `cols`.
    pub fn from_rows(name: impl Into<String>, rows: &[f32], cols: usize, color: Color) -> ScatterSeries {
        assert!(cols >= 2, "ScatterSeries::from_rows: a point needs 2 columns, got {cols}");
        assert_eq!(
            rows.len() % cols,
            0,
            "ScatterSeries::from_rows: {} values are not rows of {cols}",
            rows.len()
        );
        let points = rows.chunks_exact(cols).map(|r| (f64::from(r[0]), f64::from(r[1]))).collect();
        ScatterSeries::new(name, points, color)
    }
}

/// A scatter plot.
#[derive(Debug, Clone, PartialEq)]
pub struct Scatter {
    /// Title above the plot; empty for none.
    pub title: String,
    /// Label of the horizontal axis; empty for none.
    pub x_label: String,
    /// Label of the vertical axis; empty for none.
    pub y_label: String,
    /// The series, drawn in order (later ones on top).
    pub series: Vec<ScatterSeries>,
    /// Fixed horizontal range `(min, max)`; `None` fits the data. Points outside are clipped.
    pub x_range: Option<(f64, f64)>,
    /// Fixed vertical range `(min, max)`; `None` fits the data. Points outside are clipped.
    pub y_range: Option<(f64, f64)>,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
}

impl Scatter {
    /// An empty 900 × 700 scatter plot with automatic ranges.
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> Scatter {
        Scatter {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            x_range: None,
            y_range: None,
            width: DEFAULT_SIZE.0,
            height: DEFAULT_SIZE.1,
        }
    }

    /// Where everything goes; fails on the same bad specs as [`Scatter::render`].
    pub fn layout(&self) -> Result<Layout> {
        for s in &self.series {
            if !(0.0..=1.0).contains(&s.alpha) {
                return Err(Error::config(
                    format!("scatter series `{}`: alpha {} is outside [0, 1]", s.name, s.alpha),
                    "give an opacity between 0 (invisible) and 1 (opaque)",
                ));
            }
            if !(s.radius.is_finite() && s.radius > 0.0) {
                return Err(Error::config(
                    format!("scatter series `{}`: marker radius {} is not a positive size", s.name, s.radius),
                    "give the radius in pixels, e.g. 3",
                ));
            }
        }
        let points = || {
            self.series
                .iter()
                .flat_map(|s| s.points.iter())
                .filter(|p| p.0.is_finite() && p.1.is_finite())
        };
        let frame = self.frame();
        let x = axis_range("x", self.x_range, extent(points().map(|p| p.0)), false)?;
        let y = axis_range("y", self.y_range, extent(points().map(|p| p.1)), false)?;
        let mut layout = frame.layout(x, y, false)?;
        let marks: Vec<(f64, f64)> = points().map(|&(px, py)| layout.to_pixel(px, py)).collect();
        let names: Vec<&str> = self.series.iter().map(|s| s.name.as_str()).collect();
        layout.legend = place_legend(&layout.plot, &names, &marks);
        Ok(layout)
    }

    /// The figure as PNG bytes.
    pub fn render(&self) -> Result<Vec<u8>> {
        let layout = self.layout()?;
        let entries: Vec<(&str, Swatch)> = self
            .series
            .iter()
            .map(|s| {
                // Opaque and at least a few pixels wide: a faint small disc would not show its colour.
                let swatch = Swatch::Disc {
                    color: s.color,
                    radius: s.radius.clamp(4.5, 8.0),
                };
                (s.name.as_str(), swatch)
            })
            .collect();
        Ok(self.frame().render(&layout, &entries, |canvas| {
            for s in &self.series {
                for &(x, y) in s.points.iter().filter(|p| p.0.is_finite() && p.1.is_finite()) {
                    let (px, py) = layout.to_pixel(x, y);
                    canvas.disc(px, py, s.radius, s.color, s.alpha);
                }
            }
        }))
    }

    /// Renders the figure and writes it to `path` atomically (creating its directory).
    pub fn save(&self, path: &Path) -> Result<()> {
        fsio::write_atomic(path, &self.render()?)
    }

    fn frame(&self) -> Frame<'_> {
        Frame {
            title: &self.title,
            x_label: &self.x_label,
            y_label: &self.y_label,
            width: self.width,
            height: self.height,
        }
    }
}

/// A named curve of `(x, y)` points joined by straight lines.
#[derive(Debug, Clone, PartialEq)]
pub struct LineSeries {
    /// Legend text; a series with an empty name has no legend entry.
    pub name: String,
    /// Points in data coordinates, joined in the order given. A non-finite coordinate (a missing
    /// value) breaks the line there.
    pub points: Vec<(f64, f64)>,
    /// Line colour.
    pub color: Color,
    /// Line width in pixels.
    pub width: f64,
}

impl LineSeries {
    /// A series drawn 2 pixels wide.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>, color: Color) -> LineSeries {
        LineSeries {
            name: name.into(),
            points,
            color,
            width: 2.0,
        }
    }
}

/// A line chart, such as a learning curve.
#[derive(Debug, Clone, PartialEq)]
pub struct LineChart {
    /// Title above the plot; empty for none.
    pub title: String,
    /// Label of the horizontal axis; empty for none.
    pub x_label: String,
    /// Label of the vertical axis; empty for none.
    pub y_label: String,
    /// The series, drawn in order (later ones on top).
    pub series: Vec<LineSeries>,
    /// A logarithmic vertical axis (for losses); every finite y must then be positive.
    pub log_y: bool,
    /// Fixed horizontal range `(min, max)`; `None` fits the data. Lines are clipped to it.
    pub x_range: Option<(f64, f64)>,
    /// Fixed vertical range `(min, max)`; `None` fits the data. Lines are clipped to it.
    pub y_range: Option<(f64, f64)>,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
}

impl LineChart {
    /// An empty 900 × 700 line chart with linear axes and automatic ranges.
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> LineChart {
        LineChart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            log_y: false,
            x_range: None,
            y_range: None,
            width: DEFAULT_SIZE.0,
            height: DEFAULT_SIZE.1,
        }
    }

    /// Where everything goes; fails on the same bad specs as [`LineChart::render`].
    pub fn layout(&self) -> Result<Layout> {
        for s in &self.series {
            if !(s.width.is_finite() && s.width > 0.0) {
                return Err(Error::config(
                    format!("line series `{}`: width {} is not a positive size", s.name, s.width),
                    "give the line width in pixels, e.g. 2",
                ));
            }
            if self.log_y
                && let Some(&(x, y)) = s.points.iter().find(|p| p.0.is_finite() && p.1.is_finite() && p.1 <= 0.0)
            {
                return Err(Error::config(
                    format!("line series `{}`: y = {y} at x = {x} cannot go on a log-y axis", s.name),
                    "plot it with log_y off, or drop the points with y ≤ 0",
                ));
            }
        }
        let points = || {
            self.series
                .iter()
                .flat_map(|s| s.points.iter())
                .filter(|p| p.0.is_finite() && p.1.is_finite())
        };
        let x = axis_range("x", self.x_range, extent(points().map(|p| p.0)), false)?;
        let y = axis_range("y", self.y_range, extent(points().map(|p| p.1)), self.log_y)?;
        let mut layout = self.frame().layout(x, y, self.log_y)?;
        let mut marks = Vec::new();
        for run in self.series.iter().flat_map(|s| self.pixel_runs(s, &layout)) {
            // Sample along each segment, not just its ends: a legend must not hide a long
            // straight stretch of line either.
            for w in run.windows(2) {
                let (a, b) = (w[0], w[1]);
                let steps = ((b.0 - a.0).hypot(b.1 - a.1) / 4.0).ceil().clamp(1.0, 1e4) as usize;
                marks.extend((0..steps).map(|k| {
                    let t = k as f64 / steps as f64;
                    (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
                }));
            }
            marks.extend(run.last());
        }
        let names: Vec<&str> = self.series.iter().map(|s| s.name.as_str()).collect();
        layout.legend = place_legend(&layout.plot, &names, &marks);
        Ok(layout)
    }

    /// The figure as PNG bytes.
    pub fn render(&self) -> Result<Vec<u8>> {
        let layout = self.layout()?;
        let entries: Vec<(&str, Swatch)> = self
            .series
            .iter()
            .map(|s| {
                let swatch = Swatch::Line {
                    color: s.color,
                    width: s.width.clamp(1.0, 6.0),
                };
                (s.name.as_str(), swatch)
            })
            .collect();
        Ok(self.frame().render(&layout, &entries, |canvas| {
            for s in &self.series {
                canvas.polylines(&self.pixel_runs(s, &layout), s.width, s.color);
            }
        }))
    }

    /// Renders the figure and writes it to `path` atomically (creating its directory).
    pub fn save(&self, path: &Path) -> Result<()> {
        fsio::write_atomic(path, &self.render()?)
    }

    /// The series' points in pixels, split into runs at non-finite values.
    fn pixel_runs(&self, s: &LineSeries, layout: &Layout) -> Vec<Vec<(f64, f64)>> {
        let mut runs = vec![Vec::new()];
        for &(x, y) in &s.points {
            if x.is_finite() && y.is_finite() {
                runs.last_mut().expect("runs starts non-empty").push(layout.to_pixel(x, y));
            } else if !runs.last().expect("runs starts non-empty").is_empty() {
                runs.push(Vec::new());
            }
        }
        runs.retain(|r| !r.is_empty());
        runs
    }

    fn frame(&self) -> Frame<'_> {
        Frame {
            title: &self.title,
            x_label: &self.x_label,
            y_label: &self.y_label,
            width: self.width,
            height: self.height,
        }
    }
}

/// The smallest and largest of `values`, `None` when there are none.
fn extent(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values.fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// The data range of an axis: the fixed one if given (checked), else the data's extent padded by
/// [`RANGE_PAD`] at each end (in log space on a log axis), widened when all values are equal.
fn axis_range(which: &str, fixed: Option<(f64, f64)>, data: Option<(f64, f64)>, log: bool) -> Result<(f64, f64)> {
    if let Some((lo, hi)) = fixed {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(Error::config(
                format!("{which} range ({lo}, {hi}) is empty or not finite"),
                "give finite bounds with min < max, or None for a range that fits the data",
            ));
        }
        if log && lo <= 0.0 {
            return Err(Error::config(
                format!("{which} range ({lo}, {hi}) of a log axis reaches zero or below"),
                "give a positive lower bound",
            ));
        }
        return Ok((lo, hi));
    }
    let Some((lo, hi)) = data else {
        return Ok(if log { (1.0, 10.0) } else { (0.0, 1.0) });
    };
    if log {
        let (mut lo, mut hi) = (lo.log10(), hi.log10());
        if lo == hi {
            (lo, hi) = (lo - 0.5, hi + 0.5);
        }
        let pad = (hi - lo) * RANGE_PAD;
        return Ok((10f64.powf(lo - pad), 10f64.powf(hi + pad)));
    }
    let (mut lo, mut hi) = (lo, hi);
    if lo == hi {
        let half = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        (lo, hi) = (lo - half, hi + half);
    }
    let pad = (hi - lo) * RANGE_PAD;
    Ok((lo - pad, hi + pad))
}

fn clip_to_plot(canvas: &mut Canvas, plot: &Rect) {
    canvas.set_clip(Some((plot.left, plot.top, plot.right, plot.bottom)));
}

/// What the two kinds of figure share: size and texts around the plot area.
struct Frame<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    width: u32,
    height: u32,
}

impl Frame<'_> {
    /// The chart both figure kinds share: grid, the data (drawn by `data`, clipped to the plot
    /// area), axes with their labels and title, legend; as PNG bytes.
    fn render(&self, layout: &Layout, legend: &[(&str, Swatch)], data: impl FnOnce(&mut Canvas)) -> Vec<u8> {
        let mut canvas = Canvas::new(layout.width, layout.height, Color::WHITE);
        draw_grid(&mut canvas, layout);
        clip_to_plot(&mut canvas, &layout.plot);
        data(&mut canvas);
        canvas.set_clip(None);
        self.draw_axes(&mut canvas, layout);
        draw_legend(&mut canvas, layout.legend, legend);
        canvas.encode_png()
    }

    /// Margins sized to the texts and tick labels, then the axes over the plot area that is left:
    /// a linear x axis over `x` and a y axis over `y`, logarithmic if `log_y`.
    fn layout(&self, x: (f64, f64), y: (f64, f64), log_y: bool) -> Result<Layout> {
        let (w, h) = (self.width, self.height);
        if w < MIN_SIZE.0 || h < MIN_SIZE.1 || w > MAX_SIDE || h > MAX_SIDE {
            return Err(Error::config(
                format!("figure size {w}×{h} pixels is out of range"),
                format!(
                    "use between {}×{} and {MAX_SIDE}×{MAX_SIDE} pixels (the default is {}×{})",
                    MIN_SIZE.0, MIN_SIZE.1, DEFAULT_SIZE.0, DEFAULT_SIZE.1
                ),
            ));
        }
        let (w, h) = (f64::from(w), f64::from(h));
        let label_band = |text: &str| if text.is_empty() { 0.0 } else { f64::from(LABEL_SIZE) + 10.0 };
        let top = MARGIN + if self.title.is_empty() { 0.0 } else { f64::from(TITLE_SIZE) + 12.0 };
        let bottom = h - (MARGIN + label_band(self.x_label) + f64::from(TICK_SIZE) + 4.0 + TICK_LENGTH).round();
        // About one y tick per 70 pixels, then the left margin wide enough for their labels.
        let y_ticks = axis_ticks(y.0, y.1, log_y, ((bottom - top) / 70.0).clamp(2.0, 10.0) as usize);
        let widest = y_ticks.iter().map(|t| text_width(&t.label, TICK_SIZE)).fold(0.0, f64::max);
        let left = (MARGIN + label_band(self.y_label) + widest + 5.0 + TICK_LENGTH).round();
        // Room for half of the last x tick label, centred on the right edge.
        let right = w - 30.0;
        // About one x tick per 100 pixels, fewer when the labels are wide and would collide.
        let mut target = ((right - left) / 100.0).clamp(2.0, 12.0) as usize;
        let x_ticks = loop {
            let ticks = axis_ticks(x.0, x.1, false, target);
            let widest = ticks.iter().map(|t| text_width(&t.label, TICK_SIZE)).fold(0.0, f64::max);
            let spacing = (right - left) / ticks.len().max(1) as f64;
            if widest + 16.0 <= spacing || target <= 2 {
                break ticks;
            }
            target -= 1;
        };
        Ok(Layout {
            width: self.width,
            height: self.height,
            plot: Rect {
                left,
                top: top.round(),
                right,
                bottom,
            },
            x: Axis {
                min: x.0,
                max: x.1,
                log: false,
                ticks: x_ticks,
            },
            y: Axis {
                min: y.0,
                max: y.1,
                log: log_y,
                ticks: y_ticks,
            },
            legend: None,
        })
    }
}

/// Light grid lines at the ticks, under the data.
fn draw_grid(canvas: &mut Canvas, layout: &Layout) {
    let p = layout.plot;
    for col in tick_columns(layout) {
        canvas.fill_rect(col, p.top, col + 1.0, p.bottom, GRID, 1.0);
    }
    for row in tick_rows(layout) {
        canvas.fill_rect(p.left, row, p.right, row + 1.0, GRID, 1.0);
    }
}

impl Frame<'_> {
    /// Frame, tick marks and labels, axis labels and title, over the data.
    fn draw_axes(&self, canvas: &mut Canvas, layout: &Layout) {
        let p = layout.plot;
        // The frame lies just outside the plot area, so no data pixel is hidden under it.
        canvas.fill_rect(p.left - 1.0, p.top - 1.0, p.right + 1.0, p.top, FRAME, 1.0);
        canvas.fill_rect(p.left - 1.0, p.bottom, p.right + 1.0, p.bottom + 1.0, FRAME, 1.0);
        canvas.fill_rect(p.left - 1.0, p.top, p.left, p.bottom, FRAME, 1.0);
        canvas.fill_rect(p.right, p.top, p.right + 1.0, p.bottom, FRAME, 1.0);
        let below = p.bottom + 1.0;
        for (col, tick) in tick_columns(layout).zip(visible(&layout.x)) {
            canvas.fill_rect(col, below, col + 1.0, below + TICK_LENGTH, FRAME, 1.0);
            canvas.text(
                &tick.label,
                (col + 0.5, below + TICK_LENGTH + 3.0),
                TICK_SIZE,
                TEXT,
                (HAlign::Center, VAlign::Top),
                false,
            );
        }
        let beside = p.left - 1.0;
        for (row, tick) in tick_rows(layout).zip(visible(&layout.y)) {
            canvas.fill_rect(beside - TICK_LENGTH, row, beside, row + 1.0, FRAME, 1.0);
            let anchor = (beside - TICK_LENGTH - 4.0, row + 0.5);
            canvas.text(&tick.label, anchor, TICK_SIZE, TEXT, (HAlign::Right, VAlign::Middle), false);
        }
        let (w, h) = (f64::from(layout.width), f64::from(layout.height));
        let centre_x = (p.left + p.right) / 2.0;
        if !self.x_label.is_empty() {
            canvas.text(
                self.x_label,
                (centre_x, h - MARGIN),
                LABEL_SIZE,
                TEXT,
                (HAlign::Center, VAlign::Bottom),
                false,
            );
        }
        if !self.y_label.is_empty() {
            let centre_y = (p.top + p.bottom) / 2.0;
            canvas.text(
                self.y_label,
                (MARGIN, centre_y),
                LABEL_SIZE,
                TEXT,
                (HAlign::Center, VAlign::Top),
                true,
            );
        }
        if !self.title.is_empty() {
            // Centred on the plot area rather than the image: it then sits over what it names.
            let x = centre_x.clamp(w * 0.25, w * 0.75);
            canvas.text(self.title, (x, MARGIN), TITLE_SIZE, TEXT, (HAlign::Center, VAlign::Top), false);
        }
    }
}

/// The ticks of `axis` that fall inside its range.
fn visible(axis: &Axis) -> impl Iterator<Item = &Tick> {
    axis.ticks.iter().filter(move |t| (0.0..=1.0).contains(&axis.fraction(t.value)))
}

/// The pixel column of each visible x tick (the last column of the plot for one on its right edge).
fn tick_columns(layout: &Layout) -> impl Iterator<Item = f64> + '_ {
    let p = layout.plot;
    visible(&layout.x).map(move |t| layout.to_pixel(t.value, layout.y.min).0.floor().min(p.right - 1.0))
}

/// The pixel row of each visible y tick.
fn tick_rows(layout: &Layout) -> impl Iterator<Item = f64> + '_ {
    let p = layout.plot;
    visible(&layout.y).map(move |t| layout.to_pixel(layout.x.min, t.value).1.floor().min(p.bottom - 1.0))
}

/// How a legend entry shows its series.
#[derive(Debug, Clone, Copy)]
enum Swatch {
    Disc { color: Color, radius: f64 },
    Line { color: Color, width: f64 },
}

const LEGEND_INSET: f64 = 10.0;
const LEGEND_PADDING: f64 = 8.0;
const LEGEND_ROW: f64 = LEGEND_SIZE as f64 + 6.0;
const SWATCH_WIDTH: f64 = 26.0;

/// The legend box for the named series, in the corner of the plot area that covers the fewest
/// of the drawn `marks` (pixel positions of points or of samples along lines). Ties go to the
/// first of top right, top left, bottom right, bottom left.
fn place_legend(plot: &Rect, names: &[&str], marks: &[(f64, f64)]) -> Option<Rect> {
    let named: Vec<&&str> = names.iter().filter(|n| !n.is_empty()).collect();
    if named.is_empty() {
        return None;
    }
    let widest = named.iter().map(|n| text_width(n, LEGEND_SIZE)).fold(0.0, f64::max);
    let (w, h) = (
        (2.0 * LEGEND_PADDING + SWATCH_WIDTH + 8.0 + widest).ceil(),
        (2.0 * LEGEND_PADDING + LEGEND_ROW * named.len() as f64 - 6.0).ceil(),
    );
    let (l, r) = (plot.left + LEGEND_INSET, plot.right - LEGEND_INSET - w);
    let (t, b) = (plot.top + LEGEND_INSET, plot.bottom - LEGEND_INSET - h);
    let corners = [(r, t), (l, t), (r, b), (l, b)].map(|(x, y)| Rect {
        left: x,
        top: y,
        right: x + w,
        bottom: y + h,
    });
    let covered = |c: &Rect| marks.iter().filter(|m| c.contains(m.0, m.1)).count();
    let mut best = corners[0];
    let mut fewest = covered(&best);
    for c in &corners[1..] {
        let n = covered(c);
        if n < fewest {
            (best, fewest) = (*c, n);
        }
    }
    Some(best)
}

/// The legend: a translucent white box with a swatch and the name of each named series.
fn draw_legend(canvas: &mut Canvas, rect: Option<Rect>, entries: &[(&str, Swatch)]) {
    let Some(r) = rect else { return };
    // Translucent so the data under the box still shows a little, opaque enough to read over it.
    canvas.fill_rect(r.left, r.top, r.right, r.bottom, Color::WHITE, 0.85);
    canvas.fill_rect(r.left, r.top, r.right, r.top + 1.0, LEGEND_BORDER, 1.0);
    canvas.fill_rect(r.left, r.bottom - 1.0, r.right, r.bottom, LEGEND_BORDER, 1.0);
    canvas.fill_rect(r.left, r.top, r.left + 1.0, r.bottom, LEGEND_BORDER, 1.0);
    canvas.fill_rect(r.right - 1.0, r.top, r.right, r.bottom, LEGEND_BORDER, 1.0);
    for (i, (name, swatch)) in entries.iter().filter(|(n, _)| !n.is_empty()).enumerate() {
        let centre_y = r.top + LEGEND_PADDING + LEGEND_ROW * i as f64 + f64::from(LEGEND_SIZE) / 2.0;
        let swatch_x = r.left + LEGEND_PADDING;
        match *swatch {
            Swatch::Disc { color, radius } => canvas.disc(swatch_x + SWATCH_WIDTH / 2.0, centre_y, radius, color, 1.0),
            Swatch::Line { color, width } => {
                let run = vec![(swatch_x + 2.0, centre_y), (swatch_x + SWATCH_WIDTH - 2.0, centre_y)];
                canvas.polylines(&[run], width, color);
            }
        }
        let text_x = swatch_x + SWATCH_WIDTH + 8.0;
        canvas.text(name, (text_x, centre_y), LEGEND_SIZE, TEXT, (HAlign::Left, VAlign::Middle), false);
    }
}

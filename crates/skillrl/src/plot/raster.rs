//! The drawing surface of a figure: an RGB canvas with anti-aliased discs, thick polylines,
//! crisp axis-aligned rectangles and text from the embedded font, encoded to PNG at the end.
//!
//! Pixel `(i, j)` covers `[i, i + 1) × [j, j + 1)` with `j` growing downwards; shapes take
//! continuous coordinates in that space and shade each pixel by the share of it they cover
//! (estimated from the distance of its centre to the shape's edge), which is what makes edges
//! smooth. Colours blend in sRGB space, as in most plotting tools.

use std::sync::LazyLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};

use super::Color;

/// DejaVu Sans, subset to Latin-1, Greek and a few punctuation marks (see `font/LICENSE-DejaVu.txt`).
static FONT_DATA: &[u8] = include_bytes!("font/DejaVuSans-subset.ttf");

static FONT: LazyLock<FontRef<'static>> =
    LazyLock::new(|| FontRef::try_from_slice(FONT_DATA).expect("the embedded DejaVu Sans subset is a valid TrueType font"));

/// Where a piece of text sits relative to its anchor point, along its reading direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum HAlign {
    Left,
    Center,
    Right,
}

/// Where a piece of text sits relative to its anchor point, across its reading direction: the
/// text's box runs from the font's ascent to its descent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum VAlign {
    Top,
    Middle,
    Bottom,
}

/// A clip rectangle in whole pixels: columns `x0..x1`, rows `y0..y1`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Clip {
    x0: i64,
    y0: i64,
    x1: i64,
    y1: i64,
}

/// An RGB image being drawn, channels in 0..=1.
pub(crate) struct Canvas {
    width: usize,
    height: usize,
    pixels: Vec<[f32; 3]>,
    clip: Clip,
}

fn channels(c: Color) -> [f32; 3] {
    [c.r, c.g, c.b].map(|v| f32::from(v) / 255.0)
}

impl Canvas {
    /// A `width × height` canvas filled with `background`.
    pub(crate) fn new(width: u32, height: u32, background: Color) -> Canvas {
        let (width, height) = (width as usize, height as usize);
        Canvas {
            width,
            height,
            pixels: vec![channels(background); width * height],
            clip: Clip {
                x0: 0,
                y0: 0,
                x1: width as i64,
                y1: height as i64,
            },
        }
    }

    /// Restricts drawing to the pixels inside `[x0, x1) × [y0, y1)` (edges rounded to whole
    /// pixels), or lifts the restriction with `None`.
    pub(crate) fn set_clip(&mut self, rect: Option<(f64, f64, f64, f64)>) {
        let full = Clip {
            x0: 0,
            y0: 0,
            x1: self.width as i64,
            y1: self.height as i64,
        };
        self.clip = match rect {
            None => full,
            Some((x0, y0, x1, y1)) => Clip {
                x0: (x0.round() as i64).max(0),
                y0: (y0.round() as i64).max(0),
                x1: (x1.round() as i64).min(full.x1),
                y1: (y1.round() as i64).min(full.y1),
            },
        };
    }

    /// Mixes `color` into pixel `(x, y)` with weight `alpha`; outside the clip it does nothing.
    fn blend(&mut self, x: i64, y: i64, color: [f32; 3], alpha: f32) {
        let c = self.clip;
        if x < c.x0 || x >= c.x1 || y < c.y0 || y >= c.y1 || alpha <= 0.0 {
            return;
        }
        let a = alpha.min(1.0);
        let p = &mut self.pixels[y as usize * self.width + x as usize];
        for (p, c) in p.iter_mut().zip(color) {
            *p += (c - *p) * a;
        }
    }

    /// Fills the pixels whose centres lie in `[x0, x1) × [y0, y1)`: axis-aligned lines and boxes
    /// stay one crisp pixel wide instead of smearing over two.
    pub(crate) fn fill_rect(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, color: Color, alpha: f32) {
        let color = channels(color);
        let (c0, c1) = ((x0 - 0.5).ceil() as i64, (x1 - 0.5).ceil() as i64);
        let (r0, r1) = ((y0 - 0.5).ceil() as i64, (y1 - 0.5).ceil() as i64);
        for y in r0.max(self.clip.y0)..r1.min(self.clip.y1) {
            for x in c0.max(self.clip.x0)..c1.min(self.clip.x1) {
                self.blend(x, y, color, alpha);
            }
        }
    }

    /// A filled disc of radius `r` around `(cx, cy)` at opacity `alpha`. Discs drawn on top of
    /// one another compound their opacity, so a dense cloud reads darker than a sparse one.
    pub(crate) fn disc(&mut self, cx: f64, cy: f64, r: f64, color: Color, alpha: f32) {
        let color = channels(color);
        let (x0, x1) = ((cx - r - 1.0).floor() as i64, (cx + r + 1.0).ceil() as i64);
        let (y0, y1) = ((cy - r - 1.0).floor() as i64, (cy + r + 1.0).ceil() as i64);
        for y in y0.max(self.clip.y0)..y1.min(self.clip.y1) {
            for x in x0.max(self.clip.x0)..x1.min(self.clip.x1) {
                let d = ((x as f64 + 0.5 - cx).powi(2) + (y as f64 + 0.5 - cy).powi(2)).sqrt();
                let coverage = (r + 0.5 - d).clamp(0.0, 1.0) as f32;
                self.blend(x, y, color, coverage * alpha);
            }
        }
    }

    /// Strokes connected runs of points (each inner `Vec` is one run) as lines of `width`
    /// pixels with round joins and caps. Coverage is gathered as the maximum over all segments
    /// before blending once, so joints where segments overlap are not drawn twice (which would
    /// show as dark knots along a translucent or anti-aliased line).
    pub(crate) fn polylines(&mut self, runs: &[Vec<(f64, f64)>], width: f64, color: Color) {
        let half = width / 2.0;
        let reach = half + 1.0;
        // The mask covers the lines' bounding box within the clip, not the whole canvas: a legend
        // swatch is a few hundred pixels.
        let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for &(x, y) in runs.iter().flatten() {
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
        }
        let c = Clip {
            x0: ((x0 - reach).floor() as i64).max(self.clip.x0),
            y0: ((y0 - reach).floor() as i64).max(self.clip.y0),
            x1: ((x1 + reach).ceil() as i64).min(self.clip.x1),
            y1: ((y1 + reach).ceil() as i64).min(self.clip.y1),
        };
        if c.x0 >= c.x1 || c.y0 >= c.y1 {
            return;
        }
        let (cw, ch) = ((c.x1 - c.x0) as usize, (c.y1 - c.y0) as usize);
        let mut mask = vec![0.0f32; cw * ch];
        for run in runs {
            let segments: Vec<((f64, f64), (f64, f64))> = match run.len() {
                0 => continue,
                // A lone point is a zero-length segment: a dot the width of the line.
                1 => vec![(run[0], run[0])],
                _ => run.windows(2).map(|w| (w[0], w[1])).collect(),
            };
            for (a, b) in segments {
                let (dx, dy) = (b.0 - a.0, b.1 - a.1);
                let len2 = dx * dx + dy * dy;
                let (bx0, bx1) = (a.0.min(b.0) - reach, a.0.max(b.0) + reach);
                let (by0, by1) = (a.1.min(b.1) - reach, a.1.max(b.1) + reach);
                let rows = (by0.floor() as i64).max(c.y0)..(by1.ceil() as i64).min(c.y1);
                for y in rows {
                    let yc = y as f64 + 0.5;
                    // Only the pixels near the segment's line: for a long diagonal segment the
                    // bounding box is mostly empty, and scanning it would cost its area. A pixel
                    // centre within `reach` of the line satisfies |dy (x − ax) − dx (y − ay)| ≤
                    // reach · len, an interval of x on each row that is not horizontal.
                    let (mut lo, mut hi) = (bx0, bx1);
                    if dy != 0.0 {
                        let centre = a.0 + dx * (yc - a.1) / dy;
                        let spread = reach * len2.sqrt() / dy.abs();
                        lo = lo.max(centre - spread);
                        hi = hi.min(centre + spread);
                    }
                    let cols = (lo.floor() as i64).max(c.x0)..(hi.ceil() as i64).min(c.x1);
                    for x in cols {
                        let xc = x as f64 + 0.5;
                        let t = if len2 > 0.0 {
                            (((xc - a.0) * dx + (yc - a.1) * dy) / len2).clamp(0.0, 1.0)
                        } else {
                            0.0
                        };
                        let d = ((xc - a.0 - t * dx).powi(2) + (yc - a.1 - t * dy).powi(2)).sqrt();
                        let coverage = (half + 0.5 - d).clamp(0.0, 1.0) as f32;
                        let m = &mut mask[(y - c.y0) as usize * cw + (x - c.x0) as usize];
                        *m = m.max(coverage);
                    }
                }
            }
        }
        let color = channels(color);
        for (i, &m) in mask.iter().enumerate() {
            if m > 0.0 {
                let (x, y) = ((i % cw) as i64 + c.x0, (i / cw) as i64 + c.y0);
                self.blend(x, y, color, m);
            }
        }
    }

    /// Draws `text` at `size` pixels (ascent to descent) anchored at `at`. With `rotated`
    /// it reads upwards (turned 90° anticlockwise), the alignments then applying along and
    /// across its own reading direction, as for a y-axis label.
    pub(crate) fn text(&mut self, text: &str, at: (f64, f64), size: f32, color: Color, align: (HAlign, VAlign), rotated: bool) {
        let (x, y) = at;
        let mask = TextMask::render(text, size);
        let ax = match align.0 {
            HAlign::Left => 0.0,
            HAlign::Center => mask.advance / 2.0,
            HAlign::Right => mask.advance,
        } + f64::from(TextMask::PAD);
        let ay = match align.1 {
            VAlign::Top => 0.0,
            VAlign::Middle => f64::from(size) / 2.0,
            VAlign::Bottom => f64::from(size),
        } + f64::from(TextMask::PAD);
        // Whole-pixel offsets: glyphs were rasterised on the pixel grid, and shifting them by a
        // fraction would blur them.
        let color = channels(color);
        if rotated {
            // Own axes → canvas: along the text (i) is up, across it (j) is right, so the centre
            // of own pixel (i, j) lands at (x − ay + j + ½, y + ax − i − ½).
            let (bx, by) = ((x - ay).round() as i64, (y + ax).round() as i64);
            for (j, row) in mask.coverage.chunks_exact(mask.width).enumerate() {
                for (i, &c) in row.iter().enumerate() {
                    self.blend(bx + j as i64, by - i as i64 - 1, color, c);
                }
            }
        } else {
            let (bx, by) = ((x - ax).round() as i64, (y - ay).round() as i64);
            for (j, row) in mask.coverage.chunks_exact(mask.width).enumerate() {
                for (i, &c) in row.iter().enumerate() {
                    self.blend(bx + i as i64, by + j as i64, color, c);
                }
            }
        }
    }

    /// The image as PNG bytes (8-bit RGB).
    pub(crate) fn encode_png(&self) -> Vec<u8> {
        let mut data = Vec::with_capacity(self.pixels.len() * 3);
        for p in &self.pixels {
            data.extend(p.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8));
        }
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        // Writing into memory cannot fail, and the data has exactly the declared size: an error
        // here is a bug in this function, not a condition a caller could handle.
        let mut writer = encoder.write_header().expect("PNG header for an in-memory RGB8 image");
        writer.write_image_data(&data).expect("PNG data of the declared size");
        writer.finish().expect("PNG trailer");
        out
    }
}

/// Width in pixels of `text` at `size`, as [`Canvas::text`] lays it out.
pub(crate) fn text_width(text: &str, size: f32) -> f64 {
    layout_glyphs(text, size).1
}

/// The glyphs of `text` at `size` placed along a baseline at the font's ascent (so the text's
/// box starts at y = 0), and the total advance.
fn layout_glyphs(text: &str, size: f32) -> (Vec<ab_glyph::Glyph>, f64) {
    let font = FONT.as_scaled(PxScale::from(size));
    let mut caret = 0.0f32;
    let mut previous = None;
    let mut glyphs = Vec::with_capacity(text.len());
    for ch in text.chars() {
        let id = font.glyph_id(ch);
        if let Some(prev) = previous {
            caret += font.kern(prev, id);
        }
        glyphs.push(id.with_scale_and_position(size, point(caret, font.ascent())));
        caret += font.h_advance(id);
        previous = Some(id);
    }
    (glyphs, f64::from(caret))
}

/// Text rasterised to a coverage mask, `PAD` pixels of margin around its box so that
/// anti-aliased edges that overhang the advance are kept.
struct TextMask {
    width: usize,
    coverage: Vec<f32>,
    advance: f64,
}

impl TextMask {
    const PAD: u16 = 2;

    fn render(text: &str, size: f32) -> TextMask {
        let pad = usize::from(Self::PAD);
        let (glyphs, advance) = layout_glyphs(text, size);
        let width = advance.ceil() as usize + 2 * pad;
        let height = size.ceil() as usize + 2 * pad;
        let mut coverage = vec![0.0f32; width * height];
        for glyph in glyphs {
            let Some(outlined) = FONT.outline_glyph(glyph) else {
                continue; // a space has no outline
            };
            let bounds = outlined.px_bounds();
            outlined.draw(|gx, gy, c| {
                let x = bounds.min.x as i64 + i64::from(gx) + pad as i64;
                let y = bounds.min.y as i64 + i64::from(gy) + pad as i64;
                if (0..width as i64).contains(&x) && (0..height as i64).contains(&y) {
                    let m = &mut coverage[y as usize * width + x as usize];
                    *m = (*m + c).min(1.0);
                }
            });
        }
        TextMask { width, coverage, advance }
    }
}

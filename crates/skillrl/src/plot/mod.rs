//! Figures as PNG files: scatter plots (the thesis' Figure 4.3, latents on their principal axes)
//! and line charts (learning curves from `metrics.jsonl`), plus the [`Pca`] that Figure 4.3 needs.
//!
//! A figure is plain data — [`Scatter`] or [`LineChart`] with its series — rendered to PNG bytes
//! by `render()` or written with `save(path)` (atomically, like every skillrl artifact).
//!
//! Everything is drawn here, in pure Rust, so figures come out the same on every machine with no
//! system library or font installed: shapes by a small anti-aliasing rasterizer, text from an
//! embedded subset of DejaVu Sans (`font/DejaVuSans-subset.ttf`, licence beside it) outlined by
//! `ab_glyph`, and the image encoded by `png`. The font covers ASCII, Latin-1, Greek, dashes,
//! the ellipsis and the minus sign; any other character shows as an empty box.

mod figure;
mod pca;
mod raster;

pub use figure::{Axis, Layout, LineChart, LineSeries, Rect, Scatter, ScatterSeries};
pub use pca::Pca;

/// An opaque sRGB colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Color {
    /// Red, 0–255.
    pub r: u8,
    /// Green, 0–255.
    pub g: u8,
    /// Blue, 0–255.
    pub b: u8,
}

impl Color {
    /// The colour with these channels.
    pub const fn rgb(r: u8, g: u8, b: u8) -> Color {
        Color { r, g, b }
    }

    /// Black.
    pub const BLACK: Color = Color::rgb(0, 0, 0);
    /// White, the background of every figure.
    pub const WHITE: Color = Color::rgb(255, 255, 255);

    /// Colour `i` of [`PALETTE`], cycling, for series that need distinct colours.
    pub fn series(i: usize) -> Color {
        PALETTE[i % PALETTE.len()]
    }
}

/// Okabe and Ito's qualitative palette (less its yellow, too faint on white), chosen because its
/// colours stay distinct under the common forms of colour blindness: blue, vermillion, bluish
/// green, orange, sky blue, reddish purple, black.
pub const PALETTE: [Color; 7] = [
    Color::rgb(0x00, 0x72, 0xB2),
    Color::rgb(0xD5, 0x5E, 0x00),
    Color::rgb(0x00, 0x9E, 0x73),
    Color::rgb(0xE6, 0x9F, 0x00),
    Color::rgb(0x56, 0xB4, 0xE9),
    Color::rgb(0xCC, 0x79, 0xA7),
    Color::rgb(0x00, 0x00, 0x00),
];

/// Tick values for a linear axis over `[min, max]`: multiples of a "nice" step (1, 2, 2.5 or 5
/// times a power of ten) chosen so that about `target` ticks fall in the range: never more than
/// `target + 1`, and at least two where that bound allows. Each value is the double nearest its
/// decimal, so `0.3` is `0.3`, not `0.30000000000000004`.
///
/// Empty when the range is empty, not finite, or too narrow for its magnitude to be told apart
/// in decimal (below about 1e-12 relative).
pub fn nice_ticks(min: f64, max: f64, target: usize) -> Vec<f64> {
    linear_ticks(min, max, target).iter().map(|t| t.value()).collect()
}

/// A decimal number `digits × 10^exp`: ticks are kept in this form so that their labels are
/// exact and their values are the nearest doubles to what the labels say.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Decimal {
    digits: i64,
    exp: i32,
}

impl Decimal {
    fn value(self) -> f64 {
        // Integer times or divided by an exact power of ten (exact up to 1e22): one rounding.
        if self.exp >= 0 {
            self.digits as f64 * 10f64.powi(self.exp)
        } else {
            self.digits as f64 / 10f64.powi(-self.exp)
        }
    }
}

fn linear_ticks(min: f64, max: f64, target: usize) -> Vec<Decimal> {
    if !(min.is_finite() && max.is_finite() && min < max) {
        return Vec::new();
    }
    let raw = (max - min) / target.max(1) as f64;
    // The step is `tenths / 10 × 10^exp`, tenths in {10, 20, 25, 50}, so 2.5 stays an integer.
    let mut exp = raw.log10().floor() as i32;
    let norm = raw / 10f64.powi(exp);
    let mut tenths = match [10i64, 20, 25, 50].into_iter().find(|&m| m as f64 / 10.0 >= norm - 1e-9) {
        Some(m) => m,
        None => {
            exp += 1;
            10
        }
    };
    let mut ticks = ticks_with_step(min, max, tenths, exp);
    // A range that straddles a single multiple of the step gets the next smaller nice step, as
    // long as that keeps within `target + 1` ticks: one tick alone shows no scale.
    while ticks.as_ref().is_some_and(|t| t.len() < 2) {
        (tenths, exp) = match tenths {
            50 => (25, exp),
            25 => (20, exp),
            20 => (10, exp),
            _ => (50, exp - 1),
        };
        match ticks_with_step(min, max, tenths, exp) {
            Some(finer) if finer.len() <= target + 1 => ticks = Some(finer),
            _ => break,
        }
    }
    ticks.unwrap_or_default()
}

/// The multiples of `tenths / 10 × 10^exp` in `[min, max]`; `None` when the range is too
/// narrow for its magnitude (the multiples' indices would not be exact integers).
fn ticks_with_step(min: f64, max: f64, tenths: i64, exp: i32) -> Option<Vec<Decimal>> {
    let (mut mantissa, mut exp) = (tenths, exp - 1);
    // Normalised (no trailing zeros) so that labels get the fewest decimals.
    while mantissa % 10 == 0 {
        mantissa /= 10;
        exp += 1;
    }
    let step = Decimal { digits: mantissa, exp }.value();
    if max.abs().max(min.abs()) / step > 1e12 {
        return None;
    }
    let first = (min / step - 1e-9).ceil() as i64;
    let last = (max / step + 1e-9).floor() as i64;
    Some((first..=last).map(|k| Decimal { digits: k * mantissa, exp }).collect())
}

/// A tick of an axis: where it is and what it says.
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    /// Data coordinate.
    pub value: f64,
    /// The text drawn beside it.
    pub label: String,
}

/// The labelled ticks of an axis over `[min, max]`, about `target` of them on a linear axis.
fn axis_ticks(min: f64, max: f64, log: bool, target: usize) -> Vec<Tick> {
    let labelled = |ticks: Vec<Decimal>, labels: Vec<String>| {
        ticks
            .iter()
            .zip(labels)
            .map(|(t, label)| Tick { value: t.value(), label })
            .collect()
    };
    match log.then(|| log_ticks(min, max, target)).flatten() {
        // Each its own label: 0.01 and 1e6 on one axis read better than a shared format.
        Some(ticks) => {
            let labels = ticks.iter().map(|t| tick_labels(std::slice::from_ref(t)).remove(0)).collect();
            labelled(ticks, labels)
        }
        None => {
            let ticks = linear_ticks(min, max, target);
            let labels = tick_labels(&ticks);
            labelled(ticks, labels)
        }
    }
}

/// Ticks for a logarithmic axis over `[min, max]` (both positive): 1, 2 and 5 times each power
/// of ten when at most `target + 1` of those fit, else powers of ten (every few decades when
/// there are many); `None` when there would be fewer than three, and linear ticks read better.
fn log_ticks(min: f64, max: f64, target: usize) -> Option<Vec<Decimal>> {
    if !(min > 0.0 && max.is_finite() && min < max) {
        return None;
    }
    let lo = (min.log10() - 1e-9).floor() as i32;
    let hi = (max.log10() + 1e-9).floor() as i32;
    let within = |d: &Decimal| (min * (1.0 - 1e-9)..=max * (1.0 + 1e-9)).contains(&d.value());
    let one_two_five: Vec<Decimal> = (lo..=hi)
        .flat_map(|exp| [1, 2, 5].map(|digits| Decimal { digits, exp }))
        .filter(within)
        .collect();
    if one_two_five.len() <= target + 1 {
        return (one_two_five.len() >= 3).then_some(one_two_five);
    }
    let decades: Vec<i32> = (lo..=hi).filter(|&exp| within(&Decimal { digits: 1, exp })).collect();
    let every = decades.len().div_ceil(target.max(1)).max(1);
    Some(decades.iter().step_by(every).map(|&exp| Decimal { digits: 1, exp }).collect())
}

/// The label of each tick. Plain decimals with the axis' common number of decimal places, or
/// `2.5e6` notation when the values are large (≥ 1e6) or the decimals many (step < 1e-4), with a
/// true minus sign (U+2212) for negatives.
fn tick_labels(ticks: &[Decimal]) -> Vec<String> {
    let largest = ticks.iter().map(|t| t.value().abs()).fold(0.0, f64::max);
    let min_exp = ticks.iter().map(|t| t.exp).min().unwrap_or(0);
    let scientific = largest >= 1e6 || min_exp < -4;
    ticks
        .iter()
        .map(|&t| {
            let body = if t.digits == 0 {
                if scientific || min_exp >= 0 {
                    "0".to_string()
                } else {
                    format!("0.{}", "0".repeat(min_exp.unsigned_abs() as usize))
                }
            } else if scientific {
                scientific_label(t)
            } else {
                fixed_label(t, (-min_exp).max(0) as usize)
            };
            if t.digits < 0 { format!("\u{2212}{body}") } else { body }
        })
        .collect()
}

/// `|t|` with `decimals` places (the tick's own exponent is ≥ −decimals).
fn fixed_label(t: Decimal, decimals: usize) -> String {
    let mut digits = t.digits.unsigned_abs().to_string();
    if t.exp >= 0 {
        digits.push_str(&"0".repeat(t.exp as usize));
    } else {
        let shift = decimals - t.exp.unsigned_abs() as usize;
        digits.push_str(&"0".repeat(shift));
    }
    if decimals == 0 {
        return digits;
    }
    if digits.len() <= decimals {
        digits = format!("{}{digits}", "0".repeat(decimals + 1 - digits.len()));
    }
    let (whole, frac) = digits.split_at(digits.len() - decimals);
    format!("{whole}.{frac}")
}

/// `|t|` as `m.mmme±x` with trailing zeros of the mantissa dropped.
fn scientific_label(t: Decimal) -> String {
    let digits = t.digits.unsigned_abs().to_string();
    let exp = t.exp + digits.len() as i32 - 1;
    let rest = digits[1..].trim_end_matches('0');
    let mantissa = if rest.is_empty() {
        digits[..1].to_string()
    } else {
        format!("{}.{rest}", &digits[..1])
    };
    if exp < 0 {
        format!("{mantissa}e\u{2212}{}", -exp)
    } else {
        format!("{mantissa}e{exp}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn labels(ticks: &[Decimal]) -> Vec<String> {
        tick_labels(ticks)
    }

    fn axis_labels(min: f64, max: f64, log: bool) -> Vec<String> {
        axis_ticks(min, max, log, 5).into_iter().map(|t| t.label).collect()
    }

    #[test]
    fn linear_labels_share_their_decimals() {
        assert_eq!(labels(&linear_ticks(0.0, 1.0, 2)), ["0.0", "0.5", "1.0"]);
        assert_eq!(labels(&linear_ticks(0.0, 10.0, 5)), ["0", "2", "4", "6", "8", "10"]);
        assert_eq!(
            labels(&linear_ticks(-0.5, 0.5, 4)),
            ["\u{2212}0.50", "\u{2212}0.25", "0.00", "0.25", "0.50"]
        );
        assert_eq!(labels(&linear_ticks(0.0, 0.035, 4)), ["0.00", "0.01", "0.02", "0.03"]);
    }

    #[test]
    fn large_and_tiny_values_use_exponents() {
        assert_eq!(labels(&linear_ticks(0.0, 1e6, 5)), ["0", "2e5", "4e5", "6e5", "8e5", "1e6"]);
        assert_eq!(labels(&linear_ticks(0.0, 8e5, 4)), ["0", "200000", "400000", "600000", "800000"]);
        assert_eq!(labels(&linear_ticks(0.0, 2.5e6, 3)), ["0", "1e6", "2e6"]);
        assert_eq!(
            labels(&linear_ticks(0.0, 3e-5, 3)),
            ["0", "1e\u{2212}5", "2e\u{2212}5", "3e\u{2212}5"]
        );
        assert_eq!(labels(&linear_ticks(1e6, 1.5e6, 2)), ["1e6", "1.25e6", "1.5e6"]);
        assert_eq!(labels(&linear_ticks(0.0, 1e5, 2)), ["0", "50000", "100000"]);
    }

    #[test]
    fn log_ticks_by_decade_or_one_two_five() {
        assert_eq!(axis_labels(0.085, 6.0, true), ["0.1", "0.2", "0.5", "1", "2", "5"]);
        assert_eq!(axis_labels(1.5, 60.0, true), ["2", "5", "10", "20", "50"]);
        assert_eq!(axis_labels(0.01, 100.0, true), ["0.01", "0.1", "1", "10", "100"]);
        // Sixteen decades: every second one for 8 ticks, every fourth for 5.
        let wide: Vec<String> = axis_ticks(1e-6, 1e9, true, 8).into_iter().map(|t| t.label).collect();
        assert_eq!(wide, ["1e\u{2212}6", "0.0001", "0.01", "1", "100", "10000", "1e6", "1e8"]);
        assert_eq!(axis_labels(1e-6, 1e9, true), ["1e\u{2212}6", "0.01", "100", "1e6"]);
        // Too narrow for 1-2-5: linear ticks, with shared decimals.
        assert_eq!(axis_labels(3.0, 4.0, true), ["3.0", "3.2", "3.4", "3.6", "3.8", "4.0"]);
        let values: Vec<f64> = axis_ticks(0.01, 100.0, true, 5).iter().map(|t| t.value).collect();
        assert_eq!(values, [0.01, 0.1, 1.0, 10.0, 100.0]);
    }

    #[test]
    fn degenerate_ranges_have_no_ticks() {
        assert!(linear_ticks(1.0, 1.0, 5).is_empty());
        assert!(linear_ticks(f64::NAN, 1.0, 5).is_empty());
        assert!(linear_ticks(1e9, 1e9 + 1e-6, 5).is_empty());
        assert!(log_ticks(0.0, 1.0, 5).is_none());
    }
}

//! The plot module: PCA against closed forms, and figures decoded back from their PNG bytes to
//! check that what was asked for is where it should be.

use std::io::Cursor;

use rand_distr::{Distribution, StandardNormal};
use skillrl::Error;
use skillrl::plot::{Color, Layout, LineChart, LineSeries, Pca, Scatter, ScatterSeries, nice_ticks};

// ---------------------------------------------------------------------------------------------
// PCA

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The columns of Rz(30°) · Rx(40°): an orthonormal basis not aligned with the coordinates.
fn rotated_basis() -> [[f64; 3]; 3] {
    let (a, b) = (30f64.to_radians(), 40f64.to_radians());
    let rz = [[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]];
    let rx = [[1.0, 0.0, 0.0], [0.0, b.cos(), -b.sin()], [0.0, b.sin(), b.cos()]];
    let mut columns = [[0.0; 3]; 3];
    for (k, column) in columns.iter_mut().enumerate() {
        for (i, v) in column.iter_mut().enumerate() {
            *v = (0..3).map(|j| rz[i][j] * rx[j][k]).sum();
        }
    }
    columns
}

/// The eight points mean ± s₁u₁ ± s₂u₂ ± s₃u₃. The sign patterns are orthogonal, so the sample
/// covariance is exactly (8/7) Σ sᵢ² uᵢuᵢᵀ: eigenvalues (8/7) sᵢ², eigenvectors uᵢ.
fn box_corners(mean: [f64; 3], scales: [f64; 3], basis: &[[f64; 3]; 3]) -> Vec<f32> {
    let mut data = Vec::new();
    for signs in 0..8 {
        for i in 0..3 {
            let mut v = mean[i];
            for k in 0..3 {
                let sign = if signs >> k & 1 == 1 { -1.0 } else { 1.0 };
                v += sign * scales[k] * basis[k][i];
            }
            data.push(v as f32);
        }
    }
    data
}

/// `u` flipped so that its entry of largest magnitude is positive: the documented convention.
fn by_convention(u: [f64; 3]) -> [f64; 3] {
    let largest = u.iter().copied().fold(0.0f64, |m, v| if v.abs() > m.abs() { v } else { m });
    if largest < 0.0 { u.map(|v| -v) } else { u }
}

#[test]
fn pca_recovers_the_axes_and_variances_of_exact_synthetic_points() {
    let basis = rotated_basis();
    let scales = [3.0, 1.5, 0.5];
    let data = box_corners([1.0, -2.0, 0.5], scales, &basis);
    let pca = Pca::fit(&data, 8, 3, 3);

    let total: f64 = scales.iter().map(|s| s * s).sum();
    for k in 0..3 {
        let want = by_convention(basis[k]);
        for (got, want) in pca.axis(k).iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "axis {k}: {:?} != {want:?}", pca.axis(k));
        }
        let variance = 8.0 / 7.0 * scales[k] * scales[k];
        assert!((pca.explained_variance()[k] - variance).abs() < 1e-5 * variance);
        let ratio = scales[k] * scales[k] / total;
        assert!((pca.explained_variance_ratio()[k] - ratio).abs() < 1e-6, "ratio {k}");
    }
    for (m, want) in pca.mean().iter().zip([1.0, -2.0, 0.5]) {
        assert!((m - want).abs() < 1e-6);
    }
}

#[test]
fn pca_projects_other_points_onto_the_fitted_axes() {
    let basis = rotated_basis();
    let mean = [1.0, -2.0, 0.5];
    let pca = Pca::fit(&box_corners(mean, [3.0, 1.5, 0.5], &basis), 8, 3, 2);
    // Two new points: the mean itself, and mean + 2u₁ − 1u₃ (off the kept plane).
    let mut other: Vec<f32> = mean.map(|v| v as f32).to_vec();
    other.extend((0..3).map(|i| (mean[i] + 2.0 * basis[0][i] - basis[2][i]) as f32));
    let projected = pca.project(&other, 2);
    assert_eq!(projected.len(), 4);
    let first_sign = dot(pca.axis(0), &basis[0]).signum() as f32;
    for (got, want) in projected.iter().zip([0.0, 0.0, 2.0 * first_sign, 0.0]) {
        assert!((got - want).abs() < 1e-5, "{projected:?}");
    }
    // The first two columns are what a scatter of the projections shows.
    let series = ScatterSeries::from_rows("new points", &projected, 2, Color::BLACK);
    let columns = |i: usize| (f64::from(projected[2 * i]), f64::from(projected[2 * i + 1]));
    assert_eq!(series.points, [columns(0), columns(1)]);
}

/// `n` draws of a zero-mean Gaussian with standard deviations `sigmas` along the columns of a
/// fixed random rotation, shifted by `offset`; returns the data and the rotation's columns.
fn rotated_gaussian(n: usize, sigmas: &[f64], offset: f64) -> (Vec<f32>, Vec<Vec<f64>>) {
    let dim = sigmas.len();
    let mut rng = skillrl::rng::seeded(7);
    // Gram–Schmidt on Gaussian vectors: a random orthonormal basis.
    let mut basis: Vec<Vec<f64>> = Vec::new();
    while basis.len() < dim {
        let mut v: Vec<f64> = (0..dim).map(|_| StandardNormal.sample(&mut rng)).collect();
        for b in &basis {
            let d = dot(&v, b);
            v.iter_mut().zip(b).for_each(|(x, y)| *x -= d * y);
        }
        let norm = dot(&v, &v).sqrt();
        basis.push(v.iter().map(|x| x / norm).collect());
    }
    let mut data = Vec::with_capacity(n * dim);
    for _ in 0..n {
        let z: Vec<f64> = sigmas
            .iter()
            .map(|s| s * Distribution::<f64>::sample(&StandardNormal, &mut rng))
            .collect();
        let x = (0..dim).map(|i| z.iter().zip(&basis).map(|(zk, b)| zk * b[i]).sum::<f64>());
        data.extend(x.map(|x| (x + offset) as f32));
    }
    (data, basis)
}

#[test]
fn pca_of_a_rotated_anisotropic_gaussian_matches_the_closed_form() {
    let sigmas = [3.0, 2.0, 1.2, 0.7, 0.4, 0.2];
    let n = 20_000;
    let (data, basis) = rotated_gaussian(n, &sigmas, 5.0);
    let pca = Pca::fit(&data, n, sigmas.len(), 3);

    let total: f64 = sigmas.iter().map(|s| s * s).sum();
    for k in 0..3 {
        // The sample variance of 20 000 draws is within about 1% (one standard error) of the
        // true one; 5% leaves room for the tails without letting a wrong axis through.
        let ratio = sigmas[k] * sigmas[k] / total;
        let got = pca.explained_variance_ratio()[k];
        assert!((got - ratio).abs() < 0.05 * ratio, "ratio {k}: {got} vs {ratio}");
        let alignment = dot(pca.axis(k), &basis[k]).abs();
        assert!(alignment > 0.995, "axis {k} is {alignment} aligned with the true one");
    }
}

#[test]
fn projections_of_the_fitting_data_are_centred_and_uncorrelated() {
    let sigmas = [2.0, 1.0, 0.5, 0.25];
    let n = 5_000;
    let (data, _) = rotated_gaussian(n, &sigmas, -3.0);
    let k = 3;
    let pca = Pca::fit(&data, n, sigmas.len(), k);
    let projected = pca.project(&data, n);

    let mut mean = vec![0.0f64; k];
    for row in projected.chunks_exact(k) {
        mean.iter_mut().zip(row).for_each(|(m, &v)| *m += f64::from(v) / n as f64);
    }
    let mut cov = vec![0.0f64; k * k];
    for row in projected.chunks_exact(k) {
        for i in 0..k {
            for j in 0..k {
                cov[i * k + j] += (f64::from(row[i]) - mean[i]) * (f64::from(row[j]) - mean[j]) / (n - 1) as f64;
            }
        }
    }
    for i in 0..k {
        // Projections are f32: about 1e-7 relative to values of size ~10.
        assert!(mean[i].abs() < 1e-5, "mean of component {i} is {}", mean[i]);
        let variance = pca.explained_variance()[i];
        assert!((cov[i * k + i] - variance).abs() < 1e-5 * variance, "variance {i}");
        for j in 0..k {
            if i != j {
                let correlation = cov[i * k + j] / (cov[i * k + i] * cov[j * k + j]).sqrt();
                assert!(correlation.abs() < 1e-5, "components {i} and {j} correlate by {correlation}");
            }
        }
    }
}

#[test]
#[should_panic(expected = "not n × dim")]
fn pca_fit_rejects_data_of_the_wrong_length() {
    Pca::fit(&[1.0, 2.0, 3.0], 2, 2, 1);
}

// ---------------------------------------------------------------------------------------------
// Figures

/// Width, height and RGB pixels of a PNG.
fn decode(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
    let mut reader = png::Decoder::new(Cursor::new(bytes)).read_info().expect("a PNG header");
    let mut buf = vec![0; reader.output_buffer_size().expect("a sane size")];
    let info = reader.next_frame(&mut buf).expect("PNG data");
    assert_eq!((info.color_type, info.bit_depth), (png::ColorType::Rgb, png::BitDepth::Eight));
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn pixel(image: &(u32, u32, Vec<u8>), x: f64, y: f64) -> [u8; 3] {
    let i = (y.floor() as usize * image.0 as usize + x.floor() as usize) * 3;
    [image.2[i], image.2[i + 1], image.2[i + 2]]
}

const RED: Color = Color::rgb(255, 0, 0);
const BLUE: Color = Color::rgb(0, 0, 255);

/// A 10 × 10 data square with the given points, all in one series.
fn square(name: &str, points: Vec<(f64, f64)>, color: Color, radius: f64, alpha: f32) -> Scatter {
    let mut fig = Scatter::new("One point", "x", "y");
    fig.x_range = Some((0.0, 10.0));
    fig.y_range = Some((0.0, 10.0));
    fig.series.push(ScatterSeries {
        radius,
        alpha,
        ..ScatterSeries::new(name, points, color)
    });
    fig
}

#[test]
fn the_png_decodes_at_the_requested_size() {
    let mut fig = square("", vec![(1.0, 1.0)], RED, 3.0, 1.0);
    let (w, h, _) = decode(&fig.render().unwrap());
    assert_eq!((w, h), (900, 700), "the default size");
    (fig.width, fig.height) = (640, 480);
    let (w, h, pixels) = decode(&fig.render().unwrap());
    assert_eq!((w, h, pixels.len()), (640, 480, 640 * 480 * 3));

    let mut chart = LineChart::new("", "", "");
    (chart.width, chart.height) = (500, 300);
    chart.series.push(LineSeries::new("a", vec![(0.0, 1.0), (1.0, 2.0)], BLUE));
    let (w, h, _) = decode(&chart.render().unwrap());
    assert_eq!((w, h), (500, 300));
}

#[test]
fn a_red_point_colours_the_pixels_at_its_data_coordinate() {
    let fig = square("", vec![(2.5, 7.5)], RED, 4.0, 1.0);
    let layout = fig.layout().unwrap();
    assert!(layout.legend.is_none(), "an unnamed series has no legend");
    let (px, py) = layout.to_pixel(2.5, 7.5);
    // The plot spans the data square: x = 2.5 is a quarter of the way across, y = 7.5 three
    // quarters of the way up.
    assert!((px - (layout.plot.left + 0.25 * layout.plot.width())).abs() < 1e-9);
    assert!((py - (layout.plot.bottom - 0.75 * layout.plot.height())).abs() < 1e-9);

    let image = decode(&fig.render().unwrap());
    for (dx, dy) in [(0.0, 0.0), (2.0, 0.0), (-2.0, 0.0), (0.0, 2.0), (0.0, -2.0)] {
        assert_eq!(
            pixel(&image, px + dx, py + dy),
            [255, 0, 0],
            "inside the disc at offset ({dx}, {dy})"
        );
    }
    // Every red pixel of the image belongs to the disc (radius 4, plus a pixel of anti-aliasing).
    for y in 0..image.1 {
        for x in 0..image.0 {
            let [r, g, b] = pixel(&image, f64::from(x), f64::from(y));
            if r > 200 && g < 100 && b < 100 {
                let d = (f64::from(x) + 0.5 - px).hypot(f64::from(y) + 0.5 - py);
                assert!(d < 5.5, "a red pixel at ({x}, {y}), {d} pixels from the point");
            }
        }
    }
    assert_ne!(pixel(&image, px + 10.0, py)[1], 0, "ten pixels away is not red");
}

#[test]
fn translucent_points_blend_and_compound() {
    let one = square("", vec![(3.3, 3.3)], RED, 4.0, 0.5);
    let two = square("", vec![(3.3, 3.3), (3.3, 3.3)], RED, 4.0, 0.5);
    let (px, py) = one.layout().unwrap().to_pixel(3.3, 3.3);
    // Half red over white, then half red over that: 1 − ½ and 1 − ¾ of the green and blue.
    let [r, g, b] = pixel(&decode(&one.render().unwrap()), px, py);
    assert_eq!(r, 255);
    assert!(g.abs_diff(128) <= 1 && b.abs_diff(128) <= 1, "{g} {b}");
    let [r, g, b] = pixel(&decode(&two.render().unwrap()), px, py);
    assert_eq!(r, 255);
    assert!(g.abs_diff(64) <= 1 && b.abs_diff(64) <= 1, "{g} {b}");
}

fn dark_pixels(image: &(u32, u32, Vec<u8>), left: f64, top: f64, right: f64, bottom: f64) -> usize {
    let mut n = 0;
    for y in top as u32..bottom as u32 {
        for x in left as u32..right as u32 {
            let [r, g, b] = pixel(image, f64::from(x), f64::from(y));
            if u32::from(r) + u32::from(g) + u32::from(b) < 300 {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn the_legend_names_the_series_away_from_the_data() {
    let mut fig = square("posterior", vec![(8.5, 8.5), (9.0, 9.0), (8.8, 9.2)], RED, 3.0, 1.0);
    fig.series.push(ScatterSeries::new("diffusion prior", vec![(7.0, 8.0)], BLUE));
    let layout = fig.layout().unwrap();
    let legend = layout.legend.expect("named series have a legend");
    assert!(legend.left > layout.plot.left && legend.right < layout.plot.right);
    assert!(legend.top > layout.plot.top && legend.bottom < layout.plot.bottom);
    // The data sit in the top-right corner, the first choice, so the legend moves to the next.
    let centre = (layout.plot.left + layout.plot.right) / 2.0;
    assert!(
        legend.right < centre && legend.bottom < (layout.plot.top + layout.plot.bottom) / 2.0,
        "{legend:?}"
    );

    let image = decode(&fig.render().unwrap());
    // Text occupies the part right of the swatches (48 pixels in); an empty box would have none.
    let text = dark_pixels(
        &image,
        legend.left + 48.0,
        legend.top + 2.0,
        legend.right - 2.0,
        legend.bottom - 2.0,
    );
    assert!(text > 100, "only {text} dark pixels where the legend's names should be");
    // Each swatch shows its series' colour.
    let row = |i: f64| legend.top + 8.0 + 22.0 * i + 8.0;
    assert_eq!(pixel(&image, legend.left + 21.0, row(0.0)), [255, 0, 0]);
    assert_eq!(pixel(&image, legend.left + 21.0, row(1.0)), [0, 0, 255]);
}

#[test]
fn axis_text_is_drawn_around_the_plot() {
    let fig = square("", vec![(5.0, 5.0)], RED, 3.0, 1.0);
    let layout = fig.layout().unwrap();
    let image = decode(&fig.render().unwrap());
    let p = layout.plot;
    // Tick labels and the axis labels below and left of the frame; the title above it.
    // Tick labels and the axis labels below and left of the frame and its tick marks (6 pixels
    // out); the title above it.
    let below = dark_pixels(&image, p.left, p.bottom + 7.0, p.right, f64::from(image.1));
    let left = dark_pixels(&image, 0.0, p.top, p.left - 7.0, p.bottom);
    let above = dark_pixels(&image, p.left, 0.0, p.right, p.top - 2.0);
    assert!(
        below > 60 && left > 60 && above > 60,
        "dark pixels below {below}, left {left}, above {above}"
    );
    let labels: Vec<&str> = layout.x.ticks.iter().map(|t| t.label.as_str()).collect();
    assert_eq!(labels, ["0", "2", "4", "6", "8", "10"]);
}

#[test]
fn a_line_chart_draws_its_lines_on_a_log_axis() {
    let mut chart = LineChart::new("Loss", "step", "loss");
    chart.log_y = true;
    chart.series.push(LineSeries {
        width: 3.0,
        ..LineSeries::new("train", vec![(0.0, 1.0), (10.0, 100.0)], BLUE)
    });
    let layout = chart.layout().unwrap();
    assert!(layout.y.log);
    let values: Vec<f64> = layout.y.ticks.iter().map(|t| t.value).collect();
    assert_eq!(values, [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]);
    // On a log axis the straight line from (0, 1) to (10, 100) passes through (5, 10).
    let (x0, y0) = layout.to_pixel(0.0, 1.0);
    let (x1, y1) = layout.to_pixel(10.0, 100.0);
    let (mx, my) = layout.to_pixel(5.0, 10.0);
    assert!((mx - (x0 + x1) / 2.0).abs() < 1e-9 && (my - (y0 + y1) / 2.0).abs() < 1e-9);
    let image = decode(&chart.render().unwrap());
    assert_eq!(pixel(&image, mx, my), [0, 0, 255]);
    // The legend box (top left: the line leaves the top right and bottom left corners busy).
    let legend = layout.legend.expect("a named series");
    assert!(dark_pixels(&image, legend.left + 48.0, legend.top, legend.right, legend.bottom) > 40);
}

#[test]
fn missing_values_break_a_line() {
    let mut chart = LineChart::new("", "", "");
    chart.x_range = Some((0.0, 4.0));
    chart.y_range = Some((0.0, 1.0));
    chart.series.push(LineSeries::new(
        "",
        vec![(0.0, 0.3), (1.0, 0.3), (2.0, f64::NAN), (3.0, 0.3), (4.0, 0.3)],
        BLUE,
    ));
    let layout = chart.layout().unwrap();
    let image = decode(&chart.render().unwrap());
    let (x, y) = layout.to_pixel(0.5, 0.3);
    assert_eq!(pixel(&image, x, y), [0, 0, 255], "drawn between two valid points");
    // 2.2, not 2: x = 2 is a grid line.
    let (x, y) = layout.to_pixel(2.2, 0.3);
    assert_eq!(pixel(&image, x, y), [255, 255, 255], "nothing across the missing value");
}

#[test]
fn bad_specs_are_config_errors() {
    let is_config = |r: skillrl::Result<Layout>| matches!(r, Err(Error::Config { .. }));
    assert!(is_config(square("", vec![], RED, 3.0, 1.5).layout()), "alpha above 1");
    assert!(is_config(square("", vec![], RED, 0.0, 1.0).layout()), "zero radius");
    let mut fig = square("", vec![], RED, 3.0, 1.0);
    fig.x_range = Some((1.0, 1.0));
    assert!(is_config(fig.layout()), "empty range");
    let mut fig = square("", vec![], RED, 3.0, 1.0);
    fig.width = 10;
    assert!(is_config(fig.layout()), "too small");

    let mut chart = LineChart::new("", "", "");
    chart.log_y = true;
    chart.series.push(LineSeries::new("score", vec![(0.0, 5.0), (1.0, -1.0)], BLUE));
    let err = chart.render().unwrap_err();
    assert!(err.to_string().contains("y = -1 at x = 1"), "{err}");
}

#[test]
fn automatic_ranges_pad_the_data_and_tick_nicely() {
    let mut fig = Scatter::new("", "", "");
    fig.series.push(ScatterSeries::new("", vec![(0.0, -3.0), (100.0, 7.0)], RED));
    let layout = fig.layout().unwrap();
    assert!(
        (layout.x.min - -5.0).abs() < 1e-9 && (layout.x.max - 105.0).abs() < 1e-9,
        "{:?}",
        layout.x
    );
    assert!(
        (layout.y.min - -3.5).abs() < 1e-9 && (layout.y.max - 7.5).abs() < 1e-9,
        "{:?}",
        layout.y
    );
    for axis in [&layout.x, &layout.y] {
        assert!(axis.ticks.len() >= 4, "{axis:?}");
        assert!(axis.ticks.iter().all(|t| t.value >= axis.min && t.value <= axis.max));
    }
    // A single point still gets a range around it.
    let mut fig = Scatter::new("", "", "");
    fig.series.push(ScatterSeries::new("", vec![(2.0, 0.0)], RED));
    let layout = fig.layout().unwrap();
    assert!(layout.x.min < 2.0 && layout.x.max > 2.0 && layout.y.min < 0.0 && layout.y.max > 0.0);
}

#[test]
fn nice_ticks_for_a_few_ranges() {
    assert_eq!(nice_ticks(0.0, 10.0, 5), [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
    assert_eq!(nice_ticks(-1.3, 2.7, 6), [-1.0, 0.0, 1.0, 2.0]);
    assert_eq!(nice_ticks(0.1, 0.7, 3), [0.2, 0.4, 0.6]);
    assert_eq!(nice_ticks(0.0, 0.035, 4), [0.0, 0.01, 0.02, 0.03]);
    assert_eq!(nice_ticks(-5.0, 105.0, 5), [0.0, 25.0, 50.0, 75.0, 100.0]);
    assert_eq!(nice_ticks(0.0, 1e6, 5), [0.0, 2e5, 4e5, 6e5, 8e5, 1e6]);
    assert_eq!(nice_ticks(997.0, 1003.0, 3), [998.0, 1000.0, 1002.0]);
    // Whatever the range: at most target + 1 ticks, and a step of 1, 2, 2.5 or 5 × 10^k.
    for (lo, hi) in [(0.0, 1.0), (-7.3, 19.1), (1e-3, 3.3e-3), (12_345.0, 98_765.0), (-1e9, -2e8)] {
        for target in 2..=10 {
            let ticks = nice_ticks(lo, hi, target);
            assert!(ticks.len() >= 2 && ticks.len() <= target + 1, "{lo}..{hi} / {target}: {ticks:?}");
            let step = ticks[1] - ticks[0];
            let mantissa = step / 10f64.powf(step.log10().floor());
            assert!(
                [1.0, 2.0, 2.5, 5.0, 10.0].iter().any(|m| (mantissa - m).abs() < 1e-6),
                "step {step}"
            );
        }
    }
}

#[test]
fn save_writes_the_png_atomically() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("figures").join("pca.png");
    let fig = square("posterior", vec![(5.0, 5.0)], RED, 3.0, 1.0);
    fig.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(bytes, fig.render().unwrap(), "rendering is deterministic and save writes it");
    let leftovers: Vec<_> = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers, ["pca.png"]);
}
